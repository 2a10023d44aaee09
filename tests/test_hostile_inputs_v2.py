"""Hostile inputs, second round (issue 19): special output files, physically impossible tracks, test cases
that are training cases, poisoned run results, a symlinked simulator output, a checkpoint that lies. Each
asserts that the message names the file (row, case, key) and that nothing was written or replaced."""
from __future__ import annotations

import json
import re
import os
import stat
import threading
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
from test_hostile_inputs import CHECKPOINT, LN, _preprocess, csv_file, fake_stream, invoke, on_ln, run_of, track
from test_report import _reports, write_all
from test_report import sweep as report_sweep
from typer.testing import CliRunner

from pipeline.data.interaction import InteractionFormatError, read_tracks, shared_cases, track_signatures
from pipeline.errors import InputError
from pipeline.io import atomic_path, write_json
from pipeline.report.cli import app as report_app
from pipeline.report.results import MissingRunError, RunKey, load_results
from pipeline.sim.output import MARKER, claim_out_dir
from pipeline.train.run import save_tensors

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- output paths


def _tables(reports: Path, *args: str):
    result = CliRunner().invoke(report_app, ["tables", "-f", "csv", "--reports", str(reports), *args])
    assert "Traceback" not in result.output
    return result, " ".join(result.output.split())


def test_out_to_dev_null_writes_into_the_device_and_keeps_it(tmp_path: Path) -> None:
    reports = _reports(tmp_path)
    result, text = _tables(reports, "--out", os.devnull)
    assert result.exit_code == 0, text
    assert stat.S_ISCHR(os.stat(os.devnull).st_mode)  # still the device, not a regular file


def test_out_to_a_fifo_streams_into_it(tmp_path: Path) -> None:
    reports = _reports(tmp_path)
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()))
    reader.start()
    result, text = _tables(reports, "--out", str(fifo))
    reader.join(timeout=30)
    assert result.exit_code == 0, text
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and got and got[0].startswith(b"table,method,column")


def test_out_through_a_symlink_replaces_the_file_and_keeps_the_link(tmp_path: Path) -> None:
    reports = _reports(tmp_path)
    target, link = tmp_path / "real.csv", tmp_path / "link.csv"
    target.write_text("old\n")
    link.symlink_to(target)
    result, text = _tables(reports, "--out", str(link))
    assert result.exit_code == 0, text
    assert link.is_symlink() and target.read_text().startswith("table,method,column")


def test_out_dash_is_stdout_and_a_directory_is_refused(tmp_path: Path) -> None:
    reports = _reports(tmp_path)
    result, text = _tables(reports, "--out", "-")
    assert result.exit_code == 0 and text.startswith("table,method,column") and not (Path.cwd() / "-").exists()
    result, text = _tables(reports, "--out", str(tmp_path))
    assert result.exit_code == 1 and f"--out {tmp_path}: is a directory" in text


def test_atomic_path_writes_into_a_character_device_for_every_writer(tmp_path: Path) -> None:
    with atomic_path(os.devnull) as tmp:
        tmp.write_text("discarded\n")
    assert stat.S_ISCHR(os.stat(os.devnull).st_mode)
    write_json(Path(os.devnull), {"a": 1})  # reference --out, metrics, ... all go through atomic_path
    assert stat.S_ISCHR(os.stat(os.devnull).st_mode)


# --------------------------------------------------------------------------- impossible tracks


def _cars() -> pl.DataFrame:
    return pl.concat([track(1, "1"), track(1, "2", x0=10.0), track(2, "1", speed=8.0)])


def test_a_car_that_jumps_150_m_names_file_case_track_and_frame(tmp_path: Path) -> None:
    df = _cars().with_columns(pl.when((pl.col("case_id") == 2) & (pl.col("frame_id") >= 21)).then(pl.col("x") + 150.0)
                              .otherwise(pl.col("x")).alias("x"))
    path = csv_file(tmp_path, df=df)
    with pytest.raises(InteractionFormatError, match=r"DR_TEST_val.csv: row \d+ \(case 2, track 1, frame 20 -> 21\): "
                                                     r"moves 150.80 m in 100 ms, 150.00 m away from where its reported "
                                                     r"velocity"):
        read_tracks(path)


