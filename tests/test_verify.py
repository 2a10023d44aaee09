"""h2c-stage verify: reproduce stages in a clean clone of HEAD and compare their outputs' md5 with dvc.lock."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.verify import VerifyError, verify

DVC_YAML = """stages:
  make:
    cmd: python -c "open('out.txt', 'w').write('same bytes every time')"
    outs: [out.txt]
  after:
    cmd: python -c "import random; open('noisy.txt', 'w').write(str(random.random()))"
    deps: [out.txt]
    outs: [noisy.txt]
"""


def _git(repo: Path, *args: str) -> None:
    subprocess.run(["git", "-c", "user.email=t@example.com", "-c", "user.name=t", *args], cwd=repo, check=True,
                   capture_output=True)


@pytest.fixture()
def repo(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("PATH", f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    subprocess.run(["dvc", "init", "-q"], cwd=repo, check=True)
    (repo / "dvc.yaml").write_text(DVC_YAML)
    (repo / ".gitignore").write_text("/out.txt\n/noisy.txt\n")
    subprocess.run(["dvc", "repro", "-q"], cwd=repo, check=True)
    _git(repo, "add", "-A")
    _git(repo, "commit", "-qm", "pipeline")
    return repo


def test_a_deterministic_stage_matches_and_a_noisy_one_is_reported(repo: Path) -> None:
    commit, checks = verify(repo, ("make",), echo=lambda s: None)
    assert len(commit) == 40
    assert [(c.stage, c.path, c.matches) for c in checks] == [("make", "out.txt", True)]
    _, checks = verify(repo, ("after",), echo=lambda s: None)  # pulls in its upstream stage too
    assert {(c.stage, c.matches) for c in checks} == {("make", True), ("after", False)}


def test_a_failing_reproduction_is_a_clear_error(repo: Path) -> None:
    with pytest.raises(VerifyError, match="dvc repro no-such-stage failed in the clone"):
        verify(repo, ("no-such-stage",), echo=lambda s: None)


def test_the_command_reports_a_failed_reproduction_in_one_message(repo: Path) -> None:
    proc = subprocess.run(["h2c-stage", "verify", "no-such-stage"], cwd=repo, capture_output=True, text=True)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    out = proc.stdout + proc.stderr
    assert "error: dvc repro no-such-stage failed in the clone" in out and "Traceback" not in out, out
