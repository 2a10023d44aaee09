"""Hostile inputs and faults (issue 7): every reader, loader, param and checkpoint path gives one clear
line naming the file, row, column or key and what was expected; nothing executes code from a file,
no silently wrong numbers, nothing overwritten or mixed."""
from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
import torch
import typer
import yaml
from typer.testing import CliRunner

from h2c.interface import Batch
from tiny_pipeline import tiny_settings
from pipeline.data.interaction import InteractionFormatError, read_tracks, write_tracks
from pipeline.data.loader import SampleFileError, fingerprint, load_samples
from pipeline.data.maps import MapError, load_map
from pipeline.data.samples import PreprocessConfig, write_samples
from pipeline.errors import InputError, clean_errors
from pipeline.io import atomic_path, write_json
from pipeline.params import DataParams, ParamsError, load_params, parse_value
from pipeline.sim.output import MARKER, claim_out_dir
from pipeline.sim.config import SimConfig
from pipeline.stages import preprocess as preprocess_stage
from pipeline.stages import simulate as simulate_stage
from pipeline.stages import train as train_stage
from pipeline.tasks import PAPER_STREAM
from pipeline.train.learners import methods
from pipeline.train.model import HeatmapPredictor, ModelConfig
from pipeline.train.run import (
    CHECKPOINT,
    TEST_OFFSET,
    NonFiniteError,
    Run,
    StaleCheckpointError,
    TaskData,
    TrainConfig,
    check_device,
    load_stream,
    with_sample_ids,
)

ROOT = Path(__file__).resolve().parents[1]
MAPS = ROOT / "data" / "maps"
LN = "DR_CHN_Roundabout_LN"
CFG = TrainConfig(lr=1e-3, batch_size=4, epochs_per_task=1, device="cpu", eval_batch_size=8, threads=1)
MODEL = ModelConfig(channels=4, depth=1, agent_hidden=8, groups=2)
PRE = {"raster_resolution": 2.0, "max_agents": 3, "max_targets_per_case": 8, "seed": 0}
C = 2


# --------------------------------------------------------------------------- helpers


def track(case: int, tid: str, *, x0: float = 0.0, y0: float = 0.0, speed: float = 5.0) -> pl.DataFrame:
    """One car driving east at ``speed`` m/s through frames 1..40."""
    f = np.arange(1, 41)
    t = (f - 1) * 0.1
    n = len(f)
    return pl.DataFrame({
        "case_id": np.full(n, case, dtype=np.int64), "track_id": [tid] * n, "frame_id": f, "timestamp_ms": f * 100,
        "agent_type": ["car"] * n, "x": x0 + speed * t, "y": np.full(n, y0), "vx": np.full(n, speed),
        "vy": np.zeros(n), "psi_rad": np.zeros(n), "length": np.full(n, 4.5), "width": np.full(n, 1.8),
    })


def on_ln(cases: int = 2) -> pl.DataFrame:
    """Cars on LN's drivable area at t_c."""
    return pl.concat([track(c, str(t), x0=910.0 + 3 * t, y0=1003.0 + c, speed=6.0) for c in range(1, cases + 1) for t in (1, 2)])


def csv_file(tmp_path: Path, name: str = "DR_TEST_val.csv", df: pl.DataFrame | None = None) -> Path:
    path = tmp_path / name
    write_tracks(df if df is not None else pl.concat([track(1, "1"), track(1, "2", x0=10.0)]), path)
    return path


def edit_cell(path: Path, line: int, column: str, value: str) -> Path:
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    row = lines[line - 1].split(",")
    row[header.index(column)] = value
    lines[line - 1] = ",".join(row)
    path.write_text("\n".join(lines) + "\n")
    return path


def fake_patches(origin_xy: np.ndarray, origin_psi: np.ndarray) -> np.ndarray:
    h, w = PreprocessConfig.from_params(PRE).raster_hw()
    return np.full((len(origin_xy), C, h, w), 7, dtype=np.uint8)


