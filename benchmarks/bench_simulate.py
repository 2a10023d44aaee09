"""Simulation time and traffic quality of the default profile, old simulator against new.

Runs the simulator of this checkout and, with ``--base``, that of another checkout (e.g. a
``git worktree add /tmp/sim-base <rev>`` of the revision before a change) for every scenario of a
``simulate.profiles`` profile, each scenario in a fresh subprocess (so neither import can see the
other) in the stages' environment (:func:`pipeline.runenv.stage_env`: one thread, the numeric code paths that
wrote the committed data), with the params of this checkout. Prints per scenario and simulator: wall seconds of
``simulate_scenario`` (train and val; route building included, interpreter start-up and imports
not), the share of training frames with two overlapping car footprints (oriented boxes at 90 %),
the yaw rate's p99 and the p99 of its change per frame, the share of the routing graph's
entry-exit lanelets that carry traffic, the share of steps braking at 4 and at 5.5 m/s^2 or more, and
the smallest and the median share of a wide lanelet's room that the cars spread over (:mod:`pipeline.sim.quality`)
and how many of the wide lanelets get under half of it, then the total time ratio.
The CSVs stay under ``--keep`` when given (``<keep>/<label>/{train,val}/...``).

    python benchmarks/bench_simulate.py --base /tmp/sim-base --base-own-params
    python benchmarks/bench_simulate.py --only GL --only FT
    for s in 1 2; do python benchmarks/bench_simulate.py --seed $s; done  # other seeds than the data's
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from pipeline.errors import InputError, clean_errors
from pipeline.params import get, load_params
from pipeline.runenv import stage_env
from pipeline.sim.config import PER_TASK, STAGE_KEYS, SimConfig
from pipeline.tasks import PAPER_STREAM

ROOT = Path(__file__).resolve().parents[1]

#: Run in a subprocess with the simulator's checkout first on sys.path: simulate one scenario,
#: write its CSVs, print the wall seconds as JSON.
_SIMULATE = """
import json, sys, time
from pathlib import Path
from pipeline.data.interaction import write_tracks
from pipeline.data.maps import load_scenario_map
try:
    from pipeline.sim.config import SimConfig
except ModuleNotFoundError:  # a checkout from before the simulator's split (485f5b1: the config in simulate.py)
    from pipeline.sim.simulate import SimConfig
from pipeline.sim.simulate import simulate_scenario
maps_dir, scenario, n_train, n_val, seed, section, out = sys.argv[1:8]
lmap = load_scenario_map(maps_dir, scenario)
cfg = SimConfig.from_params(json.loads(section))
start = time.perf_counter()
tables = simulate_scenario(lmap, scenario, int(n_train), int(n_val), int(seed), cfg)
seconds = time.perf_counter() - start
for split, df in tables.items():
    write_tracks(df, Path(out) / split / f"{scenario}_{split}.csv", float_precision=3)
