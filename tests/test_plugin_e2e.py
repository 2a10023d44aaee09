"""End to end: a method of another package joins the tiny-params pipeline through its entry point (README, "Add
your own method"), on its own copy of the session's tiny repository (a module of its own, so that another worker
runs it beside tests/test_experiment_e2e.py)."""
from __future__ import annotations

import re
import shutil
import sys
from pathlib import Path

import pytest
import yaml
from tiny_pipeline import committed_copy
from tiny_pipeline import run_e2e as _run
from tiny_pipeline import stages_run as _stages_run

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def repo(tiny_sequential: Path) -> Path:
    """A copy of the session's tiny repository after its first `dvc repro`, committed (the test changes it)."""
    return committed_copy(tiny_sequential, "plugin")


def test_a_method_of_another_package_joins_through_its_entry_point(repo: Path, tmp_path: Path) -> None:
    """README, "Add your own method": examples/fifo_er installed as a package (here into a folder on PYTHONPATH)
    registers itself; listed in params.yaml, its runs are new stages and its row is in the tables."""
    shutil.copytree(ROOT / "examples" / "fifo_er", tmp_path / "fifo_er")
    site = tmp_path / "site"
    _run([sys.executable, "-m", "pip", "install", "-q", "--no-build-isolation", "--no-deps", "--target", str(site),
          str(tmp_path / "fifo_er")], repo)
    listed = _run(["h2c-report", "methods"], repo, pythonpath=site).stdout
    assert "fifo_er" in listed and "ER (FIFO memory)" in listed
    params = yaml.safe_load((repo / "params.yaml").read_text())
    params["methods"]["fifo_er"] = {"replay_batch": 4}
    params["sweep"]["extra_methods"] = [*params["sweep"]["extra_methods"], "fifo_er"]
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    status = _run(["dvc", "status"], repo, pythonpath=site).stdout
    assert set(re.findall(r"^(\S+):$", status, flags=re.M)) == {"train-extra@fifo_er-0", "train-extra@fifo_er-1",
                                                                  "aggregate"}, status
    third = _run(["dvc", "repro"], repo, pythonpath=site)
    assert _stages_run(third.stdout) == {"train-extra@fifo_er-0", "train-extra@fifo_er-1", "aggregate"}, third.stdout
    tables = _run(["h2c-report", "tables", "-g", "IV", "-m", "fde", "-f", "markdown"], repo).stdout
    assert "| ER (FIFO memory) |" in tables  # the label comes from reports/sweep.json: no plug-in needed to read it
    # without the package the method is unknown, and the stage says so in one line
    missing = _run(["python", "-m", "pipeline.stages.train", "--method", "fifo_er", "--seed", "0", "--buffer-size", "8"],
                   repo, ok=False)
    assert missing.returncode == 1 and "unknown method 'fifo_er'" in missing.stdout + missing.stderr