def samples_file(samples: Path, scenario: str, split: str, df: pl.DataFrame, pre: dict | None = None) -> Path:
    path = samples / split / f"{scenario}.parquet"
    pre = pre or PRE
    h, w = PreprocessConfig.from_params(pre).raster_hw()
    patches = lambda xy, psi: np.full((len(xy), C, h, w), 7, dtype=np.uint8)  # noqa: E731
    write_samples(df, path, scenario=scenario, split=split, preprocess=pre, patches=patches, n_channels=C)
    return path


def stream_files(samples: Path, n_tasks: int = 2, shift: float = 0.0) -> None:
    for i in range(n_tasks):
        for split in ("train", "val"):
            df = pl.concat([track(c, str(t), x0=3.0 * t + shift, y0=float(c + i), speed=4.0 + t)
                            for c in range(1, 5) for t in (1, 2)])
            samples_file(samples, PAPER_STREAM.tasks[i].scenario, split, df)


def fake_split(n: int, seed: int) -> Batch:
    g = torch.Generator().manual_seed(seed)
    future = torch.cumsum(torch.rand(n, 30, 2, generator=g), dim=1)
    return {
        "raster": (torch.rand(n, C, 12, 8, generator=g) * 255).to(torch.uint8),
        "agents": torch.randn(n, 3, 10, 9, generator=g),
        "agents_valid": torch.rand(n, 3, 10, generator=g) > 0.3,
        "target": future[:, -1].clone(), "future": future,
        "speed_final": torch.rand(n, generator=g) * 10, "heading_final": torch.full((n,), torch.pi / 2),
        "sample_id": torch.arange(n),
    }


def fake_stream(n_tasks: int = 1, n_train: int = 8, n_test: int = 4) -> list[TaskData]:
    return [TaskData(PAPER_STREAM.tasks[i], with_sample_ids(fake_split(n_train, i), i),
                     with_sample_ids(fake_split(n_test, 50 + i), i, TEST_OFFSET)) for i in range(n_tasks)]


def run_of(out: Path, stream: list[TaskData], method: str = "der", **kw) -> Run:
    buffer = 4 if methods()[method].memory else 0
    cfg = dataclasses.replace(CFG, settings=tiny_settings(method))
    return Run(method, 0, buffer, stream, cfg, out, lambda: HeatmapPredictor(MODEL, C), progress=False, **kw)


def invoke(main, args: list[str]):
    app = typer.Typer()
    app.command()(main)
    result = CliRunner().invoke(app, args)
    assert "Traceback" not in result.output
    return result, " ".join(result.output.split())


def params_file(tmp_path: Path, **sections) -> Path:
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    for name, value in sections.items():
        params[name] = value
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(params, sort_keys=False))
    return path


# =========================================================================== must fix

# 1. code execution from a checkpoint


def test_source_never_uses_unsafe_torch_load() -> None:
    unsafe = []
    for folder in ("pipeline", "h2c", "benchmarks"):
        for path in (ROOT / folder).rglob("*.py"):
            text = path.read_text()
            if re.search(r"weights_only\s*=\s*False", text):
                unsafe.append(f"{path}: weights_only=False")
            for m in re.finditer(r"torch\.load\(", text):
                depth, i = 1, m.end()
                while depth and i < len(text):
                    depth += {"(": 1, ")": -1}.get(text[i], 0)
                    i += 1
                if not re.search(r"weights_only\s*=\s*True", text[m.end():i]):
                    unsafe.append(f"{path}: torch.load without weights_only=True")
    assert unsafe == []


class _Payload:
    def __reduce__(self):
        return (os.system, (f"touch {os.environ['H2C_SENTINEL']}",))


def test_malicious_checkpoint_runs_no_code_and_is_a_clean_error(tmp_path: Path, monkeypatch) -> None:
    sentinel = tmp_path / "pwned"
    monkeypatch.setenv("H2C_SENTINEL", str(sentinel))
    out = tmp_path / "run"
    out.mkdir()
    torch.save({"identity": _Payload()}, out / CHECKPOINT)
    with pytest.raises(InputError, match=r"checkpoint.pt: unreadable: truncated, corrupt or holding objects other "
                                         r"than tensors.*moved it to checkpoint.pt.corrupt"):
        run_of(out, fake_stream()).execute()
    assert not sentinel.exists()
    assert not (out / CHECKPOINT).exists() and (out / "checkpoint.pt.corrupt").exists()


