"""Shared fixtures: one tiny-params repository per test session, built once even under pytest-xdist (the first
worker that needs it builds it under a file lock in the session's common temporary folder; the others wait and
reuse it) and copied by the tests that change it."""
from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

import polars as pl
import pytest
from filelock import FileLock
from tiny_pipeline import make_tiny_repo, run_e2e

#: No DVC analytics from the tests' own repositories (those the tests `dvc init`): each dvc command there would
#: start a `dvc daemon analytics` process (a second DVC start-up) that tries the network.
os.environ["DVC_NO_ANALYTICS"] = "1"

ROOT = Path(__file__).resolve().parents[1]


def _once(tmp_path_factory: pytest.TempPathFactory, name: str, build: Callable[[Path], None]) -> Path:
    """``<session temp>/<name>``, built by ``build`` by the first process of the session that asks for it."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # shared by the workers of one session
    path = root / name
    with FileLock(str(path) + ".lock"):
        if not (root / f"{name}.done").exists():
            shutil.rmtree(path, ignore_errors=True)
            build(path)
            (root / f"{name}.done").touch()
    return path


def _template(repo: Path) -> None:
    make_tiny_repo(repo)
    run_e2e(["git", "add", "-A"], repo)
    run_e2e(["git", "commit", "-qm", "template"], repo)


@pytest.fixture(scope="session")
def tiny_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A git + DVC repository on tiny params (tests/tiny_pipeline.py), committed, nothing run yet. Read-only:
    copy it (``shutil.copytree(..., symlinks=True)``) to change it."""
    return _once(tmp_path_factory, "tiny-template", _template)


def _default_train(scenario: str, out: Path) -> None:
    """The default profile's training tracks of ``scenario`` as ``dvc repro`` simulates them (params.yaml's counts,
    seed and knobs, per-task demand included), to ``out/train.parquet``."""
    from pipeline.data.maps import load_scenario_map
    from pipeline.params import load_params
    from pipeline.sim.config import SimConfig
    from pipeline.sim.simulate import simulate_scenario
    from pipeline.tasks import PAPER_STREAM

    params = ROOT / "params.yaml"
    section = load_params(params)["simulate"]
    short = PAPER_STREAM.by_scenario(scenario).short
    cfg = SimConfig.from_params(section, str(params), short)
    n = section["profiles"]["default"]["train_samples"][short]
    lmap = load_scenario_map(ROOT / "data" / "maps", scenario)
    out.mkdir(parents=True)
    # no val split: the stage's train table, without simulating what the tests do not read
    simulate_scenario(lmap, scenario, n, 0, seed=section["seed"], cfg=cfg)["train"].write_parquet(out / "train.parquet")


@pytest.fixture(scope="session")
def default_train_tracks(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str], pl.DataFrame]:
    """``get(scenario)``: the default profile's training tracks of a scenario of the paper's stream, simulated once
    per test session (the first worker that asks simulates, the others read its Parquet file)."""
    def get(scenario: str) -> pl.DataFrame:
        path = _once(tmp_path_factory, f"default-train-{scenario}", lambda out: _default_train(scenario, out))
        return pl.read_parquet(path / "train.parquet")

    return get


@pytest.fixture(scope="session")
def tiny_sequential(tmp_path_factory: pytest.TempPathFactory, tiny_template: Path) -> Path:
    """The template after a plain, sequential ``dvc repro`` (its log in ``first_repro.log``): the reference
    numbers. Read-only, as the template."""
    def build(repo: Path) -> None:
        shutil.copytree(tiny_template, repo, symlinks=True)
        (repo / "first_repro.log").write_text(run_e2e(["dvc", "repro"], repo).stdout)

    return _once(tmp_path_factory, "tiny-sequential", build)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory):
    """A Dask scheduler and two workers on 127.0.0.1 for one test module (tests/sweep_cluster.py)."""
    from sweep_cluster import Cluster

    c = Cluster(tmp_path_factory.mktemp("cluster"))
    yield c
    c.stop()


#: Test files run first and last under pytest-xdist (``--dist loadfile --no-loadscope-reorder``, as in the Makefile,
#: hands out the files in this order). The Dask sweep module starts at once: its worker builds the shared tiny
#: repository (a sequential ``dvc repro``, 2-3 min beside the other workers) while the other workers run the unit
#: tests, then runs the sweep. The other modules on that repository come last: by then it is built, and no worker
#: waits long for it. The short test_pipeline_e2e comes before test_plugin_e2e: a worker holds the next file while it
#: runs the last test of its file (:class:`OneAheadFileScheduling`), so test_experiment_e2e's long last test should
#: hold the short file, and the plug-in test go to the next worker that frees up.
FIRST_FILES: tuple[str, ...] = ("test_sweep.py",)
LAST_FILES: tuple[str, ...] = ("test_sweep_faults.py", "test_experiment_e2e.py", "test_pipeline_e2e.py",
                               "test_plugin_e2e.py")  # 45-78, 37-68, 5 and 26-35 s in make test (2 vCPUs)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    def rank(item: pytest.Item) -> int:
        name = item.path.name
        return 0 if name in FIRST_FILES else 2 + LAST_FILES.index(name) if name in LAST_FILES else 1

    items.sort(key=rank)  # stable: the order within each file and among the others is pytest's


@pytest.hookimpl(optionalhook=True)  # an xdist hook: no error under `pytest -p no:xdist`
def pytest_xdist_make_scheduler(config: pytest.Config, log):  # noqa: ANN201 (xdist's Scheduling protocol)
    """``--dist loadfile`` with the least look-ahead: :class:`OneAheadFileScheduling`."""
    if config.getvalue("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class OneAheadFileScheduling(LoadFileScheduling):
        """xdist's file scheduling, but a worker gets its next file only when it is down to its last test (a worker
        needs the test after the one it runs, for teardown), not already at its last two: xdist's own rule let the
        worker of a long test take the last three files of the suite while the other workers ran out of work (a
        one-worker tail of 50 s, 2 vCPUs)."""

        def _reschedule(self, node) -> None:  # noqa: ANN001
            if not node.shutting_down and self.workqueue and self._pending_of(self.assigned_work[node]) > 1:
                return
            super()._reschedule(node)

    return OneAheadFileScheduling(config, log)