print(json.dumps({"seconds": seconds}))
"""


def _run(checkout: Path, maps_dir: Path, scenario: str, counts: tuple[int, int], seed: int, section: dict, out: Path) -> float:
    # the stage's environment (pipeline.runenv): the same numeric code paths as the committed data, on either side
    env = dict(stage_env(os.environ), PYTHONPATH=str(checkout))
    args = [sys.executable, "-c", _SIMULATE, str(maps_dir), scenario, str(counts[0]), str(counts[1]), str(seed),
            json.dumps(section), str(out)]
    res = subprocess.run(args, env=env, cwd=checkout, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise RuntimeError(f"{checkout}: simulating {scenario} failed:\n{res.stderr[-2000:]}")
    return float(json.loads(res.stdout.strip().splitlines()[-1])["seconds"])


def _quality(out: Path, maps_dir: Path, scenario: str) -> dict[str, float]:
    from pipeline.data.interaction import read_tracks
    from pipeline.data.maps import load_scenario_map
    from pipeline.sim.quality import (
        braking_shares, lanelet_coverage, lateral_spread, overlap_share, stopped_share_by_quarter, yaw_rate_stats,
    )

    df = read_tracks(out / "train" / f"{scenario}_train.csv")
    lmap = load_scenario_map(maps_dir, scenario)
    stats = yaw_rate_stats(df)
    braking = braking_shares(df, (4.0, 5.5))
    spread = [v["share"] for v in lateral_spread(df, lmap, scenario).values()]
    return {
        "overlap": overlap_share(df),
        "yaw_p99": stats["yaw_rate_p99"],
        "yaw_change_p99": stats["yaw_change_p99"],
        "coverage": float(lanelet_coverage(df, lmap, scenario)["share"]),
        "stopped": stopped_share_by_quarter(df),
        "brake4": braking[4.0],
        "brake55": braking[5.5],
        "spread_min": min(spread) if spread else float("nan"),
        "spread_median": float(np.median(spread)) if spread else float("nan"),
        "spread_short": sum(share < 0.5 for share in spread),
        "spread_n": len(spread),
    }


@clean_errors
def main(
    base: Optional[Path] = typer.Option(None, "--base", help="Checkout of the old simulator to compare with."),
    profile: str = typer.Option("default", "--profile", help="simulate.profiles entry."),
    only: Optional[list[str]] = typer.Option(None, "--only", help="Task short names (default: all)."),
    keep: Optional[Path] = typer.Option(None, "--keep", help="Keep the CSVs under this folder."),
    params: Path = typer.Option(ROOT / "params.yaml", "--params", help="Parameters file."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Simulation seed (default: params simulate.seed; the "
                                       "committed data and the tests use that one only)."),
    base_own_params: bool = typer.Option(
        False, "--base-own-params", help="Run the --base checkout with the simulator knobs of its own params.yaml."
    ),
) -> None:
    """Time and score the simulator(s) on every scenario of ``profile``."""
    p = load_params(params)
    knobs = lambda q: {k: v for k, v in get(q, "simulate").items() if k not in STAGE_KEYS}  # noqa: E731
    section = knobs(p)
    sections = {"new": section, "old": knobs(load_params(base / "params.yaml")) if base and base_own_params else section}
    counts = get(p, f"simulate.profiles.{profile}")
    seed = int(get(p, "simulate.seed")) if seed is None else seed
    maps_dir = (ROOT / get(p, "data.maps_dir")).resolve()
    known = [t.short for t in PAPER_STREAM.tasks]
    unknown = [name for name in only or [] if name not in known]
    if unknown:
        raise InputError(f"--only: unknown task {', '.join(unknown)}; expected task short names: {', '.join(known)}")
    tasks = [t for t in PAPER_STREAM.tasks if not only or t.short in only]
    for t in tasks:  # this checkout's knobs, checked as the simulate stage checks them (a per-task one per task too)
        SimConfig.from_params(get(p, "simulate"), str(params), t.short)
    sources = {"new": str(params), "old": str(base / "params.yaml") if base and base_own_params else str(params)}
    sims = [("new", ROOT)] + ([("old", base.resolve())] if base else [])
    console = Console()
    columns = ("s", "overlap %", "yaw p99", "dyaw p99", "lanelets %", "standing % q1→q4", "brake≥4 %", "brake≥5.5 %",
               "spread min", "spread median", "wide < half")
    table = Table("task", *[f"{label} {col}" for label, _ in sims for col in columns])
    totals = {label: 0.0 for label, _ in sims}
    with tempfile.TemporaryDirectory() as tmp:
        root = keep or Path(tmp)
        for t in tasks:
            cells = []
            for label, checkout in sims:
                out = root / label
                n = (int(counts["train_samples"][t.short]), int(counts["val_cases"][t.short]))
                # Per-task knobs (demand, merge zone) resolved here, so a checkout whose config takes one number runs too.
                mine = sections[label]
                per_task = [k for k in PER_TASK if isinstance(mine.get(k), dict)]
                missing = [k for k in per_task if t.short not in mine[k]]
                if missing:  # only the --base checkout's own params can get here: this checkout's are checked above
                    raise InputError(f"{sources[label]}: simulate.{missing[0]} has no entry for task {t.short}; "
                                     "expected a number per task of the stream")
                own = {**mine, **{k: mine[k][t.short] for k in per_task}}
                seconds = _run(checkout, maps_dir, t.scenario, n, seed, own, out)
                totals[label] += seconds
                q = _quality(out, maps_dir, t.scenario)
                cells += [f"{seconds:.1f}", f"{100 * q['overlap']:.2f}", f"{q['yaw_p99']:.1f}", f"{q['yaw_change_p99']:.1f}",
                          f"{100 * q['coverage']:.0f}", f"{100 * q['stopped'][0]:.0f}→{100 * q['stopped'][3]:.0f}",
                          f"{100 * q['brake4']:.2f}", f"{100 * q['brake55']:.2f}", f"{q['spread_min']:.2f}", f"{q['spread_median']:.2f}",
                          f"{q['spread_short']} of {q['spread_n']}"]
            table.add_row(t.short, *cells)
            console.print(f"{t.short} done", highlight=False)
    console.print(table)
    console.print(", ".join(f"{label}: {s:.1f} s" for label, s in totals.items()), highlight=False)
    if base:
        console.print(f"new / old simulation time: {totals['new'] / max(totals['old'], 1e-9):.2f}", highlight=False)


if __name__ == "__main__":
    typer.run(main)