@pytest.mark.parametrize("method", list(methods()))
def test_real_checkpoints_of_every_method_load_weights_only(tmp_path: Path, method: str) -> None:
    run_of(tmp_path, fake_stream(1), method).execute()
    state = torch.load(tmp_path / CHECKPOINT, map_location="cpu", weights_only=True)
    assert state["units"] == [0]


def test_truncated_checkpoint_is_moved_aside_and_named(tmp_path: Path) -> None:
    first = run_of(tmp_path, fake_stream(2)).execute()
    data = (tmp_path / CHECKPOINT).read_bytes()
    (tmp_path / CHECKPOINT).write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"checkpoint.pt: unreadable.*moved it to checkpoint.pt.corrupt. Rerun the "
                                         r"same command to start this run over"):
        run_of(tmp_path, fake_stream(2)).execute()
    assert run_of(tmp_path, fake_stream(2)).execute()["R_FDE"] == first["R_FDE"]  # starts over, same numbers


# 2. finite but absurd numbers


@pytest.mark.parametrize(("column", "value", "expected"), [
    ("x", "1e308", "column 'x': expected a coordinate within +-1e+07 m"),
    ("x", "1e39", "column 'x': expected a coordinate within +-1e+07 m"),
    ("vx", "1e300", "column 'vx': expected a velocity component within +-100 m/s"),
    ("length", "-4.5", "column 'length': expected a length in (0, 30] m in a 'car' row"),
    ("width", "0", "column 'width': expected a width in (0, 6] m in a 'car' row"),
    ("psi_rad", "1e10", "column 'psi_rad': expected a heading within +-2 pi rad"),
])
def test_implausible_values_name_row_and_column(tmp_path: Path, column: str, value: str, expected: str) -> None:
    path = edit_cell(csv_file(tmp_path), 4, column, value)
    with pytest.raises(InteractionFormatError, match=re.escape(f"DR_TEST_val.csv: data row 3 (CSV line 4), {expected}")):
        read_tracks(path)


def test_positions_outside_the_map_area_are_refused(tmp_path: Path) -> None:
    path = csv_file(tmp_path)
    with pytest.raises(InteractionFormatError, match=r"data rows 1, 2, 3.*column 'x': expected an x within the map's area"):
        read_tracks(path, bounds=(500.0, -10.0, 600.0, 10.0))


def test_sample_writer_refuses_non_finite_derived_values(tmp_path: Path) -> None:
    df = track(1, "1").with_columns(pl.when(pl.col("frame_id") == 3).then(1e308).otherwise(pl.col("x")).alias("x"))
    df = df.with_columns(pl.when(pl.col("frame_id") == 3).then(-1e308).otherwise(pl.col("y")).alias("y"))
    out = tmp_path / "train" / "DR_TEST.parquet"
    with pytest.raises(InputError, match=r"DR_TEST train: case 1, track 1: derived 'agents' is not finite"):
        write_samples(df, out, scenario="DR_TEST", split="train", preprocess=PRE, patches=fake_patches, n_channels=C)
    assert not out.exists()


def test_non_finite_loss_stops_the_run_naming_task_step_and_samples(tmp_path: Path) -> None:
    nan_loss = lambda out, batch: out.sum() * float("nan")  # noqa: E731
    run = Run("vanilla", 0, 0, fake_stream(1), CFG, tmp_path, lambda: HeatmapPredictor(MODEL, C),
              loss_fn=nan_loss, progress=False)
    with pytest.raises(NonFiniteError, match=r"vanilla T1 MA: non-finite loss nan at step 1 of 2 \(sample ids \d+"):
        run.execute()
    assert not (tmp_path / CHECKPOINT).exists()


