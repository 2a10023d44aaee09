"""Shared fixtures: one tiny-params repository, run once per test session (per xdist worker: the end-to-end
modules share the xdist group "tiny_repo", so one worker builds it) and copied by the tests that change it."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from tiny_pipeline import make_tiny_repo


def run_in(repo: Path, cmd: list[str]) -> subprocess.CompletedProcess[str]:
    """``cmd`` in ``repo`` with this interpreter's scripts first on PATH; a failure shows its output."""
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    env.pop("PYTHONPATH", None)
    proc = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc


@pytest.fixture(scope="session")
def tiny_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A git + DVC repository on tiny params (tests/tiny_pipeline.py), committed, nothing run yet. Read-only:
    copy it (``shutil.copytree(..., symlinks=True)``) to change it."""
    repo = make_tiny_repo(tmp_path_factory.mktemp("tiny") / "template")
    run_in(repo, ["git", "add", "-A"])
    run_in(repo, ["git", "commit", "-qm", "template"])
    return repo


@pytest.fixture(scope="session")
def tiny_sequential(tiny_template: Path) -> Path:
    """The template after a plain, sequential ``dvc repro`` (its log in ``first_repro.log``): the reference
    numbers. Read-only, as the template."""
    import shutil

    repo = tiny_template.parent / "sequential"
    shutil.copytree(tiny_template, repo, symlinks=True)
    (repo / "first_repro.log").write_text(run_in(repo, ["dvc", "repro"]).stdout)
    return repo
