"""`h2c-stage sweep` on a real Dask scheduler and two `dask worker` processes on 127.0.0.1, on tiny params in
temporary git repositories: every training stage runs and is committed to dvc.lock (then `dvc repro` runs only
aggregate), with the numbers of a sequential `dvc repro`; the live view; the upstream stages it runs first. Faults
(a worker or the driver killed, an impossible param): tests/test_sweep_faults.py."""
from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from sweep_cluster import RUNS, Cluster, metrics, run_cmd, stale
from tiny_pipeline import stages_run

from pipeline.tasks import PAPER_STREAM

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def template(tiny_template: Path) -> Path:
    """The session's tiny repository, nothing run yet (conftest.py; shared with the end-to-end modules)."""
    return tiny_template


@pytest.fixture(scope="module")
def sequential(tiny_sequential: Path) -> Path:
    """The same repository after a plain, sequential `dvc repro`: the reference numbers."""
    assert set(RUNS) <= stages_run((tiny_sequential / "first_repro.log").read_text())
    return tiny_sequential


def test_sweep_runs_every_stale_run_with_the_sequential_numbers(template: Path, sequential: Path, cluster: Cluster) -> None:
    """From the sequential repository without its runs (and without the reference predictors' metrics, an upstream
    stage that the driver runs first), the sweep makes every run with the sequential numbers."""
    repo = template.parent / "swept"
    shutil.copytree(sequential, repo, symlinks=True)
    shutil.rmtree(repo / "runs")
    assert stale(repo) == {*RUNS, "reference", "aggregate"}
    assert set(json.loads(run_cmd(["dvc", "status", "--json"], repo).stdout)) == stale(repo)  # the driver reads DVC's
    swept = run_cmd(["h2c-stage", "sweep", "--address", cluster.address], repo)
    assert "10 of 10 run(s) done" in swept.stdout, swept.stdout
    # every run byte-identical to the sequential one: aggregate's hash of runs/ is unchanged, nothing is stale
    assert stale(repo) == set(), run_cmd(["dvc", "status"], repo).stdout
    after = run_cmd(["dvc", "repro"], repo)
    assert not stages_run(after.stdout), after.stdout
    for name, run in RUNS.items():
        assert metrics(repo, run) == metrics(sequential, run), name
        assert (repo / "runs" / run / "sweep.log").read_text().count("$ python -m pipeline.stages.train") == 1
    assert not (repo / "runs" / "der" / "bs8" / "seed0" / "sweep.pid").exists()
    # the logs are neither git's nor DVC's business
    run_cmd(["git", "add", "-A"], repo)
    assert not any(p.endswith("sweep.log") for p in run_cmd(["git", "ls-files", "runs"], repo).stdout.split())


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