def test_swapped_vx_vy_header_is_named(tmp_path: Path) -> None:
    path = csv_file(tmp_path, df=_cars())  # cars driving east: vx = speed, vy = 0
    text = path.read_text().splitlines()
    header = text[0].split(",")
    i, j = header.index("vx"), header.index("vy")
    header[i], header[j] = header[j], header[i]
    path.write_text("\n".join([",".join(header), *text[1:]]) + "\n")
    with pytest.raises(InteractionFormatError, match=r"DR_TEST_val.csv: columns 'vx', 'vy': the reported velocities do "
                                                     r"not match the positions.*are vx and vy swapped"):
        read_tracks(path)


def test_impossible_acceleration_and_a_car_moving_against_its_heading(tmp_path: Path) -> None:
    brake = _cars().with_columns(pl.when((pl.col("case_id") == 1) & (pl.col("track_id") == "2") & (pl.col("frame_id") == 30))
                                 .then(pl.col("vx") + 3.0).otherwise(pl.col("vx")).alias("vx"))
    with pytest.raises(InteractionFormatError, match=r"case 1, track 2, frame 29 -> 30\): velocity changes at 30.0 "
                                                     r"m/s\^2; expected at most 20 m/s\^2"):
        read_tracks(csv_file(tmp_path, "a_val.csv", brake))
    backwards = _cars().with_columns(pl.when(pl.col("case_id") == 2).then(np.pi).otherwise(pl.col("psi_rad")).alias("psi_rad"))
    with pytest.raises(InteractionFormatError, match=r"case 2, track 1, frame 1 -> 2\): a car moving at 8.0 m/s more "
                                                     r"than 90 deg away from its heading"):
        read_tracks(csv_file(tmp_path, "b_val.csv", backwards))


def test_simulated_tracks_pass_the_motion_checks(tmp_path: Path) -> None:
    from dataclasses import replace

    from pipeline.data.interaction import write_tracks
    from pipeline.data.maps import load_scenario_map
    from pipeline.sim.config import SimConfig
    from pipeline.sim.simulate import simulate_scenario

    lmap = load_scenario_map(ROOT / "data" / "maps", LN)
    splits = simulate_scenario(lmap, LN, 40, 5, seed=0, cfg=replace(SimConfig(), warmup_s=20.0))
    for split, df in splits.items():
        path = tmp_path / f"{LN}_{split}.csv"
        write_tracks(df, path)
        assert read_tracks(path, split=split).height == df.height  # nothing refused, nothing dropped


# --------------------------------------------------------------------------- leaked test cases


def test_a_val_case_copied_from_the_train_file_stops_preprocessing(tmp_path: Path) -> None:
    train = on_ln(3)
    val = pl.concat([on_ln(1).with_columns(pl.col("x") + 1.5, pl.col("case_id") + 10),  # an own case
                     train.filter(pl.col("case_id") == 2).with_columns(pl.col("case_id") + 5,  # train case 2 as case 7
                                                                       pl.col("x") + 0.01)])  # near-identical
    (result, text), samples = _preprocess(tmp_path, train, val)
    assert result.exit_code == 1
    assert f"{LN}_val.csv: 1 test case(s) are also training cases of {LN}_train.csv (val cases 7; e.g. val case 7: 2 " \
           "of its 2 moving tracks are tracks of train case 2" in text
    assert not list(samples.rglob("*.parquet"))  # nothing written, not even the train split


def test_shared_cases_ignores_look_alike_standing_cars() -> None:
    standing = lambda c: track(c, "1", speed=0.0).vstack(track(c, "2", x0=8.0, speed=0.0))  # noqa: E731
    train, val = track_signatures(standing(1)), track_signatures(standing(2))
    assert shared_cases(train, val).height == 0  # two cars waiting at one stop line in two recordings


# --------------------------------------------------------------------------- poisoned results


def _poisoned(tmp_path: Path, edit) -> str:
    sw = report_sweep(tmp_path)
    write_all(sw, {"vanilla": 0.5, "der": 0.3, "h2c": 0.05, "joint": 0.0, "er": 0.4})
    path = sw.run_dir(RunKey("der", 10, 1)) / "metrics.json"
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))
    with pytest.raises(MissingRunError) as err:
        load_results(sw)
    assert str(path) in str(err.value)
    return str(err.value)