def test_non_finite_metric_stops_the_run_naming_the_samples(tmp_path: Path) -> None:
    stream = fake_stream(1)
    stream[0].test["target"][1] = float("inf")
    with pytest.raises(NonFiniteError, match=rf"after T1 MA: non-finite fde on the test set of T1 MA \(sample ids {TEST_OFFSET + 1}\)"):
        run_of(tmp_path, stream, "vanilla").execute()


def test_json_is_written_without_nan_or_infinity(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"m.json: refusing to write a non-finite number \(NaN/inf\) at R_FDE\[0\]\[1\]"):
        write_json(tmp_path / "m.json", {"R_FDE": [[1.0, float("inf")]]})
    assert list(tmp_path.iterdir()) == []


# 3. resume must not mix data sets


def test_resume_after_a_sample_file_changed_names_the_file(tmp_path: Path) -> None:
    samples, out = tmp_path / "samples", tmp_path / "run"
    stream_files(samples)
    run_of(out, load_stream(samples, PAPER_STREAM, 1)).execute()
    stream_files(samples, shift=0.5)  # another data set under the same names
    with pytest.raises(StaleCheckpointError, match=r"sample file .*train/DR_USA_Intersection_MA.parquet changed since "
                                                   r"the checkpoint was written \(different .*digest\); resuming would mix "
                                                   r"data sets: remove the run directory"):
        run_of(out, load_stream(samples, PAPER_STREAM, 2)).execute()


def test_resume_with_unchanged_files_extends_the_run(tmp_path: Path) -> None:
    samples, out = tmp_path / "samples", tmp_path / "run"
    stream_files(samples)
    run_of(out, load_stream(samples, PAPER_STREAM, 1)).execute()
    os.utime(samples / "train" / f"{PAPER_STREAM.tasks[0].scenario}.parquet")  # a touch (checkout, copy) is no change
    assert run_of(out, load_stream(samples, PAPER_STREAM, 2)).execute()["rows_done"] == [0, 1]


def test_fingerprint_has_params_hash_size_and_digest(tmp_path: Path) -> None:
    path = samples_file(tmp_path, "DR_USA_Intersection_MA", "train", track(1, "1"))
    fp = fingerprint(path)
    assert len(fp["params_hash"]) == 64 and fp["bytes"] == path.stat().st_size and len(fp["digest"]) == 32


# 4. the loader checks scenario and split


def test_val_file_copied_over_a_train_file_is_refused(tmp_path: Path) -> None:
    val = samples_file(tmp_path, "DR_USA_Intersection_MA", "val", track(1, "1"))
    train = tmp_path / "train" / "DR_USA_Intersection_MA.parquet"
    train.parent.mkdir()
    shutil.copy(val, train)
    with pytest.raises(SampleFileError, match=r"train/DR_USA_Intersection_MA.parquet: column 'split' holds 'val'; "
                                              r"expected 'train' only"):
        load_samples(train)


def test_one_scenarios_file_under_anothers_name_is_refused(tmp_path: Path) -> None:
    ma = samples_file(tmp_path, "DR_USA_Intersection_MA", "train", track(1, "1"))
    ft = ma.with_name("DR_USA_Roundabout_FT.parquet")
    shutil.copy(ma, ft)
    with pytest.raises(SampleFileError, match=r"DR_USA_Roundabout_FT.parquet: column 'scenario' holds "
                                              r"'DR_USA_Intersection_MA'; expected 'DR_USA_Roundabout_FT' only"):
        load_samples(ft)
    with pytest.raises(SampleFileError, match=r"column 'split' holds 'train'; expected 'val'"):
        load_samples(ma, split="val")


# 5. empty or off-map data


def _preprocess(tmp_path: Path, train: pl.DataFrame, val: pl.DataFrame, **pre):
    raw, samples = tmp_path / "raw", tmp_path / "samples"
    for split, df in (("train", train), ("val", val)):
        write_tracks(df, raw / split / f"{LN}_{split}.csv")
    params = params_file(tmp_path, data={"raw_root": str(raw), "maps_dir": str(MAPS), "samples_dir": str(samples)},
                         preprocess={**PRE, "raster_resolution": 1.0, **pre})
    return invoke(preprocess_stage.main, ["--params", str(params), "--scenario", LN]), samples


