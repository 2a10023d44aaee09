"""Data: INTERACTION CSV reader/writer, maps and rasteriser, target frames, Parquet samples and their loader."""