def test_a_summary_given_as_a_string_is_refused(tmp_path: Path) -> None:
    msg = _poisoned(tmp_path, lambda d: d["groups"]["IV"].update(fde_avg="1e3"))
    assert "groups.IV.fde_avg is '1e3'; expected a finite number" in msg


def test_an_r_matrix_holding_infinity_is_refused(tmp_path: Path) -> None:
    msg = _poisoned(tmp_path, lambda d: d["R_FDE"][7].__setitem__(0, float("inf")))
    assert "R_FDE[7][0] is inf; expected a finite number or null" in msg


def test_a_summary_that_disagrees_with_the_matrices_is_refused(tmp_path: Path) -> None:
    msg = _poisoned(tmp_path, lambda d: d["groups"]["II"].update(fde_bwt=d["groups"]["II"]["fde_bwt"] - 0.5))
    assert "groups.II.fde_bwt is" in msg and "but the run's R matrices give" in msg


def test_runs_csv_with_nan_or_a_duplicated_row_is_refused(tmp_path: Path) -> None:
    reports = _reports(tmp_path)
    runs = reports / "runs.csv"
    lines = runs.read_text().splitlines()
    runs.write_text("\n".join([*lines, lines[5]]) + "\n")
    result, text = _tables(reports)
    assert result.exit_code == 1 and f"{runs}: 2 rows share one key" in text and "would bias the mean" in text
    row = lines[3].split(",")
    row[-1] = "NaN"
    runs.write_text("\n".join([*lines[:3], ",".join(row), *lines[4:]]) + "\n")
    result, text = _tables(reports)
    assert result.exit_code == 1 and f"{runs}: line 4:" in text and "'value' a finite number" in text


def test_a_method_listed_twice_is_refused(tmp_path: Path) -> None:
    from pipeline.params import ParamsError
    from pipeline.report.results import Sweep

    params = {"sweep": {"seeds": [0], "main_buffer": 10, "methods": ["der", "der"], "buffer_sizes": [10],
                        "extra_methods": [], "memory_free": ["vanilla", "joint"]}, "train": {"runs_dir": "runs"}}
    with pytest.raises(ParamsError, match=r"sweep.methods is \['der', 'der'\]; expected each value once \(der is listed twice\)"):
        Sweep.from_params(params)


# --------------------------------------------------------------------------- simulator output through a symlink


def test_a_symlinked_train_dir_out_of_out_dir_is_refused(tmp_path: Path) -> None:
    other = tmp_path / "INTERACTION" / "train"
    csv_file(other, "DR_USA_Intersection_MA_train.csv")
    before = (other / "DR_USA_Intersection_MA_train.csv").read_bytes()
    out = tmp_path / "simulated"
    out.mkdir()
    (out / "train").symlink_to(other, target_is_directory=True)
    with pytest.raises(InputError, match=r"simulated/train: a symlink out of simulate.out_dir .* the simulator never "
                                         r"writes through a link"):
        claim_out_dir(out, ["train/DR_USA_Intersection_MA_train.csv"])
    assert (other / "DR_USA_Intersection_MA_train.csv").read_bytes() == before and not (out / MARKER).exists()


def test_out_dir_itself_may_be_a_link(tmp_path: Path) -> None:
    disk = tmp_path / "big_disk"
    disk.mkdir()
    (tmp_path / "simulated").symlink_to(disk, target_is_directory=True)
    claim_out_dir(tmp_path / "simulated", ["train/X_train.csv"])
    assert (disk / MARKER).is_file()


# --------------------------------------------------------------------------- a checkpoint that lies


def _crafted(tmp_path: Path, edit) -> str:
    run_of(tmp_path, fake_stream(3)).execute()
    state = torch.load(tmp_path / CHECKPOINT, weights_only=True)
    edit(state)
    save_tensors(state, tmp_path / CHECKPOINT)
    with pytest.raises(InputError) as err:
        run_of(tmp_path, fake_stream(3)).execute()
    assert (tmp_path / (CHECKPOINT + ".corrupt")).is_file()  # moved aside: a rerun starts over
    return str(err.value)


def test_a_checkpoint_claiming_fewer_tasks_than_its_matrices_hold(tmp_path: Path) -> None:
    msg = _crafted(tmp_path, lambda s: s.update(units=s["units"][:1]))
    assert "checkpoint.pt: not a consistent checkpoint: units says rows [0] are done, but R['R_FDE'] has rows [0, 1, 2]" in msg


