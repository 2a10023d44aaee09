"""End to end: the whole `dvc repro` (simulate -> preprocess -> reference, train runs -> aggregate) on tiny
params in a temporary git repository; then one method's setting changes and only its runs rerun. (A method of
another package: tests/test_plugin_e2e.py, on its own copy, so that a second worker runs it.)"""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import yaml
from tiny_pipeline import committed_copy
from tiny_pipeline import run_e2e as _run
from tiny_pipeline import stages_run as _stages_run

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def repo(tiny_sequential: Path) -> Path:
    """A copy of the session's tiny repository after its first `dvc repro`, committed (the tests change it)."""
    return committed_copy(tiny_sequential, "experiment")


def test_repro_makes_every_report(repo: Path) -> None:
    log = (repo / "first_repro.log").read_text()
    stages = _stages_run(log)
    expected_runs = {"train-nomem@vanilla-0", "train-nomem@vanilla-1", "train-nomem@joint-0", "train-nomem@joint-1",
                     "train@der-8-0", "train@der-8-1", "train@der-16-0", "train@der-16-1",
                     "train-extra@er-0", "train-extra@er-1"}
    assert expected_runs | {"reference", "aggregate"} <= stages
    reports = repo / "reports"
    for name in ("README.md", "metrics.json", "runs.csv", "sweep.json"):
        assert (reports / name).is_file(), name
    for name in ("fig6_R_matrices.png", "fig7_case_study.png", "fig8_per_task.png", "fig9_bwt_by_buffer.png",
                 "buffer_composition.png"):
        assert (reports / "figures" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    metrics = json.loads((reports / "metrics.json").read_text())
    assert set(metrics["groups"]) == {"I", "II", "III", "IV"}
    assert {"vanilla", "der", "joint", "er", "cv", "ctra"} <= set(metrics["groups"]["IV"])
    assert metrics["groups"]["IV"]["der"]["fde_avg"]["n"] == 2
    assert set(metrics["buffer_sizes"]["der"]) == {"bs8", "bs16"}
    readme = (reports / "README.md").read_text()
    assert "Table I:" in readme and "Table II" in readme and "Table IV" in readme
    assert "figures/fig7_case_study.png" in readme and "## What the numbers show" in readme
    assert "tracks/DR_USA_Intersection_MA.png" in readme  # Fig. 5
    assert (reports / "memory.csv").read_text().startswith("method,buffer,seed,after,task,slots")
    assert "not the paper's numbers" in readme
    # the run metrics are committed (DVC metrics, cache: false), the checkpoints are not
    tracked = _run(["git", "ls-files", "runs"], repo).stdout.split()
    assert "runs/der/bs16/seed1/metrics.json" in tracked and not any(p.endswith("checkpoint.pt") for p in tracked)
    assert "changed" not in _run(["dvc", "status"], repo).stdout


def test_changing_one_method_reruns_only_its_runs_and_diff_shows_it(repo: Path) -> None:
    params = yaml.safe_load((repo / "params.yaml").read_text())
    params["methods"]["der"]["alpha"] = 0.25
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    status = _run(["dvc", "status"], repo).stdout
    stale = set(re.findall(r"^(\S+):$", status, flags=re.M))
    assert stale == {"train@der-8-0", "train@der-8-1", "train@der-16-0", "train@der-16-1"}, status
    second = _run(["dvc", "repro"], repo)
    assert _stages_run(second.stdout) == stale | {"aggregate"}, second.stdout
    assert "stale checkpoint removed, starting over" in second.stdout
    _run(["git", "add", "-A"], repo)
    _run(["git", "commit", "-qm", "der alpha 0.25"], repo)
    diff = _run(["dvc", "metrics", "diff", "HEAD~1", "--targets", "reports/metrics.json"], repo).stdout
    assert "groups.IV.der.fde_avg.mean" in diff
    assert "groups.IV.er.fde_avg.mean" not in diff  # ER did not rerun: no change
    report = _run(["h2c-report", "diff", "HEAD~1", "HEAD"], repo).stdout
    assert "→" in report and "DER" in report and "cell(s) changed" in report
    tables = _run(["h2c-report", "tables", "-f", "csv"], repo).stdout
    assert tables.startswith("table,method,column,mean,std,n,best,significant")
    noop = _run(["dvc", "repro"], repo).stdout
    assert not _stages_run(noop), noop
