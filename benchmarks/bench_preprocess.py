"""Preprocessing throughput and peak memory.

Simulates the tracks of a ``simulate.profiles`` profile (``default``: 320 train samples and 60
val cases per scenario; ``paper``: Table I's counts, about 250,000 training samples) into a
temporary directory (or reuses ``--raw``), then preprocesses every scenario and split, each
scenario in a fresh process, and prints per scenario: samples, wall seconds, samples/s, CPU
seconds (all threads; on a shared machine samples per CPU second is the steadier number) and
the process's peak RSS (``resource.getrusage``, the whole process: map, raster, tracks, chunks).
Seconds cover the stage's work (map rasterisation, CSV read + validation, samples, Parquet
write), not interpreter start-up or imports. Targets on 2 cores: >= 1,500 samples/s, <= 4 GiB.
``--tile K`` repeats the simulated cases K times (renumbered), e.g. ``--only GL --tile 250`` on
the default profile gives about the paper's GL size without the long simulation.

    python benchmarks/bench_preprocess.py --profile default
    python benchmarks/bench_preprocess.py --profile default --only GL --tile 250
    python benchmarks/bench_preprocess.py --profile paper --keep /tmp/h2c-paper   # long: simulation
"""
from __future__ import annotations

import multiprocessing as mp
import resource
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from queue import Empty
from typing import Any, Optional

import typer
from rich.console import Console
from rich.table import Table

from pipeline.params import get, load_params
from pipeline.tasks import PAPER_STREAM

ROOT = Path(__file__).resolve().parents[1]


def _simulate(raw: Path, maps_dir: Path, scenario: str, short: str, section: dict, profile: dict, queue: mp.Queue) -> None:
    from pipeline.data.interaction import write_tracks
    from pipeline.data.maps import load_scenario_map
    from pipeline.sim.config import SimConfig
    from pipeline.sim.simulate import simulate_scenario

    out = simulate_scenario(load_scenario_map(maps_dir, scenario), scenario, profile["train_samples"][short],
                            profile["val_cases"][short], int(section["seed"]), SimConfig.from_params(section, task=short))
    for split, df in out.items():
        write_tracks(df, raw / split / f"{scenario}_{split}.csv", float_precision=3)
    queue.put({})


def _preprocess(raw: Path, maps_dir: Path, out: Path, scenario: str, preprocess: dict, queue: mp.Queue) -> None:
    from rich.console import Console

    from pipeline.stages.preprocess import preprocess_scenario

    start, cpu0 = time.perf_counter(), _cpu_seconds()
    summaries = preprocess_scenario(raw, maps_dir, out, scenario, ("train", "val"), preprocess,
                                    console=Console(quiet=True))
    seconds, cpu = time.perf_counter() - start, _cpu_seconds() - cpu0
    peak_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # ru_maxrss is KiB on Linux
    queue.put({"samples": {s.split: s.samples for s in summaries}, "seconds": seconds, "cpu": cpu, "peak_gib": peak_gib})


def _cpu_seconds() -> float:
    """User + system CPU time of this process, all threads (s)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _tile(src: Path, dst: Path, scenario: str, copies: int) -> None:
    """Repeat each split's cases ``copies`` times with renumbered case ids (scale test)."""
    import polars as pl

    from pipeline.data.interaction import read_tracks, write_tracks

    for split in ("train", "val"):
        df = read_tracks(src / split / f"{scenario}_{split}.csv", split=split)
        n = int(df["case_id"].max())
        write_tracks(pl.concat([df.with_columns(pl.col("case_id") + k * n) for k in range(copies)]),
                     dst / split / f"{scenario}_{split}.csv")


def _in_child(target: Callable[..., None], *args: Any) -> dict[str, Any]:
    """Run ``target(*args, queue)`` in a fresh process; returns what it put on the queue."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=target, args=(*args, queue))
    proc.start()
    while True:  # get before join (a queued item keeps the child alive); stop if it died
        try:
            result = queue.get(timeout=1.0)
            break
        except Empty:
            if not proc.is_alive():
                raise SystemExit(f"{target.__name__} failed with exit code {proc.exitcode}") from None
    proc.join()
    return result


def main(
    profile: str = typer.Option("default", "--profile", help="default | paper (simulate.profiles in params.yaml)."),
    params: Path = typer.Option(ROOT / "params.yaml", "--params", help="Parameters file."),
    only: Optional[list[str]] = typer.Option(None, "--only", help="Short task names to run (e.g. GL); default all."),
    raw: Optional[Path] = typer.Option(None, "--raw", help="Reuse simulated tracks here instead of simulating."),
    keep: Optional[Path] = typer.Option(None, "--keep", help="Work in this directory (kept) instead of a temp dir."),
    tile: int = typer.Option(1, "--tile", help="Repeat the simulated cases this many times (scale without the long simulation)."),
) -> None:
    p = load_params(params)
    prof = get(p, f"simulate.profiles.{profile}")
    maps_dir = ROOT / get(p, "data.maps_dir")
    tasks = [t for t in PAPER_STREAM.tasks if not only or t.short in only]
    console = Console()
    with tempfile.TemporaryDirectory(prefix="h2c-bench-") as tmp:
        work = keep or Path(tmp)
        raw_dir = raw or work / "raw"
        if raw is None:
            for t in tasks:
                start = time.perf_counter()
                _in_child(_simulate, raw_dir, maps_dir, t.scenario, t.short, get(p, "simulate"), prof)
                console.print(f"simulated {t.short} in {time.perf_counter() - start:.1f} s")
        if tile > 1:
            for t in tasks:
                _tile(raw_dir, work / "tiled", t.scenario, tile)
            raw_dir = work / "tiled"
        table = Table(title=f"preprocess, profile {profile}")
        for col in ("task", "train", "val", "seconds", "samples/s", "CPU s", "samples/CPU s", "peak RSS (GiB)"):
            table.add_column(col, justify="right")
        total_n = total_s = total_cpu = peak = 0.0
        totals: dict[str, int] = {}
        for t in tasks:
            r = _in_child(_preprocess, raw_dir, maps_dir, work / "samples", t.scenario, get(p, "preprocess"))
            n = sum(r["samples"].values())
            total_n, total_s, peak = total_n + n, total_s + r["seconds"], max(peak, r["peak_gib"])
            total_cpu += r["cpu"]
            totals = {k: totals.get(k, 0) + r["samples"][k] for k in ("train", "val")}
            table.add_row(t.short, str(r["samples"]["train"]), str(r["samples"]["val"]), f"{r['seconds']:.1f}",
                          f"{n / r['seconds']:.0f}", f"{r['cpu']:.1f}", f"{n / r['cpu']:.0f}", f"{r['peak_gib']:.2f}")
        table.add_row("all", str(totals["train"]), str(totals["val"]), f"{total_s:.1f}", f"{total_n / total_s:.0f}", f"{total_cpu:.1f}",
                      f"{total_n / total_cpu:.0f}", f"{peak:.2f}")
        console.print(table)


if __name__ == "__main__":
    typer.run(main)
