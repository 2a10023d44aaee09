"""The run engine on a tiny in-memory stream: outputs, determinism, resume == uninterrupted,
Joint's rows, sample ids and the task id never reaching a learner, and clear errors."""
from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
import typer
import yaml
from typer.testing import CliRunner

from h2c.interface import Batch, Learner
from tiny_pipeline import tiny_settings
from pipeline.data.loader import BATCH_KEYS
from pipeline.train.model import HeatmapPredictor, ModelConfig
from pipeline.train.run import (
    ID_STRIDE,
    TEST_OFFSET,
    Run,
    TaskData,
    TrainConfig,
    _units,
    check_method,
    deterministic,
    load_stream,
    task_of,
    with_sample_ids,
)
from pipeline.data.samples import META_SCHEMA_VERSION, META_SHAPES, SCHEMA_VERSION, Shapes, arrow_schema
from pipeline.stages import train as train_stage
from pipeline.tasks import PAPER_STREAM

CFG = TrainConfig(lr=1e-3, batch_size=4, epochs_per_task=1, device="cpu", eval_batch_size=8, threads=1)
MODEL = ModelConfig(channels=4, depth=1, agent_hidden=8, groups=2)
C, H, W, A = 2, 12, 8, 3


def fake_split(n: int, seed: int) -> Batch:
    g = torch.Generator().manual_seed(seed)
    future = torch.cumsum(torch.rand(n, 30, 2, generator=g) * torch.tensor([0.4, 1.5]) - torch.tensor([0.2, 0.0]), dim=1)
    return {
        "raster": (torch.rand(n, C, H, W, generator=g) * 255).to(torch.uint8),
        "agents": torch.randn(n, A, 10, 9, generator=g),
        "agents_valid": torch.rand(n, A, 10, generator=g) > 0.3,
        "target": future[:, -1].clone(),
        "future": future,
        "speed_final": torch.rand(n, generator=g) * 10,
        "heading_final": torch.full((n,), torch.pi / 2),
        "sample_id": torch.arange(n),
    }


def fake_stream(n_tasks: int = 2, n_train: int = 12, n_test: int = 5) -> list[TaskData]:
    return [
        TaskData(PAPER_STREAM.tasks[i], with_sample_ids(fake_split(n_train, 10 + i), i), with_sample_ids(fake_split(n_test, 50 + i), i, TEST_OFFSET))
        for i in range(n_tasks)
    ]


def make_run(out: Path, method: str = "der", seed: int = 0, buffer_size: int = 6, stream: list[TaskData] | None = None) -> Run:
    cfg = dataclasses.replace(CFG, settings=tiny_settings(method))
    return Run(method, seed, buffer_size, stream if stream is not None else fake_stream(), cfg, out,
               lambda: HeatmapPredictor(MODEL, C), progress=False)


def read(out: Path, name: str) -> dict:
    return json.loads((out / name).read_text())


def test_snapshots_hold_the_model_after_the_asked_rows(tmp_path: Path) -> None:
    run = make_run(tmp_path)
    run.snapshots = frozenset({1})
    run.execute()
    assert [p.name for p in (tmp_path / "snapshots").iterdir()] == ["model_T1.pt"]
    state = torch.load(tmp_path / "snapshots" / "model_T1.pt", weights_only=True)
    model = HeatmapPredictor(MODEL, C)
    model.load_state_dict(state)  # loads into a fresh predictor of the run's configuration


def test_snapshot_files_are_byte_identical_for_the_same_seed(tmp_path: Path) -> None:
    """DVC caches the snapshots: the same run must give the same bytes, not only equal weights."""
    for name in ("a", "b"):
        run = make_run(tmp_path / name)
        run.snapshots = frozenset({1, 2})
        run.execute()
    for row in (1, 2):
        a, b = ((tmp_path / name / "snapshots" / f"model_T{row}.pt").read_bytes() for name in ("a", "b"))
        assert a == b


