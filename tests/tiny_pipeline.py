"""The pipeline on tiny params in a temporary git + DVC repository: shared by the end-to-end tests
(tests/test_experiment_e2e.py, tests/test_plugin_e2e.py, tests/test_pipeline_e2e.py, tests/test_sweep.py,
tests/test_sweep_faults.py) and benchmarks/bench_sweep.py --tiny."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import yaml

from pipeline.tasks import PAPER_STREAM

ROOT = Path(__file__).resolve().parents[1]
#: Small values of every setting a built-in learner declares (the unit tests' runs and learners).
TINY_SETTINGS: dict[str, float | int] = {"alpha": 1.0, "beta": 1.0, "compare": 2, "replay_batch": 2, "penalty": 1.0,
                                         "gamma": 1.0}


def tiny_settings(method: str, **overrides: float | int) -> dict[str, float | int]:
    """The settings ``method`` declares (registry), at :data:`TINY_SETTINGS` (``overrides`` replace some)."""
    from pipeline.train.learners import get_method

    values = TINY_SETTINGS | overrides
    return {s.name: values[s.name] for s in get_method(method).settings}


#: The tiny stream: the paper's first four tasks, Groups I-IV of 1..4 tasks (a stream other than the paper's).
TINY_STREAM = 4


def tiny_params(params: dict[str, Any]) -> dict[str, Any]:
    """``params`` scaled down in place (the first 4 tasks, 24 training samples and 5 val cases per task, a
    4-channel model, two seeds of DER at buffers 8 and 16 plus ER, Vanilla and Joint) and returned."""
    shorts = [t.short for t in PAPER_STREAM.tasks[:TINY_STREAM]]
    params["stream"] = dict(list(params["stream"].items())[:TINY_STREAM])
    params["groups"] = {"I": 1, "II": 2, "III": 3, "IV": 4}
    params["simulate"]["profile"] = "tiny"
    params["simulate"]["profiles"] = {"tiny": {"train_samples": dict.fromkeys(shorts, 24),
                                               "val_cases": dict.fromkeys(shorts, 5)}}
    params["model"] = {"channels": 4, "depth": 1, "agent_hidden": 8, "groups": 2}
    params["train"]["snapshots"] = [1, 2, 4]
    params["sweep"] = {"seeds": [0, 1], "main_buffer": 8, "methods": ["der"], "buffer_sizes": [8, 16],
                       "extra_methods": ["er"], "memory_free": ["vanilla", "joint"]}
    params["report"]["case_study"] |= {"methods": ["vanilla", "der"], "min_travel": 0.0, "after": [1, 2]}
    return params


def write_tiny_params(repo: Path) -> None:
    """Rewrite ``repo/params.yaml`` with :func:`tiny_params`."""
    params = tiny_params(yaml.safe_load((repo / "params.yaml").read_text()))
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))


def make_tiny_repo(repo: Path) -> Path:
    """A git + DVC repository at ``repo`` with this checkout's code, dvc.yaml, maps and tiny params;
    nothing run or committed yet."""
    repo.mkdir(parents=True, exist_ok=True)
    for name in ("pipeline", "h2c"):
        shutil.copytree(ROOT / name, repo / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("dvc.yaml", "params.yaml", ".gitignore", ".dvcignore"):
        shutil.copy(ROOT / name, repo / name)
    (repo / "data" / "maps").mkdir(parents=True)
    shutil.copy(ROOT / "data" / "paper_results.json", repo / "data")
    for scenario in yaml.safe_load((ROOT / "params.yaml").read_text())["stream"]:
        shutil.copy(ROOT / "data" / "maps" / f"{scenario}.osm", repo / "data" / "maps")
    write_tiny_params(repo)
    for split in ("train", "val"):
        for d in (repo / "data" / "raw" / "simulated" / split, repo / "data" / "samples" / split):
            d.mkdir(parents=True, exist_ok=True)
    for cmd in (["git", "init", "-q"], ["git", "config", "user.email", "test@example.com"],
                ["git", "config", "user.name", "test"], ["dvc", "init", "-q"],
                ["dvc", "config", "core.analytics", "false"]):
        subprocess.run(cmd, cwd=repo, check=True, capture_output=True)
    return repo


def run_e2e(cmd: list[str], cwd: Path, ok: bool = True, pythonpath: Path | None = None) -> subprocess.CompletedProcess[str]:
    """``cmd`` in ``cwd`` with this interpreter's scripts first on PATH, only ``pythonpath`` on PYTHONPATH and
    rich's tables at full width; with ``ok``, a failure shows its output."""
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    env.pop("PYTHONPATH", None)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    env["COLUMNS"] = "200"  # rich's tables at full width
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=1200)
    if ok:
        assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc


def stages_run(output: str) -> set[str]:
    """The stages a ``dvc repro`` output says it ran."""
    return set(re.findall(r"Running stage '([^']+)'", output))


def committed_copy(repo: Path, name: str) -> Path:
    """A copy of ``repo`` beside it named ``name`` (symlinks kept), everything in it committed: an end-to-end
    module's own repository, which its tests change."""
    copy = repo.parent / name
    shutil.copytree(repo, copy, symlinks=True)
    run_e2e(["git", "add", "-A"], copy)
    run_e2e(["git", "commit", "-qm", "first"], copy)
    return copy
