"""Wall time of the training runs: `h2c-stage sweep` on local Dask workers against sequential `dvc repro`.

    python benchmarks/bench_sweep.py                      # every run of the default profile, 2 workers (about 1 h)
    python benchmarks/bench_sweep.py --seeds 0            # only the runs of seed 0 (a third of the stages)
    python benchmarks/bench_sweep.py --stages 'train*-200-0' --stages 'train-*-0'   # the main-buffer runs of seed 0
    python benchmarks/bench_sweep.py --tiny               # tiny params (as the tests): checks the benchmark itself
    python benchmarks/bench_sweep.py --fresh-clone        # also: `make repro` in a fresh clone (set-up included)
    python benchmarks/bench_sweep.py --rev 485f5b1 ...    # the same at another commit (its own code throughout)

Run from the repository root, with the venv active. The repository is cloned (committed state) into a
temporary directory; its upstream stages (simulate, preprocess, reference) run once by `dvc repro`, then two
copies of that clone time the same training stages: `dvc repro <stages>` (one after another) and
`h2c-stage sweep --workers N --stages <stages>` (the clone's own code: `python -c` in the clone, not the
installed entry point); their metrics.json must be equal. Each run's user and system CPU time and minor
page faults (its timing.json, where the commit records them) are printed for both: system time above
~10 % of a run's CPU time means the run's allocator gives memory back to the kernel after every step (the
cause of the sweep's half speed before). Nothing here is a test: the numbers go into the README.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

import typer

def _env() -> dict[str, str]:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
           "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    env.pop("PYTHONPATH", None)
    return env


def _time(cmd: list[str], cwd: Path) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=cwd, env=_env(), capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return time.perf_counter() - t0


def _sweep_cmd(workers: int, names: list[str]) -> list[str]:
    """``h2c-stage sweep`` with the clone's own code (cwd first on sys.path; Dask's spawned workers inherit it)."""
    argv = ["h2c-stage", "sweep", "--workers", str(workers), *(a for n in names for a in ("--stages", n))]
    return [sys.executable, "-c", f"import sys; sys.argv = {argv!r}; from pipeline.cli import app; app()"]


def _cpu_table(label: str, repo: Path, specs: list) -> None:
    """Each run's process CPU times from its timing.json (absent before the commit that records them)."""
    rows = []
    for s in specs:
        try:
            proc = json.loads((repo / s.run_dir / "timing.json").read_text()).get("process") or {}
        except (OSError, ValueError):
            proc = {}
        if proc:
            cpu = proc["user_s"] + proc["system_s"]
            rows.append((s.name, proc["user_s"], proc["system_s"], proc["system_s"] / cpu if cpu else 0.0,
                         proc["minor_faults"]))
    if not rows:
        print(f"{label}: no per-run CPU times (timing.json without 'process' at this commit)", flush=True)
        return
    print(f"{label}: run, user s, system s, system share, minor faults", flush=True)
    for name, user, system, share, faults in rows:
        print(f"  {name:28s} {user:8.1f} {system:8.1f} {share:6.1%} {faults:>10,}", flush=True)
    worst = max(r[3] for r in rows)
    print(f"  largest system share {worst:.1%} (target <= 10 %)", flush=True)


def _tiny(repo: Path) -> None:
    """The tests' tiny params (tests/tiny_pipeline.py), committed in the clone."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from tiny_pipeline import write_tiny_params

    write_tiny_params(repo)
    subprocess.run(["git", "-c", "user.email=bench@example.com", "-c", "user.name=bench", "commit", "-qam", "tiny"],
                   cwd=repo, check=True)


def main(workers: int = typer.Option(2, help="Local Dask worker processes of the sweep."),
         seeds: Optional[list[int]] = typer.Option(None, "--seeds", help="Only the runs of these seeds (repeatable)."),
         stages: Optional[list[str]] = typer.Option(None, "--stages", help="Only the training stages matching this glob (repeatable)."),
         tiny: bool = typer.Option(False, "--tiny", help="Tiny params (minutes): checks the benchmark, times nothing useful."),
         fresh_clone: bool = typer.Option(False, "--fresh-clone", help="Also time `make repro` in a fresh clone."),
         rev: Optional[str] = typer.Option(None, "--rev", help="Benchmark this commit instead of HEAD."),
         skip_sequential: bool = typer.Option(False, "--skip-sequential", help="Time the sweep only."),
         keep: Optional[Path] = typer.Option(None, "--keep", help="Work in this directory and keep it (default: a temporary one).")) -> None:
    sys.path.insert(0, str(Path.cwd()))
    from pipeline.sweep.stale import load_stages, select

    root = Path.cwd()
    work = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        base = work / "base"
        subprocess.run(["git", "clone", "-q", str(root), str(base)], check=True)
        if rev:
            subprocess.run(["git", "checkout", "-q", rev], cwd=base, check=True)
        if tiny:
            _tiny(base)
        specs, upstream = load_stages(base)
        if seeds:
            specs = [s for s in specs if any(s.name.endswith(f"-{seed}") for seed in seeds)]
        specs = select(specs, stages)
        names = [s.name for s in specs]
        upstream_s = _time(["dvc", "repro", *upstream], base)
        print(f"upstream stages ({len(upstream)}: simulate, preprocess, reference), dvc repro: {upstream_s:.1f} s", flush=True)
        seq, par = work / "sequential", work / "sweep"
        for d in (seq, par) if not skip_sequential else (par,):
            shutil.copytree(base, d, symlinks=True)
        par_s = _time(_sweep_cmd(workers, names), par)
        print(f"{len(names)} training stage(s), h2c-stage sweep --workers {workers}: {par_s:.1f} s ({par_s / 60:.1f} min)",
              flush=True)
        _cpu_table("sweep", par, specs)
        if not skip_sequential:
            seq_s = _time(["dvc", "repro", *names], seq)
            print(f"{len(names)} training stage(s), sequential dvc repro: {seq_s:.1f} s ({seq_s / 60:.1f} min)",
                  flush=True)
            _cpu_table("sequential", seq, specs)
            differ = [s.name for s in specs
                      if json.loads((seq / s.run_dir / "metrics.json").read_text())
                      != json.loads((par / s.run_dir / "metrics.json").read_text())]
            print(f"speed-up {seq_s / par_s:.2f}x (target >= 1.8x with 2 workers on 2 cores); metrics.json "
                  + ("equal in every run" if not differ else f"DIFFER in {', '.join(differ)}"), flush=True)
        left = subprocess.run(["dvc", "status", *names], cwd=par, env=_env(), capture_output=True, text=True).stdout
        print("dvc status of the swept stages: " + ("up to date" if "changed" not in left else left.strip()), flush=True)
        if fresh_clone:
            clone = work / "fresh"
            subprocess.run(["git", "clone", "-q", str(root), str(clone)], check=True)
            if tiny:
                _tiny(clone)
            setup = _time(["make", "setup"], clone)
            repro = _time(["make", "repro", f"WORKERS={workers}"], clone)
            figures = sorted(p.name for p in (clone / "reports" / "figures").glob("*.png"))
            print(f"fresh clone: set-up {setup / 60:.1f} min, make repro (sweep + dvc repro) {repro / 60:.1f} min, "
                  f"total {(setup + repro) / 60:.1f} min (target <= 25 min); figures: {', '.join(figures)}", flush=True)
    finally:
        if keep is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    typer.run(main)