def test_preprocess_fails_on_a_split_without_samples(tmp_path: Path) -> None:
    short = track(1, "1").filter(pl.col("frame_id") <= 20).vstack(track(1, "2").filter(pl.col("frame_id") > 20))
    short = short.with_columns(pl.col("x") + 910.0, pl.col("y") + 1004.0)
    (result, text), samples = _preprocess(tmp_path, short, on_ln())
    assert result.exit_code == 1
    assert f"{LN}_train.csv: 0 samples for {LN} train (1 cases, 2 cars, 0 with complete tracks); expected at least " \
           "one 'car' present in all 40 frames" in text
    assert not list(samples.rglob("*.parquet"))


def test_preprocess_fails_when_targets_lie_off_the_map(tmp_path: Path) -> None:
    off = pl.concat([track(c, str(t), x0=1000.0 + 3 * t, y0=1000.0 + c, speed=6.0) for c in (1, 2) for t in (1, 2)])
    (result, text), samples = _preprocess(tmp_path, off, on_ln())
    assert result.exit_code == 1
    assert f"{LN} train: 100.0% of the targets (4 of 4) lie off the map's drivable area, more than " \
           "preprocess.max_off_map_share = 0.05" in text
    assert not list(samples.rglob("*.parquet"))
    (result, text), _ = _preprocess(tmp_path, off, on_ln(), max_off_map_share=1.0)  # the explicit switch
    assert result.exit_code == 0, text


# 6. the simulator never overwrites files it did not write


def test_simulator_refuses_an_out_dir_with_foreign_files(tmp_path: Path) -> None:
    licensed = tmp_path / "INTERACTION"
    csv_file(licensed / "train", "DR_USA_Intersection_MA_train.csv")
    before = (licensed / "train" / "DR_USA_Intersection_MA_train.csv").read_bytes()
    params = params_file(tmp_path, simulate={**load_params(ROOT / "params.yaml")["simulate"], "out_dir": str(licensed)})
    result, text = invoke(simulate_stage.main, ["--params", str(params), "--scenario", "DR_USA_Intersection_MA"])
    assert result.exit_code == 1
    assert f"{licensed}: simulate.out_dir holds files the simulator did not write (train/DR_USA_Intersection_MA_train.csv); " \
           "refusing to overwrite them" in text
    assert (licensed / "train" / "DR_USA_Intersection_MA_train.csv").read_bytes() == before
    assert not (licensed / MARKER).exists()


def test_simulator_accepts_a_fresh_clone_its_own_files_and_dvc_recorded_outputs(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    out = Path("data/raw/simulated")
    for split in ("train", "val"):  # a fresh clone: only DVC's .gitignore files
        (out / split).mkdir(parents=True)
        (out / split / ".gitignore").write_text(f"/X_{split}.csv\n")
    claim_out_dir(out, ["train/X_train.csv", "val/X_val.csv"])
    assert json.loads((out / MARKER).read_text())["files"] == ["train/X_train.csv", "val/X_val.csv"]
    (out / "train" / "X_train.csv").write_text("own\n")
    (out / "train" / ".X_train.csv.abc.tmp").write_text("leftover of a kill\n")
    claim_out_dir(out, ["train/X_train.csv"])  # its own files and .tmp leftovers
    # outputs recorded in dvc.lock (written before the marker existed) are adopted
    (out / "train" / "Y_train.csv").write_text("old output\n")
    import hashlib
    md5 = hashlib.md5(b"old output\n").hexdigest()
    Path("dvc.lock").write_text(yaml.safe_dump({"schema": "2.0", "stages": {"simulate@Y": {"outs": [
        {"path": "data/raw/simulated/train/Y_train.csv", "hash": "md5", "md5": md5}]}}}))
    claim_out_dir(out, [])
    assert "train/Y_train.csv" in json.loads((out / MARKER).read_text())["files"]
    (out / "val" / "real_val.csv").write_text("licensed\n")
    with pytest.raises(InputError, match=r"holds files the simulator did not write \(val/real_val.csv\)"):
        claim_out_dir(out, [])


# =========================================================================== should fix


def test_csv_row_with_an_extra_field(tmp_path: Path) -> None:
    path = csv_file(tmp_path)
    lines = path.read_text().splitlines()
    lines[6] += ",9"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InteractionFormatError, match=r"data row 6 \(CSV line 7\): found 13 fields; expected 12 comma-separated"):
        read_tracks(path)


