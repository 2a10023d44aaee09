"""Lateral spread over the wide lanelets by the simulator's own lanelet of every car, against what
:func:`pipeline.sim.quality.lateral_spread` measures on the same frames as tracks, and against the nearest-centreline
rule it replaced (each frame to the wide lanelet whose centreline is nearest).

The simulator knows each car's lanelet (its route and arc length); the measure sees INTERACTION tracks only and must
infer it where lanelets overlap. Runs ``TrafficSim`` for each scenario with this checkout's params (``--worlds``
worlds, ``--minutes`` simulated minutes after the warm-up, a frame every 0.2 s; each car's whole life is one track)
and prints, per wide lanelet that some rule gives ``--min-frames`` frames or more, the share of its room (width - 2 m)
that the 5th-95th percentile range of the lateral offsets covers by each rule (- : fewer frames), then how many are
under half by each.

    python benchmarks/spread_own_lanelets.py --only OF --only FT
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import lanelet2
import numpy as np
import polars as pl
import typer
from rich.console import Console
from rich.table import Table

from pipeline.data.maps import load_scenario_map
from pipeline.errors import InputError, clean_errors
from pipeline.params import get, load_params
from pipeline.sim.config import DT, SimConfig, split_rng
from pipeline.sim.quality import (
    CAR_WIDTH, WIDE_LANELET, _assign_lanelets, _lanelet_candidates, lanelet_width, lateral_spread, route_lanelets,
)
from pipeline.sim.routes import DS, build_network
from pipeline.sim.tables import _lanelet_per_sample, route_tables
from pipeline.sim.traffic import TrafficSim
from pipeline.tasks import PAPER_STREAM

ROOT = Path(__file__).resolve().parents[1]


def _share(offsets: np.ndarray, width: float, min_frames: int) -> float:
    if len(offsets) < min_frames:
        return np.nan
    p5, p95 = np.percentile(offsets, [5, 95])
    return float((p95 - p5) / (width - CAR_WIDTH))


def _frames(lmap: lanelet2.core.LaneletMap, scenario: str, cfg: SimConfig, seed: int, worlds: int,
            minutes: float) -> tuple[pl.DataFrame, np.ndarray]:
    """INTERACTION-columned frames of every car (case = world, track = vehicle id) and each frame's lanelet id."""
    net = build_network(lmap, scenario)
    tab = route_tables(net, cfg)
    sim = TrafficSim(net, cfg, split_rng(seed, scenario, "train"), worlds, tab)
    per_sample = np.concatenate([_lanelet_per_sample(r) for r in net.routes])  # flat, as the route tables' samples
    for _ in range(int(round(cfg.warmup_s / DT))):
        sim.step()
    rows, lanelet = [], []
    for k in range(int(round(minutes * 60.0 / DT))):
        sim.step()
        if k % 2:
            continue
        f = sim.snapshot()
        s, r = sim.veh.s[np.flatnonzero(sim.veh.active)], f["route"]
        lanelet.append(per_sample[tab.offset[r] + np.clip(np.round(s / DS).astype(np.int64), 0, tab.npts[r] - 1)])
        rows.append(pl.DataFrame({"case_id": f["world"].astype(np.float64), "track_id": f["vid"].astype(np.int64),
                                  "frame_id": np.full(len(s), k, dtype=np.int64), "x": f["x"], "y": f["y"],
                                  "psi_rad": f["psi"]}))
    return pl.concat(rows), np.concatenate(lanelet)


@clean_errors
def main(
    only: Optional[list[str]] = typer.Option(None, "--only", help="Task short names (default: all)."),
    seed: int = typer.Option(0, "--seed", help="Simulation seed."),
    worlds: int = typer.Option(8, "--worlds", min=1, help="Parallel worlds."),
    minutes: float = typer.Option(4.0, "--minutes", min=0.1, help="Simulated minutes after the warm-up."),
    min_frames: int = typer.Option(200, "--min-frames", min=1, help="Frames a lanelet needs to be measured."),
    params: Path = typer.Option(ROOT / "params.yaml", "--params", help="Parameters file."),
) -> None:
    """Score each rule of giving a frame its lanelet on the simulator's own lanelets."""
    p = load_params(params)
    known = [t.short for t in PAPER_STREAM.tasks]
    unknown = [name for name in only or [] if name not in known]
    if unknown:
        raise InputError(f"--only: unknown task {', '.join(unknown)}; expected task short names: {', '.join(known)}")
    console = Console()
    table = Table("task", "lanelet", "width m", "own lanelets", "lateral_spread", "nearest centreline", "frames (own)")
    under = {"own": 0, "measure": 0, "nearest": 0, "n": 0}
    for t in [t for t in PAPER_STREAM.tasks if not only or t.short in only]:
        cfg = SimConfig.from_params(get(p, "simulate"), str(params), t.short)
        lmap = load_scenario_map(ROOT / "data/maps", t.scenario)
        df, own = _frames(lmap, t.scenario, cfg, seed, worlds, minutes)
        wide = [ll for ll in route_lanelets(lmap, t.scenario) if lanelet_width(ll) > WIDE_LANELET]
        measured = lateral_spread(df, lmap, t.scenario, min_frames=min_frames)
        xy, psi = df.select("x", "y").to_numpy(), df["psi_rad"].to_numpy()
        nearest, offset = _assign_lanelets(xy, psi, wide, np.pi / 4)
        for k, ll in enumerate(wide):
            width = lanelet_width(ll)
            mine = np.flatnonzero(own == ll.id)
            _, _, _, own_offset = _lanelet_candidates(xy[mine], psi[mine], [ll], np.pi / 2)
            shares = {"own": _share(own_offset, width, min_frames),
                      "measure": measured[ll.id]["share"] if ll.id in measured else np.nan,
                      "nearest": _share(offset[nearest == k], width, min_frames)}
            if all(np.isnan(v) for v in shares.values()):
                continue
            under["n"] += 1
            for rule, share in shares.items():
                under[rule] += bool(share < 0.5)
            table.add_row(t.short, str(ll.id), f"{width:.1f}",
                          *("–" if np.isnan(shares[r]) else f"{shares[r]:.2f}" for r in ("own", "measure", "nearest")),
                          str(len(own_offset)))
        console.print(f"{t.short} done", highlight=False)
    console.print(table)
    console.print(f"wide lanelets under half of {under['n']}: own lanelets {under['own']}, lateral_spread "
                  f"{under['measure']}, nearest centreline {under['nearest']}", highlight=False)


if __name__ == "__main__":
    typer.run(main)