def test_run_writes_metrics_buffer_run_and_checkpoint(tmp_path: Path) -> None:
    summary = make_run(tmp_path).execute()
    assert {p.name for p in tmp_path.iterdir()} == {"metrics.json", "buffer.json", "run.json", "timing.json", "checkpoint.pt"}
    metrics = read(tmp_path, "metrics.json")
    assert metrics == json.loads(json.dumps(summary))
    assert metrics["tasks"] == ["MA", "FT"] and metrics["rows_done"] == [0, 1]
    for name in ("R_FDE", "R_MR", "R_MR2m"):
        r = metrics[name]
        assert r[0][0] is not None and r[0][1] is None and None not in r[1]
    assert metrics["R_FDE"][1][0] > 0 and 0 <= metrics["R_MR"][1][1] <= 1
    buffer = read(tmp_path, "buffer.json")["after_each_task"]
    assert buffer[0] == {"after": "MA", "slots": {"MA": 6, "FT": 0}}
    assert sum(buffer[1]["slots"].values()) == 6
    timing = read(tmp_path, "timing.json")
    assert [w["unit"] for w in timing["wall_time_s"]] == ["T1 MA", "T2 FT"]
    assert all(w["train_s"] > 0 and w["eval_s"] > 0 for w in timing["wall_time_s"])
    assert {"git_commit", "cpu", "machine"} <= set(timing)
    run = read(tmp_path, "run.json")
    env = run["environment"]
    assert env["torch"] == torch.__version__.split("+")[0] or env["torch"].startswith(torch.__version__.split("+")[0])
    assert {"python", "numpy", "polars", "lanelet2", "device", "torch_cpu_capability", "pinned"} <= set(env)
    assert "OMP_NUM_THREADS" in env["pinned"]
    assert env["onednn"] is False  # the run trained without oneDNN (deterministic())
    # nothing that varies between identical runs: DVC hashes run.json
    assert "wall_time_s" not in run and "git_commit" not in json.dumps(run) and "hostname" not in json.dumps(run).lower()


def test_same_seed_gives_identical_metrics(tmp_path: Path) -> None:
    make_run(tmp_path / "a", seed=3).execute()
    make_run(tmp_path / "b", seed=3).execute()
    make_run(tmp_path / "c", seed=4).execute()
    for name in ("metrics.json", "buffer.json"):
        assert (tmp_path / "a" / name).read_text() == (tmp_path / "b" / name).read_text()
    assert read(tmp_path / "a", "metrics.json")["R_FDE"] != read(tmp_path / "c", "metrics.json")["R_FDE"]


@pytest.mark.parametrize("method", ["der", "agem", "gss", "h2c"])
def test_resume_after_kill_equals_uninterrupted(tmp_path: Path, method: str, monkeypatch: pytest.MonkeyPatch) -> None:
    make_run(tmp_path / "full", method).execute()

    original = Run._evaluate

    def killed_in_task_2(self: Run, model: torch.nn.Module, row: int) -> None:
        if row == 1:  # task 2 trained (in memory) but not checkpointed: the process dies here
            raise KeyboardInterrupt
        original(self, model, row)

    monkeypatch.setattr(Run, "_evaluate", killed_in_task_2)
    with pytest.raises(KeyboardInterrupt):
        make_run(tmp_path / "resumed", method).execute()
    monkeypatch.setattr(Run, "_evaluate", original)
    assert read(tmp_path / "resumed", "metrics.json")["rows_done"] == [0]
    make_run(tmp_path / "resumed", method).execute()
    for name in ("metrics.json", "buffer.json"):
        assert (tmp_path / "full" / name).read_text() == (tmp_path / "resumed" / name).read_text()


@pytest.mark.parametrize("killed_row", [1, 2])
def test_resume_restores_the_snapshots_dvc_removed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                   killed_row: int) -> None:
    """``dvc repro`` deletes a killed stage's snapshots/ before rerunning it: the resumed run rewrites
    the snapshots of the tasks done before the kill, byte for byte (killed in task 3, the checkpoint of
    task 2 holds task 1's weights, not the weights trained since); a fresh start drops stale files."""
    def run_in(out: Path) -> Run:
        run = make_run(out, stream=fake_stream(3))
        run.snapshots = frozenset({1, 3})
        return run

    run_in(tmp_path / "full").execute()
    original = Run._evaluate

    def killed(self: Run, model: torch.nn.Module, row: int) -> None:
        if row == killed_row:
            raise KeyboardInterrupt
        original(self, model, row)

    monkeypatch.setattr(Run, "_evaluate", killed)
    with pytest.raises(KeyboardInterrupt):
        run_in(tmp_path / "resumed").execute()
    monkeypatch.setattr(Run, "_evaluate", original)
    shutil.rmtree(tmp_path / "resumed" / "snapshots")  # as dvc repro does before running the stage again
    run_in(tmp_path / "resumed").execute()
    for out in ("full", "resumed"):
        assert sorted(p.name for p in (tmp_path / out / "snapshots").iterdir()) == ["model_T1.pt", "model_T3.pt"]
    for name in ("model_T1.pt", "model_T3.pt"):
        assert (tmp_path / "full" / "snapshots" / name).read_bytes() == (tmp_path / "resumed" / "snapshots" / name).read_bytes()
    (tmp_path / "fresh" / "snapshots").mkdir(parents=True)
    (tmp_path / "fresh" / "snapshots" / "model_T2.pt").write_bytes(b"another configuration's")
    run_in(tmp_path / "fresh").execute()
    assert sorted(p.name for p in (tmp_path / "fresh" / "snapshots").iterdir()) == ["model_T1.pt", "model_T3.pt"]


