"""The sweep driver's DVC operations (pipeline/sweep/stale.py), through DVC's API in the driver's process, on a
one-stage DVC repository: the status that ``dvc status`` would print, a commit that records a finished stage, and
a commit that fails named with DVC's reason while the others still go through."""
from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.sweep.stale import SweepError, commit, load_stages, stale_names


@pytest.fixture
def repo(tmp_path: Path) -> Path:
    from dvc.repo import Repo

    Repo.init(str(tmp_path), no_scm=True).close()
    (tmp_path / "dvc.yaml").write_text("stages:\n  make:\n    cmd: echo made > out.txt\n    outs: [out.txt]\n")
    return tmp_path


def test_status_and_commit_of_a_stage_run_outside_dvc(repo: Path) -> None:
    assert stale_names(repo) == {"make"}
    (repo / "out.txt").write_text("made\n")  # the stage's command, run as a sweep worker runs it
    assert commit(repo, ["make"]) == {"make": None}
    assert stale_names(repo) == set()
    assert "out.txt" in (repo / "dvc.lock").read_text()


def test_a_failed_commit_is_named_and_the_others_are_committed(repo: Path) -> None:
    (repo / "out.txt").write_text("made\n")
    errors = commit(repo, ["no-such-stage", "make"])
    assert errors["make"] is None and stale_names(repo) == set()
    assert "no-such-stage" in errors["no-such-stage"], errors


def test_a_broken_dvc_yaml_is_a_sweep_error_naming_the_file(repo: Path) -> None:
    (repo / "dvc.yaml").write_text("stages:\n  make: [not, a, stage]\n")
    with pytest.raises(SweepError, match=r"reading the pipeline \(dvc\.yaml\) failed: .*dvc\.yaml"):
        load_stages(repo)
    with pytest.raises(SweepError, match=r"dvc status failed: .*dvc\.yaml"):
        stale_names(repo)