def test_a_checkpoint_whose_r_holds_a_string(tmp_path: Path) -> None:
    msg = _crafted(tmp_path, lambda s: s["R"].update(R_MR="0.5"))
    assert "not a consistent checkpoint: R['R_MR'] is not a square float tensor" in msg


# =========================================================================== should fix


def test_a_map_node_moved_a_degree_or_with_a_word_for_latitude_is_named(tmp_path: Path) -> None:
    import re

    from pipeline.data.maps import MapError, load_map

    src = (ROOT / "data" / "maps" / f"{LN}.osm").read_text()
    node = re.search(r'<node id="(\d+)"[^>]*lat="([^"]+)"', src)
    moved = tmp_path / "moved.osm"
    moved.write_text(src.replace(f'lat="{node.group(2)}"', f'lat="{float(node.group(2)) + 1.0}"', 1))
    with pytest.raises(MapError, match=rf"moved.osm: the lanelets span .* expected at most 5,000 m \(node {node.group(1)} "
                                       r"lies 110,\d{3} m from the others"):
        load_map(moved)
    north = tmp_path / "north.osm"
    north.write_text(src.replace(f'lat="{node.group(2)}"', 'lat="north"', 1))
    with pytest.raises(MapError, match=rf"north.osm: line \d+: node {node.group(1)} has lat='north'; expected a number"):
        load_map(north)


def test_a_case_with_twenty_thousand_cars_is_refused_before_it_is_built(tmp_path: Path) -> None:
    from pipeline.data.interaction import MAX_AGENTS_PER_CASE

    crowd = pl.concat([track(1, str(t), x0=5.0 * t).filter(pl.col("frame_id") <= 2) for t in range(MAX_AGENTS_PER_CASE + 1)])
    df = pl.concat([track(1, "99999", y0=-10.0), crowd])
    with pytest.raises(InteractionFormatError, match=r"DR_TEST_val.csv: case 1 \(from row 1\) holds 1,002 agents; "
                                                     r"expected at most 1,000 per case"):
        read_tracks(csv_file(tmp_path, df=df))


@pytest.mark.parametrize(("text", "expected"), [
    ("a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [{', '.join(['*' + p] * 10)}]\n" for p, c in zip("abcdefgh", "bcdefghi")),
     "expands to more than 100,000 values (YAML aliases of aliases?)"),
    ("x: " + "[" * 20_000 + "]" * 20_000 + "\n", "nested too deeply to read"),
])
def test_yaml_bombs_in_params_are_bounded(tmp_path: Path, text: str, expected: str) -> None:
    from pipeline.params import ParamsError, load_params

    path = tmp_path / "params.yaml"
    path.write_text(text)
    with pytest.raises(ParamsError, match=re.escape(f"{path}: {expected}")):
        load_params(path)


def _params_with(tmp_path: Path, key: str, value, base: Path | None = None) -> Path:
    import yaml

    params = yaml.safe_load((base or ROOT / "params.yaml").read_text())
    node = params
    *parents, last = key.split(".")
    for k in parents:
        node = node[k]
    node[last] = value
    path = tmp_path / "bad_params.yaml"
    path.write_text(yaml.safe_dump(params, sort_keys=False))
    return path


@pytest.mark.parametrize(("key", "value", "expected"), [
    ("data.samples_dir", [1], "data.samples_dir is [1]; expected a path"),
    ("data.samples_dir", None, "data.samples_dir is None; expected a path"),
    ("train.runs_dir", 5, "train.runs_dir is 5; expected a path"),
    ("train.runs_dir", "/tmp/elsewhere", "train.runs_dir '/tmp/elsewhere' leads out of the project"),
    ("train.runs_dir", "../runs", "train.runs_dir '../runs' leads out of the project"),
    ("train.threads", 4096, "train.threads is 4096; expected an integer >= 1 and <= "),
    ("train.lr", 0, "train.lr is 0; expected a number > 0 and <= 1"),
    ("model.channels", 100_000, "model.channels is 100000; expected an integer >= 1 and <= 256"),
])
def test_wrong_train_params_are_one_line_naming_the_file_and_key(tmp_path: Path, key: str, value, expected: str) -> None:
    from test_hostile_inputs import train_stage

    from test_hostile_inputs import stream_files

    stream_files(tmp_path / "samples", n_tasks=8)  # valid samples: the bad key is the only error
    params = _params_with(tmp_path, key, value)
    if key != "data.samples_dir":
        params = _params_with(tmp_path, "data.samples_dir", str(tmp_path / "samples"), base=params)
    out = [] if key == "train.runs_dir" else ["--out", str(tmp_path / "run")]  # --out replaces train.runs_dir
    result, text = invoke(train_stage.main, ["--params", str(params), "--method", "vanilla", "--seed", "0",
                                             "--buffer-size", "0", *out])
    assert result.exit_code == 1 and f"{params}: {expected}" in text, text
    assert not (tmp_path / "run").exists() and not (tmp_path / "elsewhere").exists()