def test_a_longer_stream_extends_a_shorter_run(tmp_path: Path) -> None:
    """Task i's order depends only on (seed, i): the 1-task run is the first row of the 2-task run, and resumable into it."""
    stream = fake_stream()
    make_run(tmp_path / "full", stream=stream).execute()
    short = make_run(tmp_path / "grown", stream=stream[:1]).execute()
    assert short["R_FDE"][0] == read(tmp_path / "full", "metrics.json")["R_FDE"][0][:1]
    make_run(tmp_path / "grown", stream=stream).execute()
    assert (tmp_path / "full" / "metrics.json").read_text() == (tmp_path / "grown" / "metrics.json").read_text()


def test_checkpoint_of_another_configuration_is_refused(tmp_path: Path) -> None:
    make_run(tmp_path, stream=fake_stream(1)).execute()
    with pytest.raises(ValueError, match=r"checkpoint.pt: checkpoint of a different run configuration.*buffer_size"):
        make_run(tmp_path, buffer_size=7).execute()


@pytest.mark.parametrize("method", ["vanilla", "agem", "h2c"])
def test_learner_never_sees_a_task_id(tmp_path: Path, method: str, monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[set[str]] = []
    ids: list[torch.Tensor] = []
    cls = type(make_run(tmp_path / "probe", method)._fresh_learner())
    original_observe, original_end = cls.observe, cls.end_task

    def observe(self: Learner, batch: Batch) -> float:
        seen.append(set(batch))
        ids.append(batch["sample_id"])
        return original_observe(self, batch)

    def end_task(self: Learner, task_data: Batch) -> None:
        seen.append(set(task_data))
        original_end(self, task_data)

    monkeypatch.setattr(cls, "observe", observe)
    monkeypatch.setattr(cls, "end_task", end_task)
    make_run(tmp_path / "run", method).execute()
    assert seen and all(keys == set(BATCH_KEYS) for keys in seen)
    all_ids = torch.cat(ids)
    assert all_ids.unique().numel() == 24  # every train sample once, ids unique over the stream
    assert task_of(all_ids).bincount().tolist() == [12, 12]
    assert ((all_ids % ID_STRIDE) < TEST_OFFSET).all()


def test_joint_trains_per_group_and_fills_only_the_last_row(tmp_path: Path) -> None:
    summary = make_run(tmp_path, "joint", buffer_size=0).execute()
    assert summary["rows_done"] == [1]
    assert summary["R_FDE"][0] == [None, None] and None not in summary["R_FDE"][1]
    groups = PAPER_STREAM.groups
    assert [u.row for u in _units("joint", 0, fake_stream(8), groups)] == [4, 5, 6, 7]
    assert [u.train_tasks for u in _units("joint", 0, fake_stream(6), groups)] == [tuple(range(5)), tuple(range(6))]
    assert all(u.fresh for u in _units("joint", 0, fake_stream(8), groups))
    assert not any(u.fresh for u in _units("der", 0, fake_stream(8), groups))


def test_unknown_method_and_empty_buffer_are_clear_errors() -> None:
    with pytest.raises(ValueError, match=r"unknown method 'icarl'; known methods: .*agem.*joint"):
        check_method("icarl", 500)
    with pytest.raises(ValueError, match=r"'der'.*buffer size must be positive, got 0"):
        check_method("der", 0)
    for method in ("vanilla", "joint", "ewc", "lwf"):
        check_method(method, 0)


def test_missing_sample_file_names_path_and_fix(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"train/DR_USA_Intersection_MA.parquet: sample file not found; run `dvc repro preprocess`"):
        load_stream(tmp_path, PAPER_STREAM, 2)


def test_stage_reports_errors_in_one_line(tmp_path: Path) -> None:
    app = typer.Typer()
    app.command()(train_stage.main)
    result = CliRunner().invoke(app, ["--method", "icarl", "--seed", "0", "--buffer-size", "500"])
    assert result.exit_code == 1
    assert "unknown method 'icarl'" in result.output and "Traceback" not in result.output
    result = CliRunner().invoke(app, ["--params", str(tmp_path / "none.yaml"), "--method", "der", "--seed", "0", "--buffer-size", "0"])
    assert result.exit_code == 1 and "buffer size must be positive" in " ".join(result.output.split())


@pytest.mark.parametrize("method", ["vanilla", "joint"])
def test_group_summaries_of_completed_groups(tmp_path: Path, method: str) -> None:
    summary = make_run(tmp_path, method, buffer_size=0, stream=fake_stream(5, n_train=4, n_test=2)).execute()
    assert set(summary["groups"]) == {"I"}
    group = summary["groups"]["I"]
    r = summary["R_FDE"]
    assert group["fde_avg"] == pytest.approx(sum(r[4]) / 5)
    assert group["mr_avg"] == pytest.approx(100 * sum(summary["R_MR"][4]) / 5)
    if method == "joint":
        assert summary["rows_done"] == [4] and group["fde_bwt"] is None  # Joint has no diagonal
    else:
        assert group["fde_bwt"] == pytest.approx(sum(r[4][i] - r[i][i] for i in range(4)) / 4)
    assert json.loads((tmp_path / "metrics.json").read_text()) == summary


def write_parquet(path: Path, split: Batch, scenario: str, name: str) -> None:
    """A samples file of the contract's schema (pipeline.data.samples.arrow_schema) holding ``split``."""
    shapes = Shapes(A=A, T=10, F=9, C=C, H=H, W=W)
    schema = arrow_schema(shapes)
    n = split["raster"].shape[0]

    def fixed(t: torch.Tensor, field: str) -> pa.Array:
        flat = pa.array(t.reshape(-1).numpy(), type=schema.field(field).type.value_type)
        return pa.FixedSizeListArray.from_arrays(flat, schema.field(field).type.list_size)

    columns = {
        "scenario": pa.array([scenario] * n), "split": pa.array([name] * n),
        "case_id": pa.array(range(n), pa.int64()), "track_id": pa.array([1] * n, pa.int64()),
        **{k: pa.array([0.0] * n, pa.float64()) for k in ("origin_x", "origin_y", "origin_psi")},
        "speed_now": pa.array(split["speed_final"].numpy()), "speed_final": pa.array(split["speed_final"].numpy()),
        "heading_now": pa.array(split["heading_final"].numpy()), "heading_final": pa.array(split["heading_final"].numpy()),
        "agents": fixed(split["agents"], "agents"), "agents_valid": fixed(split["agents_valid"], "agents_valid"),
        "future": fixed(split["future"], "future"),
        "raster": pa.array([bytes(r.reshape(-1).numpy()) for r in split["raster"]], schema.field("raster").type),
    }
    table = pa.Table.from_pydict(columns, schema=schema.with_metadata(
        {META_SCHEMA_VERSION: SCHEMA_VERSION.encode(), META_SHAPES: shapes.to_json().encode()}))
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def test_stage_runs_end_to_end_from_parquet_and_resumes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # the project: train.runs_dir lies inside it
    samples = tmp_path / "samples"
    for i in range(2):
        write_parquet(samples / "train" / f"{PAPER_STREAM.tasks[i].scenario}.parquet", fake_split(8, i), PAPER_STREAM.tasks[i].scenario, "train")
        write_parquet(samples / "val" / f"{PAPER_STREAM.tasks[i].scenario}.parquet", fake_split(3, 9 + i), PAPER_STREAM.tasks[i].scenario, "val")
    params = {
        "data": {"samples_dir": str(samples)},
        "model": MODEL.model_dump(),
        "train": {"runs_dir": str(tmp_path / "runs"), **dataclasses.asdict(CFG)},
        "methods": {"der": tiny_settings("der")},
        **PAPER_STREAM.to_json(),
    }
    del params["train"]["settings"]
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))  # the stream is ordered
    app = typer.Typer()
    app.command()(train_stage.main)
    args = ["--params", str(tmp_path / "params.yaml"), "--method", "der", "--seed", "0", "--buffer-size", "4"]
    first = CliRunner().invoke(app, [*args, "--tasks", "1"])
    assert first.exit_code == 0, first.output
    out = tmp_path / "runs" / "der" / "bs4" / "seed0"
    assert read(out, "metrics.json")["rows_done"] == [0]
    second = CliRunner().invoke(app, [*args, "--tasks", "2"])
    assert second.exit_code == 0, second.output
    assert "FT" in second.output and read(out, "metrics.json")["rows_done"] == [0, 1]
    assert sum(read(out, "buffer.json")["after_each_task"][1]["slots"].values()) == 4
    missing = CliRunner().invoke(app, [*args, "--tasks", "3"])
    assert missing.exit_code == 1 and "run `dvc repro preprocess`" in " ".join(missing.output.split())


