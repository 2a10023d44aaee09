"""End to end: the samples that `dvc repro` writes on tiny params in a temporary git repository (the session's
tiny repository, tests/tiny_pipeline.py), and their lock."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import polars as pl
import pyarrow.parquet as pq
import pytest
import yaml

from pipeline.data.loader import load_samples
from pipeline.params import params_hash
from pipeline.data.samples import META_PARAMS_HASH, META_SCHEMA_VERSION, META_SHAPES, SCHEMA_VERSION, stage_params
from pipeline.tasks import PAPER_STREAM
from tiny_pipeline import TINY_STREAM, run_e2e

pytestmark = pytest.mark.slow

SCENARIOS = [t.scenario for t in PAPER_STREAM.tasks[:TINY_STREAM]]
COLUMNS = {
    "scenario", "split", "case_id", "track_id", "origin_x", "origin_y", "origin_psi", "speed_now", "speed_final",
    "heading_now", "heading_final", "agents", "agents_valid", "future", "raster",
}


@pytest.fixture(scope="module")
def repo(tiny_sequential: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the session's tiny repository after its sequential ``dvc repro`` (conftest.py): its simulate and
    preprocess stages wrote the samples checked here."""
    repo = tmp_path_factory.mktemp("pipeline") / "repo"
    shutil.copytree(tiny_sequential, repo, symlinks=True)
    return repo


def _expected_train_rows(csv: Path, cap: int) -> int:
    """Cars with all 40 frames, at most ``cap`` per case: computed from the CSV independently."""
    tracks = pl.read_csv(csv, schema_overrides={"track_id": pl.String})
    complete = (
        tracks.filter(pl.col("agent_type") == "car")
        .group_by("case_id", "track_id").agg(pl.col("frame_id").n_unique().alias("n"))
        .filter(pl.col("n") == 40)
        .group_by("case_id").agg(pl.len().clip(upper_bound=cap).alias("k"))
    )
    return int(complete["k"].sum())


def test_repro_writes_samples_per_scenario_and_split(repo: Path) -> None:
    params = yaml.safe_load((repo / "params.yaml").read_text())
    cap = params["preprocess"]["max_targets_per_case"]
    profile = params["simulate"]["profiles"][params["simulate"]["profile"]]
    for scenario in SCENARIOS:
        short = params["stream"][scenario]["short"]
        expected_hash = params_hash(stage_params(params["preprocess"], scenario))
        for split in ("train", "val"):
            path = repo / "data" / "samples" / split / f"{scenario}.parquet"
            pf = pq.ParquetFile(path)
            assert set(pf.schema_arrow.names) == COLUMNS
            meta = pf.schema_arrow.metadata
            assert meta[META_SCHEMA_VERSION].decode() == SCHEMA_VERSION
            assert meta[META_PARAMS_HASH].decode() == expected_hash
            shapes = json.loads(meta[META_SHAPES])
            assert pf.metadata.row_group(0).column(0).compression == "ZSTD"
            csv = repo / "data" / "raw" / "simulated" / split / f"{scenario}_{split}.csv"
            n = pf.metadata.num_rows
            if split == "train":
                assert n == _expected_train_rows(csv, cap) >= profile["train_samples"][short]
            else:
                assert n == profile["val_cases"][short] == pl.read_csv(csv)["case_id"].n_unique()
            table = pq.read_table(path, columns=["scenario", "split"])
            assert set(table["scenario"].to_pylist()) == {scenario}
            assert set(table["split"].to_pylist()) == {split}
            samples = load_samples(path)
            assert len(samples) == n
            assert samples.tensors["raster"].shape[1:] == (shapes["C"], shapes["H"], shapes["W"])


def test_repro_is_up_to_date_and_locked(repo: Path) -> None:
    lock = yaml.safe_load((repo / "dvc.lock").read_text())
    assert {f"preprocess@{s}" for s in SCENARIOS} | {f"simulate@{s}" for s in SCENARIOS} <= set(lock["stages"])
    status = run_e2e(["dvc", "status", *(f"{stage}@{s}" for stage in ("simulate", "preprocess") for s in SCENARIOS)], repo)
    assert "changed" not in status.stdout, status.stdout


def test_bytecode_beside_the_code_changes_no_stage(repo: Path) -> None:
    """Python writes ``__pycache__`` beside every module it imports (tests, ``h2c-report``, the stages themselves,
    unless PYTHONDONTWRITEBYTECODE is set); the code directories that stages depend on (h2c/,
    pipeline/train/learners/) must hash the same with and without it (.dvcignore), or every run looks stale."""
    code = ("h2c", "pipeline")
    for cache in [c for d in code for c in (repo / d).rglob("__pycache__")]:  # what the stages' runs wrote
        shutil.rmtree(cache)
    before = run_e2e(["dvc", "status", "--json"], repo).stdout
    beside = {k: v for k, v in os.environ.items() if k != "PYTHONPYCACHEPREFIX"}  # a prefix puts it elsewhere
    subprocess.run([sys.executable, "-m", "compileall", "-q", *code], cwd=repo, check=True, env=beside)
    assert (repo / "h2c" / "__pycache__").is_dir() and (repo / "pipeline" / "train" / "learners" / "__pycache__").is_dir()
    assert run_e2e(["dvc", "status", "--json"], repo).stdout == before
