"""The Dask side of the sweep tests (tests/test_sweep.py, tests/test_sweep_faults.py): a scheduler and two workers on
127.0.0.1, the training stages of the tiny repository (tests/tiny_pipeline.py) and their run directories, and the
commands the tests run in its copies."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

#: The tiny repository's training stages and their run directories.
RUNS = {"train-nomem@vanilla-0": "vanilla/bs0/seed0", "train-nomem@vanilla-1": "vanilla/bs0/seed1",
        "train-nomem@joint-0": "joint/bs0/seed0", "train-nomem@joint-1": "joint/bs0/seed1",
        "train@der-8-0": "der/bs8/seed0", "train@der-8-1": "der/bs8/seed1",
        "train@der-16-0": "der/bs16/seed0", "train@der-16-1": "der/bs16/seed1",
        "train-extra@er-0": "er/bs8/seed0", "train-extra@er-1": "er/bs8/seed1"}


def sweep_env() -> dict[str, str]:
    """This interpreter's scripts first on PATH, one thread per run, no PYTHONPATH; a worker lost three times fails its
    task."""
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
           "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "3"}
    env.pop("PYTHONPATH", None)
    return env


def run_cmd(cmd: list[str], cwd: Path, ok: bool = True) -> subprocess.CompletedProcess[str]:
    """``cmd`` in ``cwd`` under :func:`sweep_env`; with ``ok``, a failure shows its output."""
    proc = subprocess.run(cmd, cwd=cwd, env=sweep_env(), capture_output=True, text=True, timeout=900)
    if ok:
        assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc


def copy_without_runs(repo: Path, name: str, *runs: str) -> Path:
    """A copy of ``repo`` beside it named ``name`` (symlinks kept), without the run directories ``runs``."""
    copy = repo.parent / name
    shutil.copytree(repo, copy, symlinks=True)
    for run in runs:
        shutil.rmtree(copy / "runs" / run)
    return copy


def stale(repo: Path) -> set[str]:
    """The stages ``dvc status`` reports stale in ``repo``: the sweep driver's own reading (DVC's API in this
    process, a DVC start-up saved per call; test_sweep checks it against the command's answer)."""
    from pipeline.sweep.stale import stale_names

    return stale_names(repo)


def metrics(repo: Path, run: str) -> dict:
    """``runs/<run>/metrics.json`` of ``repo``."""
    return json.loads((repo / "runs" / run / "metrics.json").read_text())


class Cluster:
    """`dask scheduler` and two `dask worker` processes (no nanny, one thread each) on 127.0.0.1."""

    def __init__(self, base: Path) -> None:
        self.file = base / "scheduler.json"
        self.procs: list[subprocess.Popen] = []
        self.scheduler = self._start(["dask", "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                      "--scheduler-file", str(self.file)], base / "scheduler.log")
        self.address = self._address(time.time() + 60)
        self.workers = [self._start(["dask", "worker", self.address, "--nthreads", "1", "--no-nanny",
                                     "--host", "127.0.0.1", "--no-dashboard", "--name", f"w{i}"],
                                    base / f"worker{i}.log") for i in range(2)]
        from distributed import Client

        with Client(self.address, timeout=60) as client:
            client.wait_for_workers(2, timeout=60)

    def _address(self, deadline: float) -> str:
        """The scheduler's address from its file, once the file is there and whole (the scheduler writes it after
        creating it: read too early, it is empty)."""
        while True:
            try:
                return json.loads(self.file.read_text())["address"]
            except (FileNotFoundError, json.JSONDecodeError):
                if time.time() >= deadline:
                    raise
                time.sleep(0.2)

    def _start(self, cmd: list[str], log: Path) -> subprocess.Popen:
        proc = subprocess.Popen(cmd, cwd=log.parent, env=sweep_env(), stdout=open(log, "w"), stderr=subprocess.STDOUT)
        self.procs.append(proc)
        return proc

    def stop(self) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                proc.terminate()
        for proc in reversed(self.procs):
            try:
                proc.wait(timeout=3)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False