def test_train_params_errors_name_the_key(tmp_path: Path) -> None:
    protocol = {"runs_dir": "runs", **{k: v for k, v in dataclasses.asdict(CFG).items() if k != "settings"}}
    params = {"train": dict(protocol), "methods": {"h2c": tiny_settings("h2c"), "der": {"alpha": 0.5, "replay_batch": 2}}}
    assert TrainConfig.from_params(params, "h2c") == dataclasses.replace(CFG, settings=tiny_settings("h2c"))
    # a method holds only its own settings: editing h2c's entry cannot change der's configuration
    assert TrainConfig.from_params(params, "der") == dataclasses.replace(CFG, settings={"alpha": 0.5, "replay_batch": 2})
    del params["methods"]["h2c"]["replay_batch"]
    with pytest.raises(ValueError, match=r"missing key 'methods.h2c.replay_batch'"):
        TrainConfig.from_params(params, "h2c")
    params["methods"]["der"]["aplha"] = 1.0
    with pytest.raises(ValueError, match=r"unknown key methods.der.aplha \(did you mean methods.der.alpha\?\)"):
        TrainConfig.from_params(params, "der")
    # a misspelt key is named as such (not as the missing key it was meant to be), with the file read
    typo = {**params, "train": {**{k: v for k, v in protocol.items() if k != "lr"}, "lerning_rate": 1e-3}}
    with pytest.raises(ValueError, match=r"^exp.yaml: unknown key train.lerning_rate; train takes: runs_dir, lr"):
        TrainConfig.from_params(typo, "vanilla", source="exp.yaml")
    with pytest.raises(ValueError, match=r"missing key 'methods.gss'"):
        TrainConfig.from_params(params, "gss")
    with pytest.raises(ValueError, match=r"train.batch_size is 0; expected an integer >= 1"):
        TrainConfig.from_params({**params, "train": {**protocol, "batch_size": 0}}, "vanilla")
    with pytest.raises(ValueError, match=r"train.device 'gpu0'"):
        Run("der", 0, 4, fake_stream(1), dataclasses.replace(CFG, device="gpu0"), tmp_path, lambda: HeatmapPredictor(MODEL, C))