def test_case_id_out_of_range(tmp_path: Path) -> None:
    path = edit_cell(csv_file(tmp_path), 2, "case_id", "1e20")
    with pytest.raises(InteractionFormatError, match=r"data row 1 \(CSV line 2\), column 'case_id': expected a whole number in 0\.\."):
        read_tracks(path)


def test_twenty_digit_track_id(tmp_path: Path) -> None:
    path = csv_file(tmp_path)
    text = path.read_text().replace("\n1.0,2,", "\n1.0,12345678901234567890,")
    path.write_text(text)
    with pytest.raises(InteractionFormatError, match=r"column 'track_id': expected an integer track id \(at most 18 digits\)"):
        read_tracks(path)


def test_sparse_nul_file_is_refused_quickly_with_bounded_memory(tmp_path: Path) -> None:
    path = csv_file(tmp_path)
    with open(path, "r+b") as f:
        f.truncate(2 * 1024**3)  # 2 GB, sparse: NUL bytes after the rows
    start = time.perf_counter()
    with pytest.raises(InteractionFormatError, match=r"DR_TEST_val.csv: CSV line 82: NUL byte \(binary data\); expected a text CSV") as exc:
        read_tracks(path)
    assert time.perf_counter() - start < 5 and len(str(exc.value)) < 200


def test_long_values_are_cut_in_messages(tmp_path: Path) -> None:
    path = edit_cell(csv_file(tmp_path), 3, "x", "9x" * 400)
    with pytest.raises(InteractionFormatError, match=r"column 'x': expected a number, found '9x9x.*\.\.\. \(800 chars\)") as exc:
        read_tracks(path)
    assert len(str(exc.value)) < 250
    long_line = edit_cell(csv_file(tmp_path), 3, "x", "1" * 5000)
    with pytest.raises(InteractionFormatError, match=r"CSV line 3 is longer than 1024 bytes"):
        read_tracks(long_line)


def test_clean_errors_prints_one_cut_line(capsys) -> None:
    @clean_errors
    def main() -> None:
        raise InputError("x" * 100_000)

    with pytest.raises(typer.Exit):
        main()
    err = capsys.readouterr().err
    assert err.startswith("error: ") and len(err) < 2200 and "(100000 chars, cut)" in err