def test_a_model_deeper_than_the_raster_and_a_negative_buffer_are_named(tmp_path: Path) -> None:
    from pipeline.params import ParamsError
    from pipeline.train.model import ModelConfig
    from test_hostile_inputs import train_stage

    with pytest.raises(ParamsError, match=r"model.depth 5 halves the 23 x 44 raster .* expected depth <= 4"):
        ModelConfig(channels=4, depth=5, agent_hidden=8, groups=2).check_raster(23, 44)
    result, text = invoke(train_stage.main, ["--method", "der", "--seed", "0", "--buffer-size", "-5"])
    assert result.exit_code == 2 and "Invalid value for '--buffer-size'" in text


@pytest.mark.parametrize(("value", "expected"), [
    ({"../DR_USA_Intersection_MA": {"task": 1, "short": "MA", "kind": "intersection"}},
     "stream.'../DR_USA_Intersection_MA': expected a scenario name (letters, digits and _)"),
    ({"DR_USA_Intersection_MA": {"task": 1, "short": "MA", "kind": "intersection"},
      "DR_USA_Roundabout_FT": {"task": 2, "short": "MA", "kind": "roundabout"}},
     "stream: the short name MA is given to two scenarios"),
    ({"DR_USA_Intersection_MA": {"task": 1, "short": "MA", "kind": "crossing"}}, "stream.DR_USA_Intersection_MA.kind is "
     "'crossing'; expected 'intersection', 'roundabout' or 'merging'"),
    ({"DR_USA_Intersection_MA": {"task": 2, "short": "MA", "kind": "intersection"}},
     "stream.DR_USA_Intersection_MA.task is 2; expected the scenario's position in the stream, 1..1"),
])
def test_a_stream_entry_as_a_path_a_short_name_twice_or_an_unknown_kind_is_refused(tmp_path: Path, value,
                                                                                  expected: str) -> None:
    from pipeline.stages import tracks as tracks_stage

    params = _params_with(tmp_path, "stream", value)
    result, text = invoke(tracks_stage.main, ["--params", str(params), "--out-dir", str(tmp_path / "tracks")])
    assert result.exit_code == 1 and f"{params}: {expected}" in text, text
    assert not (tmp_path / "tracks").exists()


def test_a_scenario_twice_in_the_stream_is_refused(tmp_path: Path) -> None:
    from pipeline.params import ParamsError, load_params

    text = (ROOT / "params.yaml").read_text()
    line = "  DR_USA_Intersection_MA: {task: 1, short: MA, kind: intersection}\n"
    path = tmp_path / "twice.yaml"
    path.write_text(text.replace(line, line + line.replace("MA}", "MA2}").replace("short: MA", "short: MA2"), 1))
    with pytest.raises(ParamsError, match=r"twice.yaml: not valid YAML: line \d+, column 3: duplicate key "
                                          r"'DR_USA_Intersection_MA'"):
        load_params(path)


def test_a_profile_is_a_name_not_a_path(tmp_path: Path) -> None:
    from pipeline.profiles import apply_profile

    params = tmp_path / "params.yaml"
    params.write_text((ROOT / "params.yaml").read_text())
    before = params.read_bytes()
    with pytest.raises(InputError, match=r"profile '../../x': expected a profile name .* not a path; known: default, paper"):
        apply_profile("../../x", params, ROOT / "profiles")
    assert params.read_bytes() == before


