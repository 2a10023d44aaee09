"""`h2c-stage sweep` under faults, on copies of the tiny repository after its sequential `dvc repro` (conftest.py)
and a Dask scheduler with two workers on 127.0.0.1 of its own: a worker SIGKILLed in the middle of a run loses
nothing; a run with an impossible param fails alone and the sweep exits non-zero; a killed driver's rerun picks up
where it was. Each rerun has the sequential numbers."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml
from sweep_cluster import Cluster, copy_without_runs, metrics, pid_alive, run_cmd, stale, sweep_env

pytestmark = pytest.mark.slow


def test_a_worker_killed_mid_run_loses_nothing(tiny_sequential: Path, cluster: Cluster) -> None:
    sequential, run = tiny_sequential, "der/bs16/seed1"
    repo = copy_without_runs(sequential, "fault", run)
    run_dir = repo / "runs" / run
    assert stale(repo) == {"train@der-16-1", "aggregate"}
    sweep = subprocess.Popen(["h2c-stage", "sweep", "--address", cluster.address], cwd=repo, env=sweep_env(),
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
            if not pid_alive(info["pid"]):
                break
            time.sleep(0.05)
        assert not pid_alive(info["pid"]), "the killed worker's run process is still alive"
        out, _ = sweep.communicate(timeout=600)
    finally:
        if sweep.poll() is None:
            sweep.kill()
            sweep.wait()
    assert sweep.returncode == 0, out
    assert "1 of 1 run(s) done" in out, out
    log = (run_dir / "sweep.log").read_text()
    assert log.count("$ python -m pipeline.stages.train") == 2 and "resuming from checkpoint.pt" in log, log
    assert metrics(repo, run) == metrics(sequential, run)
    # the resumed run is byte-identical to the sequential one, and its timing.json is outside DVC's view
    # (.dvcignore): aggregate's hash of runs/ is unchanged, nothing is stale
    assert stale(repo) == set()


def test_a_run_with_an_impossible_param_fails_alone(tiny_sequential: Path) -> None:
    sequential = tiny_sequential
    repo = copy_without_runs(sequential, "failing", "der/bs8/seed0")
    params = yaml.safe_load((repo / "params.yaml").read_text())
    params["methods"]["er"]["replay_batch"] = 0
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    assert stale(repo) == {"train-extra@er-0", "train-extra@er-1", "train@der-8-0", "aggregate"}
    # a local cluster this time (no --address): two worker processes of the driver, on 127.0.0.1
    proc = run_cmd(["h2c-stage", "sweep", "--workers", "2"], repo, ok=False)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 1, out
    assert "1 of 3 run(s) done" in out, out
    flat = re.sub(r"\s+", " ", re.sub(r"[│┃┌┐└┘├┤┬┴┼─━╭╮╰╯]", " ", out))
    for name in ("train-extra@er-0", "train-extra@er-1"):
        assert name in flat, out
    assert "runs/er/bs8/seed0/sweep.log" in flat, out
    assert "error: params.yaml: methods.er.replay_batch" in flat, out  # the stage's own message, named
    # der's rerun is byte-identical (aggregate's runs/ unchanged); the failed runs kept their outputs
    assert stale(repo) == {"train-extra@er-0", "train-extra@er-1"}
    assert metrics(repo, "der/bs8/seed0") == metrics(sequential, "der/bs8/seed0")


def test_a_killed_driver_rerun_picks_up_where_it_was(tiny_sequential: Path, cluster: Cluster) -> None:
    sequential, run = tiny_sequential, "vanilla/bs0/seed1"
    repo = copy_without_runs(sequential, "driver", run, "er/bs8/seed1")
    run_dir = repo / "runs" / run
    assert stale(repo) == {"train-nomem@vanilla-1", "train-extra@er-1", "aggregate"}
    driver = subprocess.Popen(["h2c-stage", "sweep", "--address", cluster.address, "--stages", "train-nomem@*"],
                              cwd=repo, env=sweep_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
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
            if not pid_alive(info["pid"]):
                break
            time.sleep(0.05)
        assert not pid_alive(info["pid"]), "the dead driver's run is still running"
    finally:
        if driver.poll() is None:
            driver.kill()
            driver.wait()
    # only the matching stages ran (--stages); the rerun resumes the killed run from its checkpoint
    assert stale(repo) == {"train-nomem@vanilla-1", "train-extra@er-1", "aggregate"}
    again = run_cmd(["h2c-stage", "sweep", "--address", cluster.address], repo)
    assert "2 of 2 run(s) done" in again.stdout, again.stdout
    assert "resuming from checkpoint.pt" in (run_dir / "sweep.log").read_text()
    for name in (run, "er/bs8/seed1"):
        assert metrics(repo, name) == metrics(sequential, name), name
    assert stale(repo) == set()  # both runs byte-identical to the sequential ones: aggregate up to date
