"""`h2c-stage profile`: switching params.yaml between the default and the paper profile."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml

from pipeline.errors import InputError
from pipeline.profiles import apply_profile

ROOT = Path(__file__).resolve().parents[1]


def test_paper_profile_and_back(tmp_path: Path) -> None:
    params = tmp_path / "params.yaml"
    shutil.copy(ROOT / "params.yaml", params)
    original = yaml.safe_load(params.read_text())
    changed = apply_profile("paper", params, ROOT / "profiles")
    paper = yaml.safe_load(params.read_text())
    assert {"simulate.profile", "sweep.seeds", "sweep.buffer_sizes", "preprocess.raster_resolution"} <= set(changed)
    assert paper["simulate"]["profile"] == "paper" and paper["sweep"]["seeds"] == list(range(10))
    assert paper["sweep"]["buffer_sizes"] == [500, 1000, 2000, 4000] and paper["sweep"]["main_buffer"] == 2000
    assert paper["train"] == original["train"] and paper["methods"] == original["methods"]  # untouched sections
    assert "# The paper's protocol" in params.read_text()  # comments kept
    apply_profile("default", params, ROOT / "profiles")
    assert yaml.safe_load(params.read_text()) == original  # the shipped params.yaml is the default profile


def test_profile_errors(tmp_path: Path) -> None:
    params = tmp_path / "params.yaml"
    shutil.copy(ROOT / "params.yaml", params)
    with pytest.raises(InputError, match="no such profile; known: default, paper"):
        apply_profile("huge", params, ROOT / "profiles")
    (tmp_path / "bad.yaml").write_text("sweep:\n  seedz: [1]\n")
    with pytest.raises(InputError, match="key 'sweep.seedz' is not in params.yaml"):
        apply_profile("bad", params, tmp_path)
