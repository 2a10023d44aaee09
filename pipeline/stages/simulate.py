"""Stage ``simulate``: write the default INTERACTION-format tracks with :mod:`pipeline.sim.simulate`.

Reads params ``data.maps_dir`` and the ``simulate`` section (``out_dir``, ``seed``, ``profile``,
``profiles.<profile>.train_samples|val_cases`` keyed by task short name, and the simulator knobs
of :class:`pipeline.sim.simulate.SimConfig`). Writes ``<out_dir>/train/<SCENARIO>_train.csv`` and
``<out_dir>/val/<SCENARIO>_val.csv`` atomically, for one scenario or (default) all eight.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from pipeline.errors import clean_errors
from pipeline.data.interaction import write_tracks
from pipeline.data.maps import load_scenario_map
from pipeline.params import ParamsError, get, load_params
from pipeline.progress import progress_bar
from pipeline.sim.simulate import SimConfig, simulate_scenario
from pipeline.tasks import SCENARIOS, task_by_scenario


@clean_errors
def main(
    params: Path = typer.Option(Path("params.yaml"), "--params", help="Parameters file."),
    scenario: Optional[str] = typer.Option(None, "--scenario", help="Full scenario name (default: all eight)."),
) -> None:
    """Simulate train and val tracks of ``scenario`` (or all scenarios) and write the CSVs."""
    p = load_params(params)
    maps_dir = Path(get(p, "data.maps_dir", str(params)))
    section = get(p, "simulate", str(params))
    out_dir = Path(get(p, "simulate.out_dir", str(params)))
    seed = int(get(p, "simulate.seed", str(params)))
    profile = get(p, "simulate.profile", str(params))
    counts = get(p, f"simulate.profiles.{profile}", str(params))
    cfg = SimConfig.from_params(section)
    console = Console()
    scenarios = [scenario] if scenario else list(SCENARIOS)
    for sc in scenarios:
        short = task_by_scenario(sc).short
        try:
            n_train = int(counts["train_samples"][short])
            n_val = int(counts["val_cases"][short])
        except (KeyError, TypeError):
            raise ParamsError(
                f"{params}: simulate.profiles.{profile} needs train_samples.{short} and val_cases.{short}"
            ) from None
        lmap = load_scenario_map(maps_dir, sc)
        start = time.perf_counter()
        with progress_bar(console=console, transient=True) as progress:
            bars = {
                "train": progress.add_task(f"{sc} train: samples", total=n_train),
                "val": progress.add_task(f"{sc} val: cases", total=n_val),
            }
            tables = simulate_scenario(
                lmap, sc, n_train, n_val, seed, cfg, progress=lambda split, k: progress.advance(bars[split], k)
            )
        for split, df in tables.items():
            write_tracks(df, out_dir / split / f"{sc}_{split}.csv", float_precision=3)
        console.print(
            f"{sc}: train {tables['train']['case_id'].n_unique()} cases, val {tables['val']['case_id'].n_unique()} "
            f"cases, {time.perf_counter() - start:.1f} s",
            highlight=False,
        )


if __name__ == "__main__":
    typer.run(main)