def test_a_timing_json_of_the_wrong_shape_shows_no_time(tmp_path: Path) -> None:
    from pipeline.sweep.view import run_wall_s

    (tmp_path / "timing.json").write_text(json.dumps({"wall_time_s": [1, 2]}))
    assert run_wall_s(tmp_path) is None
    (tmp_path / "timing.json").write_text(json.dumps({"wall_time_s": [{"train_s": 2.0, "eval_s": 0.5}]}))
    assert run_wall_s(tmp_path) == 2.5


def test_a_scheduler_that_accepts_and_never_answers_is_a_bounded_error() -> None:
    import socket
    import time

    from pipeline.sweep.cli import connect
    from pipeline.sweep.stale import SweepError

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(5)
    held: list[socket.socket] = []
    threading.Thread(target=lambda: held.extend(server.accept() for _ in range(3)), daemon=True).start()
    start = time.monotonic()
    with pytest.raises(SweepError, match=r"--address tcp://127.0.0.1:\d+: no Dask scheduler answered within 2 s"):
        connect(f"tcp://127.0.0.1:{server.getsockname()[1]}", timeout=2)
    assert time.monotonic() - start < 30
    server.close()


def test_a_stages_pattern_matching_nothing_is_an_error() -> None:
    from pipeline.sweep.stale import StageSpec, SweepError, select

    specs = [StageSpec(name, "true", ".", f"runs/{name}", ()) for name in ("train@der-200-0", "train-nomem@vanilla-0")]
    with pytest.raises(SweepError, match=r"--stages 'trian\*' matches no training stage of dvc.yaml"):
        select(specs, ["trian*"])
    assert [s.name for s in select(specs, ["train@*"])] == ["train@der-200-0"]


def test_ctrl_c_on_the_sweep_driver_is_one_line_saying_how_to_resume(tmp_path: Path, monkeypatch) -> None:
    from pipeline.sweep import cli as sweep_cli

    monkeypatch.chdir(tmp_path)
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")

    def interrupted(root):
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep_cli, "load_stages", interrupted)
    result, text = invoke(sweep_cli.main, [])
    assert result.exit_code == 130
    assert "sweep: stopped (Ctrl-C)" in text and "rerun `h2c-stage sweep` to resume" in text


def test_a_run_file_with_a_repeated_key_is_refused(tmp_path: Path) -> None:
    sw = report_sweep(tmp_path)
    write_all(sw, {"vanilla": 0.5, "der": 0.3, "h2c": 0.05, "joint": 0.0, "er": 0.4})
    path = sw.run_dir(RunKey("h2c", 10, 0)) / "metrics.json"
    text = path.read_text()
    path.write_text(text.replace('"method":', '"groups": {}, "method":', 1))  # "groups" twice: json keeps the last
    with pytest.raises(MissingRunError, match=re.escape(f"{path}: key 'groups' appears twice in one object")):
        load_results(sw)


def test_sweep_dry_run_on_a_yaml_bomb_is_one_line(tmp_path: Path, monkeypatch) -> None:
    from pipeline.sweep import cli as sweep_cli

    monkeypatch.chdir(tmp_path)
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    (tmp_path / "params.yaml").write_text("a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [{', '.join(['*' + p] * 10)}]\n" for p, c in zip("abcdefgh", "bcdefghi")))
    result, text = invoke(sweep_cli.main, ["--dry-run"])
    assert result.exit_code == 1 and "params.yaml: expands to more than 100,000 values" in text


@pytest.mark.parametrize("stage", ["simulate", "preprocess"])
def test_a_scenario_outside_the_stream_is_named_with_the_streams_scenarios(tmp_path: Path, stage: str) -> None:
    """A per-scenario stage reads only its own scenario's stream keys (what dvc.yaml declares for it), so for an
    unknown scenario it has none; the error names the stream's scenarios from the file given, not an empty list."""
    import importlib

    from pipeline.params import load_params

    params = tmp_path / "other.yaml"
    params.write_text((ROOT / "params.yaml").read_text())
    module = importlib.import_module(f"pipeline.stages.{stage}")
    result, text = invoke(module.main, ["--params", str(params), "--scenario", "DR_NOPE"])
    stream = ", ".join(load_params(params)["stream"])
    assert result.exit_code == 1, text
    assert f"{params}: scenario 'DR_NOPE' is not in stream; expected one of: {stream}" in text, text
