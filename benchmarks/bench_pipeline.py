"""Wall time of the experiment pipeline as a user meets it (run from the repository root).

    python benchmarks/bench_pipeline.py                 # no-op `dvc repro`, `h2c-report tables`, `dvc status`
    python benchmarks/bench_pipeline.py --fresh-clone   # also: clone this repository, `make repro` there

Each quick command is timed ``--repeat`` times (median printed); the fresh clone once, with its
set-up and `dvc repro` parts from the Makefile's two steps. Nothing here is a test: the numbers
go into the README.
"""
from __future__ import annotations

import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import typer


def _time(cmd: list[str], cwd: Path) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    return time.perf_counter() - t0


def main(repeat: int = typer.Option(3, help="Repeats of each quick command."),
         fresh_clone: bool = typer.Option(False, "--fresh-clone", help="Also time `make repro` in a fresh clone.")) -> None:
    root = Path.cwd()
    for label, cmd in (("dvc repro (nothing changed)", ["dvc", "repro"]),
                       ("dvc status", ["dvc", "status"]),
                       ("h2c-report tables", ["h2c-report", "tables"])):
        times = [_time(cmd, root) for _ in range(repeat)]
        print(f"{label:32s} median {statistics.median(times):6.2f} s  (runs: {', '.join(f'{t:.2f}' for t in times)})")
    if fresh_clone:
        with tempfile.TemporaryDirectory() as tmp:
            clone = Path(tmp) / "clone"
            subprocess.run(["git", "clone", "-q", str(root), str(clone)], check=True)
            setup = _time(["make", "setup"], clone)
            repro = _time(["make", "repro"], clone)
            print(f"fresh clone: set-up {setup / 60:.1f} min, dvc repro {repro / 60:.1f} min, total {(setup + repro) / 60:.1f} min")


if __name__ == "__main__":
    typer.run(main)
