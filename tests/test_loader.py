"""Loader: round trip of shapes/dtypes/values, multi-file order, batches, clear errors."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
import torch

from pipeline.data.loader import BATCH_KEYS, SampleFileError, batch_shapes, iterate_batches, load_samples
from pipeline.data.samples import META_SCHEMA_VERSION, PreprocessConfig, write_samples

PRE = {"raster_resolution": 2.0, "max_agents": 3, "max_targets_per_case": 8, "seed": 0}
C = 2


def tracks(n_cases: int, cars: int) -> pl.DataFrame:
    """``n_cases`` cases of ``cars`` cars each, car t of case c driving east at t m/s from (10 t, c)."""
    f = np.arange(1, 41)
    parts = []
    for c in range(1, n_cases + 1):
        for t in range(1, cars + 1):
            parts.append(pl.DataFrame({
                "case_id": np.full(40, c), "track_id": [str(t)] * 40, "frame_id": f, "timestamp_ms": f * 100,
                "agent_type": ["car"] * 40, "x": 10.0 * t + t * 0.1 * (f - 1), "y": np.full(40, float(c)),
                "vx": np.full(40, float(t)), "vy": np.zeros(40), "psi_rad": np.zeros(40),
                "length": np.full(40, 4.0), "width": np.full(40, 2.0),
            }))
    return pl.concat(parts)


def patches(origin_xy: np.ndarray, origin_psi: np.ndarray) -> np.ndarray:
    h, w = PreprocessConfig.from_params(PRE).raster_hw()
    out = np.zeros((len(origin_xy), C, h, w), dtype=np.uint8)
    out[:, 1] = np.rint(origin_xy[:, 0]).astype(np.uint8)[:, None, None]
    return out


def write(path: Path, df: pl.DataFrame, chunk_cases: int = 2, pre: dict | None = None) -> Path:
    write_samples(df, path, scenario=path.stem, split="train", preprocess=pre or PRE,
                  patches=patches, n_channels=C, chunk_cases=chunk_cases)
    return path


def test_round_trip_shapes_dtypes_values(tmp_path: Path) -> None:
    path = write(tmp_path / "A.parquet", tracks(5, 2))
    assert pq.ParquetFile(path).num_row_groups == 3
    ss = load_samples(path)
    assert tuple(ss.tensors) == BATCH_KEYS and len(ss) == 10
    per = batch_shapes(ss.shapes)
    dtypes = {"raster": torch.uint8, "agents_valid": torch.bool, "sample_id": torch.int64}
    for key, t in ss.tensors.items():
        assert t.shape == (10, *per[key]) and t.dtype == dtypes.get(key, torch.float32), key
    assert ss.tensors["sample_id"].tolist() == list(range(10))
    # car t drives t m/s: 3 s -> label (0, 3 t); origin x at t_c = 10 t + 0.9 t
    t = ss.meta["track_id"].to_numpy()
    np.testing.assert_allclose(ss.tensors["target"].numpy(), np.stack([0 * t, 3.0 * t], 1), atol=1e-4)
    torch.testing.assert_close(ss.tensors["target"], ss.tensors["future"][:, -1])
    np.testing.assert_allclose(ss.tensors["speed_final"].numpy(), t, atol=1e-5)
    assert (ss.tensors["raster"][:, 1, 0, 0].numpy() == np.rint(10.9 * t)).all()
    assert ss.tensors["agents_valid"][:, :2].all() and not ss.tensors["agents_valid"][:, 2].any()
    assert ss.meta.columns == ["scenario", "split", "case_id", "track_id", "origin_x", "origin_y", "origin_psi"]
    assert ss.meta["case_id"].to_list() == [c for c in range(1, 6) for _ in range(2)]


def test_multiple_files_and_batches(tmp_path: Path) -> None:
    a = write(tmp_path / "A.parquet", tracks(2, 1))
    b = write(tmp_path / "B.parquet", tracks(3, 1))
    ss = load_samples([a, b])
    assert ss.meta["scenario"].to_list() == ["A"] * 2 + ["B"] * 3 and len(ss) == 5
    g = torch.Generator().manual_seed(0)
    batches = list(iterate_batches(ss.tensors, 2, g))
    assert [len(x["sample_id"]) for x in batches] == [2, 2, 1]
    ids = torch.cat([x["sample_id"] for x in batches])
    assert sorted(ids.tolist()) == list(range(5))
    again = torch.cat([x["sample_id"] for x in iterate_batches(ss.tensors, 2, torch.Generator().manual_seed(0))])
    assert torch.equal(ids, again)
    first = batches[0]
    torch.testing.assert_close(first["raster"], ss.tensors["raster"][first["sample_id"]])


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(SampleFileError, match=r"X\.parquet: sample file not found; run `dvc repro preprocess`"):
        load_samples(tmp_path / "X.parquet")


def test_wrong_schema_version(tmp_path: Path) -> None:
    path = write(tmp_path / "A.parquet", tracks(1, 1))
    table = pq.read_table(path)
    bad = table.replace_schema_metadata({**table.schema.metadata, META_SCHEMA_VERSION: b"0"})
    pq.write_table(bad, path)
    with pytest.raises(SampleFileError, match=r"A\.parquet: samples schema version 0, expected 1"):
        load_samples(path)


def test_shapes_mismatch_and_not_parquet(tmp_path: Path) -> None:
    a = write(tmp_path / "A.parquet", tracks(1, 1))
    b = write(tmp_path / "B.parquet", tracks(1, 1), pre={**PRE, "max_agents": 4})
    with pytest.raises(SampleFileError, match=r"B\.parquet: shapes .* differ"):
        load_samples([a, b])
    table = pq.read_table(a)
    pq.write_table(table.drop_columns(["future"]).replace_schema_metadata(table.schema.metadata), a)
    with pytest.raises(SampleFileError, match=r"A\.parquet: columns do not match"):
        load_samples(a)
    junk = tmp_path / "J.parquet"
    junk.write_text("not parquet")
    with pytest.raises(SampleFileError, match=r"J\.parquet: not a readable Parquet file"):
        load_samples(junk)
