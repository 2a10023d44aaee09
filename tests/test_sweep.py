"""`h2c-stage sweep` on a real Dask scheduler and two `dask worker` processes on 127.0.0.1, on tiny params in
temporary git repositories: every training stage runs and is committed to dvc.lock (then `dvc repro` runs only
aggregate), with the numbers of a sequential `dvc repro`; a worker SIGKILLed in the middle of a run loses
nothing; a run with an impossible param fails alone and the sweep exits non-zero."""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from pipeline.tasks import PAPER_STREAM

pytest.importorskip("distributed")

RUNS = {"train-nomem@vanilla-0": "vanilla/bs0/seed0", "train-nomem@vanilla-1": "vanilla/bs0/seed1",
        "train-nomem@joint-0": "joint/bs0/seed0", "train-nomem@joint-1": "joint/bs0/seed1",
        "train@der-8-0": "der/bs8/seed0", "train@der-8-1": "der/bs8/seed1",
        "train@der-16-0": "der/bs16/seed0", "train@der-16-1": "der/bs16/seed1",
        "train-extra@er-0": "er/bs8/seed0", "train-extra@er-1": "er/bs8/seed1"}


def _env() -> dict[str, str]:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
           "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "3"}
    env.pop("PYTHONPATH", None)
    return env


def _run(cmd: list[str], cwd: Path, ok: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(cmd, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=900)
    if ok:
        assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc


def _stages_run(output: str) -> set[str]:
    return set(re.findall(r"Running stage '([^']+)'", output))


def _stale(repo: Path) -> set[str]:
    return set(json.loads(_run(["dvc", "status", "--json"], repo).stdout or "{}"))


def _metrics(repo: Path, run: str) -> dict:
    return json.loads((repo / "runs" / run / "metrics.json").read_text())


pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def template(tiny_template: Path) -> Path:
    """The session's tiny repository, nothing run yet (conftest.py; shared with the end-to-end modules)."""
    return tiny_template


@pytest.fixture(scope="module")
def sequential(tiny_sequential: Path) -> Path:
    """The same repository after a plain, sequential `dvc repro`: the reference numbers."""
    assert set(RUNS) <= _stages_run((tiny_sequential / "first_repro.log").read_text())
    return tiny_sequential


class Cluster:
    """`dask scheduler` and two `dask worker` processes (no nanny, one thread each) on 127.0.0.1."""

    def __init__(self, base: Path) -> None:
        self.file = base / "scheduler.json"
        self.procs: list[subprocess.Popen] = []
        self.scheduler = self._start(["dask", "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                      "--scheduler-file", str(self.file)], base / "scheduler.log")
        deadline = time.time() + 60
        while not self.file.exists() and time.time() < deadline:
            time.sleep(0.2)
        self.address = json.loads(self.file.read_text())["address"]
        self.workers = [self._start(["dask", "worker", self.address, "--nthreads", "1", "--no-nanny",
                                     "--host", "127.0.0.1", "--no-dashboard", "--name", f"w{i}"],
                                    base / f"worker{i}.log") for i in range(2)]
        from distributed import Client

        with Client(self.address, timeout=60) as client:
            client.wait_for_workers(2, timeout=60)

    def _start(self, cmd: list[str], log: Path) -> subprocess.Popen:
        proc = subprocess.Popen(cmd, cwd=log.parent, env=_env(), stdout=open(log, "w"), stderr=subprocess.STDOUT)
        self.procs.append(proc)
        return proc

    def stop(self) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                proc.terminate()
        for proc in reversed(self.procs):
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@pytest.fixture(scope="module")
def cluster(template: Path):
    c = Cluster(template.parent)
    yield c
    c.stop()


def test_sweep_runs_every_stale_run_with_the_sequential_numbers(template: Path, sequential: Path, cluster: Cluster) -> None:
    """From the sequential repository without its runs (and without the reference predictors' metrics, an upstream
    stage that the driver runs first), the sweep makes every run with the sequential numbers."""
    repo = template.parent / "swept"
    shutil.copytree(sequential, repo, symlinks=True)
    shutil.rmtree(repo / "runs")
    assert _stale(repo) == {*RUNS, "reference", "aggregate"}
    t0 = time.perf_counter()
    swept = _run(["h2c-stage", "sweep", "--address", cluster.address], repo)
    (template.parent / "sweep_timing.txt").write_text(f"{time.perf_counter() - t0:.1f}\n")
    assert "10 of 10 run(s) done" in swept.stdout, swept.stdout
    # every run byte-identical to the sequential one: aggregate's hash of runs/ is unchanged, nothing is stale
    assert _stale(repo) == set(), _run(["dvc", "status"], repo).stdout
    after = _run(["dvc", "repro"], repo)
    assert not _stages_run(after.stdout), after.stdout
    for name, run in RUNS.items():
        assert _metrics(repo, run) == _metrics(sequential, run), name
        assert (repo / "runs" / run / "sweep.log").read_text().count("$ python -m pipeline.stages.train") == 1
    assert not (repo / "runs" / "der" / "bs8" / "seed0" / "sweep.pid").exists()
    # the logs are neither git's nor DVC's business
    _run(["git", "add", "-A"], repo)
    assert not any(p.endswith("sweep.log") for p in _run(["git", "ls-files", "runs"], repo).stdout.split())


def test_a_worker_killed_mid_run_loses_nothing(sequential: Path, cluster: Cluster) -> None:
    repo = sequential.parent / "fault"
    shutil.copytree(sequential, repo, symlinks=True)
    run = "der/bs16/seed1"
    run_dir = repo / "runs" / run
    shutil.rmtree(run_dir)
    assert _stale(repo) == {"train@der-16-1", "aggregate"}
    sweep = subprocess.Popen(["h2c-stage", "sweep", "--address", cluster.address], cwd=repo, env=_env(),
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.time() + 300
        info = None
        while time.time() < deadline:  # the first task's checkpoint, while the run goes on
            if (run_dir / "checkpoint.pt").exists() and (run_dir / "sweep.pid").exists():
                info = json.loads((run_dir / "sweep.pid").read_text())
                break
            time.sleep(0.01)
        assert info is not None, "the run never wrote its first checkpoint"
        os.kill(info["pid"], signal.SIGSTOP)  # hold the run where it is (after T1), then lose its worker
        rows = json.loads((run_dir / "metrics.json").read_text())["rows_done"]
        assert len(rows) < 4, rows
        victim = next(w for w in cluster.workers if w.pid == info["worker_pid"])
        os.kill(victim.pid, signal.SIGKILL)
        victim.wait(timeout=10)
        for _ in range(100):  # the run's process dies with its worker (parent-death signal): no orphan
            if not _pid_alive(info["pid"]):
                break
            time.sleep(0.05)
        assert not _pid_alive(info["pid"]), "the killed worker's run process is still alive"
        out, _ = sweep.communicate(timeout=600)
    finally:
        if sweep.poll() is None:
            sweep.kill()
            sweep.wait()
    assert sweep.returncode == 0, out
    assert "1 of 1 run(s) done" in out, out
    log = (run_dir / "sweep.log").read_text()
    assert log.count("$ python -m pipeline.stages.train") == 2 and "resuming from checkpoint.pt" in log, log
    assert _metrics(repo, run) == _metrics(sequential, run)
    # the resumed run is byte-identical to the sequential one, and its timing.json is outside DVC's view
    # (.dvcignore): aggregate's hash of runs/ is unchanged, nothing is stale
    assert _stale(repo) == set()


def _pid_alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def test_a_run_with_an_impossible_param_fails_alone(sequential: Path) -> None:
    repo = sequential.parent / "failing"
    shutil.copytree(sequential, repo, symlinks=True)
    params = yaml.safe_load((repo / "params.yaml").read_text())
    params["methods"]["er"]["replay_batch"] = 0
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    shutil.rmtree(repo / "runs" / "der" / "bs8" / "seed0")
    assert _stale(repo) == {"train-extra@er-0", "train-extra@er-1", "train@der-8-0", "aggregate"}
    # a local cluster this time (no --address): two worker processes of the driver, on 127.0.0.1
    proc = _run(["h2c-stage", "sweep", "--workers", "2"], repo, ok=False)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 1, out
    assert "1 of 3 run(s) done" in out, out
    flat = re.sub(r"\s+", " ", re.sub(r"[│┃┌┐└┘├┤┬┴┼─━╭╮╰╯]", " ", out))
    for name in ("train-extra@er-0", "train-extra@er-1"):
        assert name in flat, out
    assert "runs/er/bs8/seed0/sweep.log" in flat, out
    assert "error: params.yaml: methods.er.replay_batch" in flat, out  # the stage's own message, named
    # der's rerun is byte-identical (aggregate's runs/ unchanged); the failed runs kept their outputs
    assert _stale(repo) == {"train-extra@er-0", "train-extra@er-1"}
    assert _metrics(repo, "der/bs8/seed0") == _metrics(sequential, "der/bs8/seed0")


def test_a_killed_driver_rerun_picks_up_where_it_was(sequential: Path, cluster: Cluster) -> None:
    repo = sequential.parent / "driver"
    shutil.copytree(sequential, repo, symlinks=True)
    run = "vanilla/bs0/seed1"
    run_dir = repo / "runs" / run
    shutil.rmtree(run_dir)
    shutil.rmtree(repo / "runs" / "er" / "bs8" / "seed1")
    assert _stale(repo) == {"train-nomem@vanilla-1", "train-extra@er-1", "aggregate"}
    driver = subprocess.Popen(["h2c-stage", "sweep", "--address", cluster.address, "--stages", "train-nomem@*"],
                              cwd=repo, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline, info = time.time() + 300, None
        while time.time() < deadline:
            if (run_dir / "checkpoint.pt").exists() and (run_dir / "sweep.pid").exists():
                info = json.loads((run_dir / "sweep.pid").read_text())
                break
            time.sleep(0.01)
        assert info is not None, "the run never wrote its first checkpoint"
        os.kill(info["pid"], signal.SIGSTOP)
        driver.kill()
        driver.wait(timeout=10)
        for _ in range(200):  # the scheduler cancels the dead driver's task: the worker ends the run's process
            if not _pid_alive(info["pid"]):
                break
            time.sleep(0.05)
        assert not _pid_alive(info["pid"]), "the dead driver's run is still running"
    finally:
        if driver.poll() is None:
            driver.kill()
            driver.wait()
    # only the matching stages ran (--stages); the rerun resumes the killed run from its checkpoint
    assert _stale(repo) == {"train-nomem@vanilla-1", "train-extra@er-1", "aggregate"}
    again = _run(["h2c-stage", "sweep", "--address", cluster.address], repo)
    assert "2 of 2 run(s) done" in again.stdout, again.stdout
    assert "resuming from checkpoint.pt" in (run_dir / "sweep.log").read_text()
    for name in (run, "er/bs8/seed1"):
        assert _metrics(repo, name) == _metrics(sequential, name), name
    assert _stale(repo) == set()  # both runs byte-identical to the sequential ones: aggregate up to date


def test_the_live_view_counts_runs_tasks_and_an_eta(tmp_path: Path) -> None:
    import io

    from rich.console import Console

    from pipeline.sweep.engine import Outcome, log_tail
    from pipeline.sweep.stale import StageSpec
    from pipeline.sweep.view import SweepView, failure_table

    specs = [StageSpec(f"train@der-8-{i}", f"python -m pipeline.stages.train --method der --seed {i}", ".",
                       f"runs/der/bs8/seed{i}", ()) for i in range(4)]
    for i, s in enumerate(specs):
        (tmp_path / s.run_dir).mkdir(parents=True)
    # seed 0: an earlier result (timing.json: 8 units of 10 s); seed 1: running, after T3, this sweep's sweep.pid
    (tmp_path / specs[0].run_dir / "timing.json").write_text(json.dumps(
        {"wall_time_s": [{"unit": f"T{k}", "train_s": 8.0, "eval_s": 2.0} for k in range(1, 9)]}))
    (tmp_path / specs[1].run_dir / "metrics.json").write_text(json.dumps({"rows_done": [0, 1, 2],
                                                                         "tasks": list(PAPER_STREAM.shorts)}))
    (tmp_path / specs[1].run_dir / "sweep.pid").write_text(json.dumps(
        {"sweep": "abc", "started": time.time() - 30, "device": "cpu", "pid": 1}))
    (tmp_path / specs[3].run_dir / "sweep.log").write_text("=== start\n$ cmd\nTraceback\nerror: boom\n=== exit 1 after 1.0 s\n")
    out = io.StringIO()
    view = SweepView(tmp_path, specs, slots=2, console=Console(file=out, force_terminal=True, width=120))
    view.sweep_id = "abc"
    outcomes = {s.name: Outcome(s.name, log=f"{s.run_dir}/sweep.log") for s in specs}
    outcomes[specs[0].name].state = "done"
    outcomes[specs[3].name].state, outcomes[specs[3].name].error = "failed", ["exit 1", *log_tail(tmp_path / specs[3].run_dir / "sweep.log")]
    assert view.eta_s(outcomes, {specs[1].name: time.time() - 30}) == pytest.approx((50 + 80) / 2, abs=1)
    with view:
        view.refresh(outcomes)
    text = out.getvalue()
    assert "1 done, 1 running, 1 waiting, 1 failed of 4" in text and "T3/8" in text and "ETA 1m05s" in text, text
    assert log_tail(tmp_path / specs[3].run_dir / "sweep.log")[-1] == "error: boom"
    table = io.StringIO()
    Console(file=table, width=200).print(failure_table(outcomes))
    assert "train@der-8-3" in table.getvalue() and "runs/der/bs8/seed3/sweep.log" in table.getvalue()
    assert "error: boom" in table.getvalue()


def test_upstream_repro_names_every_upstream_stage(monkeypatch, tmp_path: Path) -> None:
    """A stale simulate stage makes preprocess stale only once it has run (``dvc status`` compares
    deps with the files on disk), so the sweep's upstream ``dvc repro`` must name every upstream
    stage, not only those stale before it starts; with none stale it runs nothing."""
    from pipeline.sweep import engine

    calls: list[list[str]] = []
    monkeypatch.setattr(engine.subprocess, "run", lambda args, cwd: calls.append(args) or subprocess.CompletedProcess(args, 0))
    names = ["simulate@A", "preprocess@A", "reference"]
    engine.run_upstream(tmp_path, names, {"simulate@A"}, echo=lambda m: None)
    assert calls == [["dvc", "repro", *names]]
    engine.run_upstream(tmp_path, names, {"train@x"}, echo=lambda m: None)
    assert len(calls) == 1
