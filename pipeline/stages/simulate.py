"""Stage ``simulate``: write the default INTERACTION-format tracks with :mod:`pipeline.sim.simulate`.

Reads params ``data.maps_dir`` and the ``simulate`` section (``out_dir``, ``seed``, ``profile``,
``profiles.<profile>.train_samples|val_cases`` keyed by task short name, and the simulator knobs
of :class:`pipeline.sim.simulate.SimConfig`). Writes ``<out_dir>/train/<SCENARIO>_train.csv`` and
``<out_dir>/val/<SCENARIO>_val.csv`` atomically, and the route counter ``<out_dir>/routes/<SCENARIO>.json`` (tracks
written per entry-exit route and split: metadata, not INTERACTION columns), for one scenario or (default) all eight. Refuses an
``out_dir`` holding files it did not write (:mod:`pipeline.sim.output`), and a ``simulate`` section that
:class:`pipeline.sim.config.SimulateParams` refuses (unknown keys with a did-you-mean, types, ranges).
"""
from __future__ import annotations

from pipeline.runenv import pin_stage

pin_stage(__name__)  # before numpy and torch: the pinned environment of pipeline.runenv

import time
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from pipeline.errors import clean_errors
from pipeline.io import write_json
from pipeline.data.interaction import write_tracks
from pipeline.data.maps import load_scenario_map
from pipeline.params import DataParams, field_value, parse, stage_params
from pipeline.progress import progress_bar
from pipeline.sim.output import claim_out_dir
from pipeline.sim.config import SimConfig, SimulateParams
from pipeline.sim.simulate import simulate_scenario
from pipeline.tasks import Stream, stream_short

#: The params this stage reads: exactly its ``params:`` in dvc.yaml (``{scenario}``: the stage's scenario; without
#: ``--scenario`` the stage simulates the whole stream and reads ``stream``).
PARAMS: tuple[str, ...] = ("stream.{scenario}.short", "data.maps_dir", "simulate")


@clean_errors
def main(
    params: Path = typer.Option(Path("params.yaml"), "--params", help="Parameters file."),
    scenario: Optional[str] = typer.Option(None, "--scenario", help="Full scenario name (default: every one of params.yaml stream)."),
) -> None:
    """Simulate train and val tracks of ``scenario`` (or all scenarios) and write the CSVs."""
    source = str(params)
    keys = [key.format(scenario=scenario) for key in PARAMS] if scenario else ["stream", *PARAMS[1:]]
    p = stage_params(params, keys, "simulate")
    maps_dir = Path(field_value(DataParams, p, "data.maps_dir", source))
    section = parse(SimulateParams, p, "simulate", source)
    console = Console()
    # one scenario reads its own stream entry only (what its DVC stage declares); all: the whole stream
    if scenario:
        shorts = {scenario: stream_short(p, scenario, source)}
    else:
        shorts = {t.scenario: t.short for t in Stream.from_params(p, source).tasks}
    scenarios = list(shorts)
    configs = {sc: SimConfig.from_knobs(section, source, shorts[sc]) for sc in scenarios}
    counts = {sc: section.counts(shorts[sc], source) for sc in scenarios}
    out_dir = Path(section.out_dir)
    # refuse a foreign out_dir before simulating; the marker lists the files before they are written
    claim_out_dir(out_dir, [f"{split}/{sc}_{split}.csv" for sc in scenarios for split in ("train", "val")]
                  + [f"routes/{sc}.json" for sc in scenarios])
    for sc in scenarios:
        cfg = configs[sc]
        n_train, n_val = counts[sc]
        lmap = load_scenario_map(maps_dir, sc)
        start = time.perf_counter()
        with progress_bar(console=console, transient=True) as progress:
            bars = {
                "train": progress.add_task(f"{sc} train: samples", total=n_train),
                "val": progress.add_task(f"{sc} val: cases", total=n_val),
            }
            routes: list[dict[str, int]] = []
            tables = simulate_scenario(
                lmap, sc, n_train, n_val, section.seed, cfg, progress=lambda split, k: progress.advance(bars[split], k),
                routes=routes,
            )
        for split, df in tables.items():
            write_tracks(df, out_dir / split / f"{sc}_{split}.csv", float_precision=3)
        write_json(out_dir / "routes" / f"{sc}.json", {"scenario": sc, "routes": routes})
        console.print(
            f"{sc}: train {tables['train']['case_id'].n_unique()} cases, val {tables['val']['case_id'].n_unique()} "
            f"cases, {time.perf_counter() - start:.1f} s",
            highlight=False,
        )


if __name__ == "__main__":
    typer.run(main)