def test_joint_has_no_backward_transfer_even_when_its_groups_fill_every_row(tmp_path: Path) -> None:
    """Groups of 1 and 2 tasks: Joint trains a fresh model per group and fills both rows, yet has no BWT."""
    cfg = dataclasses.replace(CFG, settings={})
    summary = Run("joint", 0, 0, fake_stream(2), cfg, tmp_path, lambda: HeatmapPredictor(MODEL, C), progress=False,
                  groups={"I": 1, "II": 2}).execute()
    assert summary["rows_done"] == [0, 1] and summary["R_FDE"][0][0] is not None
    assert all(v is None for g in summary["groups"].values() for k, v in g.items() if k.endswith("_bwt"))
    assert summary["groups"]["II"]["fde_avg"] is not None


def test_deterministic_trains_without_onednn_and_restores_the_settings() -> None:
    """oneDNN picks its blocking by the CPU's caches: runs convolve without it, and the caller's settings return."""
    before = (torch.backends.mkldnn.enabled, torch.get_num_threads(), torch.are_deterministic_algorithms_enabled())
    with deterministic(1):
        assert not torch.backends.mkldnn.enabled and torch.get_num_threads() == 1
        assert torch.are_deterministic_algorithms_enabled()
    assert (torch.backends.mkldnn.enabled, torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()) == before


def test_deterministic_sets_torchs_flag_without_loading_the_compiler() -> None:
    """The block turns on torch's deterministic algorithms (warn-only) as ``torch.use_deterministic_algorithms``
    does, and restores them, without importing Inductor or TorchDynamo (3.5 s of aggregate's start-up)."""
    code = (
        "import sys, torch\n"
        "from pipeline.train.run import deterministic\n"
        "assert not torch.are_deterministic_algorithms_enabled()\n"
        "with deterministic(1):\n"
        "    assert torch.are_deterministic_algorithms_enabled()\n"
        "    assert torch.is_deterministic_algorithms_warn_only_enabled()\n"
        "assert not torch.are_deterministic_algorithms_enabled()\n"
        "print(sorted(m for m in ('torch._inductor.config', 'torch._dynamo') if m in sys.modules))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"