def test_parquet_with_4_kib_overwritten_names_the_file(tmp_path: Path) -> None:
    df = pl.concat([track(c, str(t), x0=3.0 * t + c, y0=float(c), speed=3.0 + c / 100) for c in range(1, 300)
                    for t in (1, 2, 3)])
    path = samples_file(tmp_path, "DR_USA_Intersection_MA", "train", df)
    clean = path.read_bytes()
    assert len(clean) > 40_000
    for where in (len(clean) // 3, len(clean) // 2):  # inside the data pages
        data = bytearray(clean)
        data[where : where + 4096] = np.random.default_rng(where).integers(0, 256, 4096, dtype=np.uint8).tobytes()
        path.write_bytes(bytes(data))
        with pytest.raises(SampleFileError, match=r"train/DR_USA_Intersection_MA.parquet: (corrupt or truncated Parquet "
                                                  r"data|non-finite or implausible value|not a readable).*dvc repro "
                                                  r"preprocess"):
            load_samples(path)
    path.write_bytes(clean[: len(clean) - 100])  # truncated
    with pytest.raises(SampleFileError, match=r"DR_USA_Intersection_MA.parquet: not a readable Parquet file"):
        load_samples(path)


def test_empty_samples_file_is_refused_by_the_loader(tmp_path: Path) -> None:
    path = samples_file(tmp_path, "DR_USA_Intersection_MA", "train", track(1, "1"))
    table = pq.read_table(path)
    pq.write_table(table.slice(0, 0), path)
    with pytest.raises(SampleFileError, match=r"DR_USA_Intersection_MA.parquet: 0 samples"):
        load_samples(path)


def test_out_naming_an_existing_file(tmp_path: Path) -> None:
    out = tmp_path / "taken"
    out.write_text("a file")
    with pytest.raises(InputError, match=r"taken: exists and is not a directory; expected a directory to write metrics.json"):
        run_of(out, fake_stream()).execute()
    with pytest.raises(InputError, match=r"taken: exists and is not a directory"):
        with atomic_path(out / "deeper" / "x.json"):
            pass


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a torch without CUDA")
def test_cuda_device_on_a_cpu_only_torch() -> None:
    with pytest.raises(ParamsError, match=r"train.device is 'cuda' but (this torch is built without CUDA|no CUDA GPU "
                                          r"is visible).*use 'auto' or 'cpu'"):
        check_device("cuda")
    assert check_device("cpu") == torch.device("cpu")


@pytest.mark.parametrize(("value", "expected"), [
    (1000, r"params.yaml: preprocess.raster_resolution is 1000; expected a number >= 0.1 and <= 23"),
    (0.3, r"params.yaml: preprocess.raster_resolution is 0.3; expected a resolution that divides the lateral raster "
          r"extent \(46 m"),
    (0, r"params.yaml: preprocess.raster_resolution is 0; expected a number >= 0.1"),
])
def test_raster_resolution_values(value: float, expected: str) -> None:
    with pytest.raises(ParamsError, match=expected):
        PreprocessConfig.from_params({**PRE, "raster_resolution": value})


@pytest.mark.parametrize("value", [0, -1, "fast", None])
def test_arrival_rate_must_be_positive(value) -> None:
    with pytest.raises(ParamsError, match=r"simulate.arrival_rate is .*; expected a number > 0 and <= 100"):
        SimConfig.from_params({"arrival_rate": value})


@pytest.mark.parametrize("knob, low", [("arrival_rate", r"> 0"), ("merge_zone", r">= 0")])
def test_per_task_knob_is_checked(knob: str, low: str) -> None:
    rates = {"MA": 0.05, "FT": 0.06}
    assert getattr(SimConfig.from_params({knob: rates}, task="FT"), knob) == 0.06
    with pytest.raises(ParamsError, match=rf"simulate.{knob} has no entry for task GL; expected a number per task"):
        SimConfig.from_params({knob: rates}, task="GL")
    with pytest.raises(ParamsError, match=rf"simulate.{knob}.MA is -1; expected a number {low}"):
        SimConfig.from_params({knob: {**rates, "MA": -1}}, task="MA")
    # a value of a task outside the stream is kept but not read (a shortened or reordered stream keeps its params)
    assert getattr(SimConfig.from_params({knob: {**rates, "XX": 0.1}}, task="MA"), knob) == 0.05


def test_simulate_seed_must_be_an_integer(tmp_path: Path) -> None:
    params = params_file(tmp_path, simulate={**load_params(ROOT / "params.yaml")["simulate"], "seed": 1.7,
                                             "out_dir": str(tmp_path / "sim")})
    result, text = invoke(simulate_stage.main, ["--params", str(params), "--scenario", LN])
    assert result.exit_code == 1 and "simulate.seed is 1.7; expected an integer >= 0" in text


def test_negative_seed_option_is_named() -> None:
    result, text = invoke(train_stage.main, ["--method", "vanilla", "--seed", "-1", "--buffer-size", "0"])
    assert result.exit_code == 2 and "Invalid value for '--seed'" in text


def test_two_raster_resolutions_in_one_run(tmp_path: Path) -> None:
    samples = tmp_path / "samples"
    stream_files(samples, 2)
    df = pl.concat([track(1, "1"), track(2, "1")])
    for split in ("train", "val"):
        samples_file(samples, PAPER_STREAM.tasks[1].scenario, split, df, pre={**PRE, "raster_resolution": 1.0})
    with pytest.raises(SampleFileError, match=r"train/DR_USA_Roundabout_FT.parquet: shapes .* differ from "
                                              r".*train/DR_USA_Intersection_MA.parquet's"):
        load_stream(samples, PAPER_STREAM, 2)


def test_osm_cut_after_a_few_relations_shows_the_real_first_error(tmp_path: Path) -> None:
    src = (MAPS / "DR_USA_Intersection_MA.osm").read_text()
    end = src.find("</relation>", src.find("<relation")) + len("</relation>")
    cut = tmp_path / "cut.osm"
    cut.write_text(src[:end] + "\n</osm>\n")
    with pytest.raises(MapError, match=r"cut.osm: lanelet2 reported \d+ error\(s\), first: Error reading primitive "
                                       r"with id \d+ from file: Relation references nonexistent"):
        load_map(cut)


@pytest.mark.parametrize(("section", "key", "hint"), [
    ("preprocess", "max_agent", "preprocess.max_agents"),
    ("simulate", "arival_rate", "simulate.arrival_rate"),
    ("data", "raw_rot", "data.raw_root"),
])
def test_unknown_params_keys_with_did_you_mean(tmp_path: Path, section: str, key: str, hint: str) -> None:
    params = load_params(ROOT / "params.yaml")
    params[section] = {**params[section], key: 1}
    path = params_file(tmp_path, **{section: params[section]})
    main = simulate_stage.main if section == "simulate" else preprocess_stage.main
    result, text = invoke(main, ["--params", str(path), "--scenario", LN])
    assert result.exit_code == 1 and f"unknown key {section}.{key} (did you mean {hint}?)" in text


def test_duplicate_params_key_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "params.yaml"
    path.write_text("preprocess:\n  seed: 0\n  seed: 1\n")
    with pytest.raises(ParamsError, match=r"line 3, column 3: duplicate key 'seed' \(first given on line 2\)"):
        load_params(path)
    with pytest.raises(ParamsError, match=r"p.yaml: x is 3; expected a mapping of the keys raw_root, maps_dir, samples_dir"):
        parse_value(DataParams, 3, "x", "p.yaml")


def test_timestamp_checked_against_frame_id(tmp_path: Path) -> None:
    path = edit_cell(csv_file(tmp_path), 5, "timestamp_ms", "12345")
    with pytest.raises(InteractionFormatError, match=r"data row 4 \(CSV line 5\), column 'timestamp_ms': expected "
                                                     r"100 ms per frame within case 1 \(frame_id 4 -> 400, found 12345\)"):
        read_tracks(path)


def test_failed_val_split_keeps_both_previous_files(tmp_path: Path) -> None:
    (result, text), samples = _preprocess(tmp_path, on_ln(), on_ln().with_columns(pl.col("x") + 1.5))  # not the train cases
    assert result.exit_code == 0, text
    before = {p: p.read_bytes() for p in samples.rglob("*.parquet")}
    bad_val = track(1, "1").filter(pl.col("frame_id") < 40).with_columns(pl.col("x") + 910.0, pl.col("y") + 1004.0)
    (result, text), _ = _preprocess(tmp_path, on_ln(3), bad_val)
    assert result.exit_code == 1 and f"{LN}_val.csv" in text
    assert {p: p.read_bytes() for p in samples.rglob("*.parquet")} == before  # train not replaced alone
    assert not [p for p in samples.rglob("*") if p.name.endswith(".tmp")]


def test_stale_tmp_leftovers_are_removed_and_ignored_by_git(tmp_path: Path) -> None:
    leftover = tmp_path / ".metrics.json.k1ll3d.tmp"
    leftover.write_text("partial")
    old = time.time() - 60
    os.utime(leftover, (old, old))
    write_json(tmp_path / "metrics.json", {"a": 1})
    assert not leftover.exists() and json.loads((tmp_path / "metrics.json").read_text()) == {"a": 1}
    probe = "data/samples/train/.DR_USA_Intersection_MA.parquet.abc123.tmp"
    assert subprocess.run(["git", "check-ignore", "-q", probe], cwd=ROOT).returncode == 0
    assert subprocess.run(["git", "check-ignore", "-q", f"data/raw/simulated/{MARKER}"], cwd=ROOT).returncode == 0
