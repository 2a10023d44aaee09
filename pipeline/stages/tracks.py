"""Stage ``tracks``: one figure per scenario of the default data's training tracks over the map.

Reads params ``stream``, ``data.raw_root`` and ``data.maps_dir`` (:data:`PARAMS`); writes
``reports/tracks/<SCENARIO>.png`` (:func:`pipeline.report.tracks.tracks_figure`) and prints each
scenario's overlap share, yaw-rate-change p99 and lanelet coverage.
"""
from __future__ import annotations

from pipeline.runenv import pin_stage

pin_stage(__name__)  # before numpy and torch: the pinned environment of pipeline.runenv

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from pipeline.data.interaction import read_tracks
from pipeline.data.maps import load_scenario_map
from pipeline.errors import clean_errors
from pipeline.params import DataParams, ParamsError, field_value, stage_params
from pipeline.progress import progress_bar
from pipeline.report.tracks import figure_title, tracks_figure
from pipeline.tasks import Stream

OUT_DIR = Path("reports/tracks")
#: The params this stage reads: exactly its ``params:`` in dvc.yaml.
PARAMS: tuple[str, ...] = ("stream", "data.raw_root", "data.maps_dir")


@clean_errors
def main(
    params: Path = typer.Option(Path("params.yaml"), "--params", help="Parameters file."),
    scenario: Optional[str] = typer.Option(None, "--scenario", help="Full scenario name (default: all)."),
    out_dir: Path = typer.Option(OUT_DIR, "--out-dir", help="Folder of the PNGs."),
) -> None:
    """Draw the training tracks of ``scenario`` (or of every scenario in params) over its map."""
    source = str(params)
    p = stage_params(params, PARAMS, "tracks")
    raw_root = Path(field_value(DataParams, p, "data.raw_root", source))
    maps_dir = Path(field_value(DataParams, p, "data.maps_dir", source))
    stream = Stream.from_params(p, source, groups=False)
    scenarios = [scenario] if scenario else list(stream.scenarios)
    for sc in scenarios:
        try:
            stream.by_scenario(sc)
        except KeyError as exc:
            raise ParamsError(f"{source}: --scenario: {exc.args[0]}") from None
    titles = {sc: figure_title(sc, stream) for sc in scenarios}
    console = Console()
    with progress_bar(console=console, transient=True) as progress:
        bar = progress.add_task("track figures", total=len(scenarios))
        for sc in scenarios:
            df = read_tracks(raw_root / "train" / f"{sc}_train.csv")
            stats = tracks_figure(df, load_scenario_map(maps_dir, sc), sc, out_dir / f"{sc}.png", titles[sc])
            console.print(
                f"{sc}: overlap {100 * stats['overlap_share']:.2f} %, yaw-change p99 {stats['yaw_change_p99']:.1f} "
                f"deg/s/frame, lanelets used {100 * stats['lanelet_coverage']:.0f} %",
                highlight=False,
            )
            progress.advance(bar)


if __name__ == "__main__":
    typer.run(main)
