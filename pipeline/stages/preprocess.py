"""Stage ``preprocess``: INTERACTION tracks + lanelet2 map -> Parquet samples of one scenario.

Reads params ``stream.<SCENARIO>.short`` and the ``data`` (all three paths, so a misspelt key of it is
named here) and ``preprocess`` sections. Input ``<raw_root>/<split>/<SCENARIO>_<split>.csv`` and ``<maps_dir>/<SCENARIO>.osm``;
output ``<samples_dir>/<split>/<SCENARIO>.parquet`` (see :mod:`pipeline.data.samples`), written
atomically: both splits of a run are renamed into place only when both succeeded, so a failure
never leaves a scenario's train and val files from different runs. The map is rasterised once for
both splits; track positions must lie within the map's area plus :data:`MAP_MARGIN_M`, and at most
``preprocess.max_off_map_share`` of a split's targets off its drivable area. Prints what was
skipped on purpose.
"""
from __future__ import annotations

from pipeline.runenv import pin_stage

pin_stage(__name__)  # before numpy and torch: the pinned environment of pipeline.runenv

import contextlib
import functools
from pathlib import Path
from typing import Any, Optional

import polars as pl
import typer
from rich.console import Console

from pipeline.errors import clean_errors
from pipeline.data.interaction import check_no_shared_cases, read_tracks, track_signatures
from pipeline.data.maps import load_scenario_map
from pipeline.io import atomic_path
from pipeline.params import check_data_section, get, stage_params
from pipeline.progress import progress_bar
from pipeline.data.raster import N_CHANNELS, crop_patches, rasterise_map
from pipeline.data.samples import SPLITS, PreprocessConfig, SampleSummary, write_samples
from pipeline.tasks import stream_short

#: The params this stage reads: exactly its ``params:`` in dvc.yaml (``{scenario}``: the stage's scenario).
PARAMS: tuple[str, ...] = ("stream.{scenario}.short", "data", "preprocess")
#: Track positions may lie this far (m) outside the map's lanelets (bounding box) before a file is refused.
MAP_MARGIN_M = 200.0


def preprocess_scenario(
    raw_root: Path, maps_dir: Path, samples_dir: Path, scenario: str, splits: tuple[str, ...],
    preprocess: dict[str, Any], console: Console | None = None,
) -> list[SampleSummary]:
    """Preprocess ``splits`` of ``scenario``; returns one summary per split (and prints progress)."""
    console = console or Console()
    cfg = PreprocessConfig.from_params(preprocess)
    world = rasterise_map(load_scenario_map(maps_dir, scenario), cfg.raster_resolution)
    patches = functools.partial(crop_patches, world, resolution=cfg.raster_resolution)
    rows, cols = world.shape
    bounds = (world.x0 - MAP_MARGIN_M, world.y0 - MAP_MARGIN_M,
              world.x0 + cols * world.world_resolution + MAP_MARGIN_M, world.y0 + rows * world.world_resolution + MAP_MARGIN_M)
    summaries = []
    signatures: dict[str, tuple[Path, pl.DataFrame]] = {}
    with contextlib.ExitStack() as outputs:  # every split renamed into place only if all succeed
        for split in splits:
            csv = raw_root / split / f"{scenario}_{split}.csv"
            tracks = read_tracks(csv, split=split, bounds=bounds)
            signatures[split] = (csv, track_signatures(tracks))
            if len(signatures) == len(SPLITS):  # both splits read: no test case may be a training case
                (train_csv, train_sig), (val_csv, val_sig) = signatures["train"], signatures["val"]
                check_no_shared_cases(train_sig, val_sig, train_csv, val_csv)
            n_cases = tracks["case_id"].n_unique()
            tmp = outputs.enter_context(atomic_path(samples_dir / split / f"{scenario}.parquet"))
            with progress_bar(console=console, transient=True) as progress:
                bar = progress.add_task(f"{scenario} {split}: cases", total=n_cases)
                summary = write_samples(
                    tracks, tmp, scenario=scenario, split=split,
                    preprocess=preprocess, patches=patches, n_channels=N_CHANNELS,
                    on_cases=lambda k: progress.advance(bar, k), drivable=world.contains_drivable, source=csv,
                )
            del tracks
            for line in summary.lines():
                console.print(line, highlight=False, soft_wrap=True)
            summaries.append(summary)
    return summaries


@clean_errors
def main(
    params: Path = typer.Option(Path("params.yaml"), "--params", help="Parameters file."),
    scenario: str = typer.Option(..., "--scenario", help="Full scenario name, e.g. DR_USA_Intersection_MA."),
    split: Optional[str] = typer.Option(None, "--split", help="train or val (default: both)."),
) -> None:
    """Turn one scenario's INTERACTION tracks and map into Parquet samples."""
    source = str(params)
    p = stage_params(params, [key.format(scenario=scenario) for key in PARAMS], "preprocess")
    data = check_data_section(p, source)
    PreprocessConfig.from_params(get(p, "preprocess", source), source)
    stream_short(p, scenario, source)
    if split is not None and split not in SPLITS:
        raise ValueError(f"--split {split!r}: expected one of {', '.join(SPLITS)}")
    preprocess_scenario(
        Path(data.raw_root), Path(data.maps_dir), Path(data.samples_dir),
        scenario, (split,) if split else SPLITS, get(p, "preprocess"),
    )


if __name__ == "__main__":
    typer.run(main)
