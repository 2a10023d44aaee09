"""Samples: target frame, labels, agent slots, target rules, Parquet schema and metadata."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
import typer
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from pipeline.data.interaction import write_tracks
from pipeline.data.loader import load_samples
from pipeline.params import ParamsError, params_hash
from pipeline.data.samples import (
    FEATURES,
    SCHEMA_VERSION,
    PreprocessConfig,
    Shapes,
    arrow_schema,
    stage_params,
    target_priority,
    write_samples,
)
from pipeline.data.raster import N_CHANNELS
from pipeline.stages import preprocess

PRE = {"raster_resolution": 2.0, "max_agents": 4, "max_targets_per_case": 8, "seed": 0}
C = 3


def track(case: int, tid: str, *, frames: range = range(1, 41), x0: float = 0.0, y0: float = 0.0,
          psi: float = 0.0, speed: float = 5.0, pedestrian: bool = False) -> pl.DataFrame:
    """Validated-tracks rows of one agent moving straight at ``speed`` m/s along world heading ``psi``."""
    f = np.array(list(frames))
    t = (f - 1) * 0.1
    vx, vy = speed * np.cos(psi), speed * np.sin(psi)
    n = len(f)
    return pl.DataFrame(
        {
            "case_id": np.full(n, case, dtype=np.int64),
            "track_id": [tid] * n,
            "frame_id": f,
            "timestamp_ms": f * 100,
            "agent_type": ["pedestrian/bicycle" if pedestrian else "car"] * n,
            "x": x0 + vx * t,
            "y": y0 + vy * t,
            "vx": np.full(n, vx),
            "vy": np.full(n, vy),
            "psi_rad": [None if pedestrian else psi] * n,
            "length": [None if pedestrian else 4.5] * n,
            "width": [None if pedestrian else 1.8] * n,
        },
        schema_overrides={"psi_rad": pl.Float64, "length": pl.Float64, "width": pl.Float64},
    )


def fake_patches(origin_xy: np.ndarray, origin_psi: np.ndarray) -> np.ndarray:
    """A stand-in for raster.crop_patches: pixel value encodes the sample's rounded origin x."""
    h, w = PreprocessConfig.from_params(PRE).raster_hw()
    out = np.zeros((len(origin_xy), C, h, w), dtype=np.uint8)
    out[:] = (np.rint(origin_xy[:, 0]) % 256).astype(np.uint8)[:, None, None, None]
    return out


def build(tmp_path: Path, df: pl.DataFrame, split: str = "train", **kw) -> tuple[dict, object, Path]:
    path = tmp_path / split / "DR_TEST.parquet"
    pre = {**PRE, **kw.pop("pre", {})}
    summary = write_samples(df, path, scenario="DR_TEST", split=split, preprocess=pre,
                            patches=fake_patches, n_channels=C, **kw)
    return pq.read_table(path).to_pydict(), summary, path


def agents_of(rows: dict, i: int) -> tuple[np.ndarray, np.ndarray]:
    a = np.array(rows["agents"][i], dtype=np.float32).reshape(PRE["max_agents"], 10, len(FEATURES))
    v = np.array(rows["agents_valid"][i]).reshape(PRE["max_agents"], 10)
    return a, v


def test_straight_target_east_label_and_speed(tmp_path: Path) -> None:
    rows, summary, _ = build(tmp_path, track(1, "1", x0=100.0, y0=50.0, psi=0.0, speed=10.0))
    assert summary.samples == 1 and rows["track_id"] == [1] and rows["case_id"] == [1]
    future = np.array(rows["future"][0]).reshape(30, 2)
    np.testing.assert_allclose(future[-1], [0.0, 30.0], atol=1e-4)
    np.testing.assert_allclose(future[:, 1], 10.0 * 0.1 * np.arange(1, 31), atol=1e-4)
    assert rows["speed_final"][0] == pytest.approx(10.0) and rows["speed_now"][0] == pytest.approx(10.0)
    assert rows["heading_now"][0] == pytest.approx(np.pi / 2) and rows["heading_final"][0] == pytest.approx(np.pi / 2)
    assert rows["origin_x"][0] == pytest.approx(109.0) and rows["origin_y"][0] == pytest.approx(50.0)
    assert rows["origin_psi"][0] == 0.0
    a, v = agents_of(rows, 0)
    assert v[0].all() and not v[1:].any() and not a[1:].any()
    np.testing.assert_allclose(a[0, :, 1], 10.0 * 0.1 * np.arange(-9, 1), atol=1e-4)  # y: approaching origin
    np.testing.assert_allclose(a[0, -1], [0, 0, 0, 10, 0, 1, 4.5, 1.8, 1], atol=1e-5)
    raster = np.frombuffer(rows["raster"][0], dtype=np.uint8)  # fixed-size binary, row-major [C, H, W]
    assert raster.size == C * 44 * 23 and (raster == 109).all()  # cropped at the t_c origin


def test_north_east_target_future_along_plus_y(tmp_path: Path) -> None:
    rows, _, _ = build(tmp_path, track(1, "1", x0=-3.0, y0=7.0, psi=np.pi / 4, speed=8.0))
    future = np.array(rows["future"][0]).reshape(30, 2)
    np.testing.assert_allclose(future[:, 0], 0.0, atol=1e-4)
    assert (np.diff(future[:, 1]) > 0).all() and future[-1, 1] == pytest.approx(24.0, abs=1e-4)


def test_agent_slots_order_validity_and_pedestrians(tmp_path: Path) -> None:
    df = pl.concat([
        track(1, "1", psi=0.0, speed=10.0),                                  # target: at (9, 0) at t_c
        track(1, "2", x0=9.0, y0=30.0, psi=np.pi),                          # 30 m north, driving west
        track(1, "5", x0=9.0, y0=-4.0, speed=0.0, frames=range(1, 6)),      # left before t_c: last seen 4 m away
        track(1, "P3", x0=11.0, y0=2.0, psi=np.pi / 2, speed=1.0, pedestrian=True),  # 3.5 m, walking north
        track(1, "7", x0=9.0, y0=1.0, frames=range(11, 41)),                # appears after t_c: excluded
    ])
    rows, summary, _ = build(tmp_path, df)
    assert rows["track_id"] == [1, 2]  # the far car is a complete track: also a target
    assert summary.incomplete_cars == 2 and summary.tracks == 5 and summary.cars == 4
    a, v = agents_of(rows, 0)
    # slots: target, pedestrian (at t_c hypot(2, 2.9) m away), car 5 (4 m, last seen frame 5), car 2 (~30 m)
    assert v[0].all() and v[1].all() and v[2, :5].all() and not v[2, 5:].any() and v[3].all()
    ped = a[1, -1]
    # target frame: +y east (target heading), +x = world south; pedestrian at world (11, 2.9) -> local (-2.9, 2)
    np.testing.assert_allclose(ped[:2], [-2.9, 2.0], atol=1e-4)
    np.testing.assert_allclose(ped[2:4], [-1.0, 0.0], atol=1e-5)  # walking north = local -x
    np.testing.assert_allclose(ped[4:6], [-1.0, 0.0], atol=1e-5)  # heading from velocity: local pi
    assert ped[6] == 0 and ped[7] == 0 and ped[8] == 0
    np.testing.assert_allclose(a[2, 4, :2], [4.0, 0.0], atol=1e-4)  # car 5 at world (9, -4): 4 m to the right
    assert not a[2, 5:].any()
    assert a[3, -1, 8] == 1.0


def test_train_cap_is_deterministic_and_order_independent(tmp_path: Path) -> None:
    cars = [track(c, str(t), x0=5.0 * t, y0=c) for c in (3, 11) for t in range(1, 11)]
    df = pl.concat(cars + [track(12, "1", frames=range(2, 41)), track(12, "P1", pedestrian=True)])
    rows, summary, _ = build(tmp_path / "a", df)
    assert summary.samples == 16 and summary.cases == 3 and summary.cases_without_target == 1
    assert summary.complete_cars_unused == 4 and summary.incomplete_cars == 1
    shuffled = df.sample(fraction=1.0, shuffle=True, seed=1)
    rows2, _, path = build(tmp_path / "b", shuffled, chunk_cases=1)
    assert rows2["case_id"] == rows["case_id"] and rows2["track_id"] == rows["track_id"]
    assert pq.ParquetFile(path).num_row_groups == 2  # one per chunk with samples
    for case in (3, 11):
        kept = [t for c, t in zip(rows["case_id"], rows["track_id"]) if c == case]
        pri = target_priority(0, np.full(10, case), np.arange(1, 11))
        assert sorted(kept) == sorted((np.argsort(pri)[:8] + 1).tolist())
    rows3, _, _ = build(tmp_path / "c", df, pre={"seed": 5})
    assert rows3["track_id"] != rows["track_id"]


def test_val_one_target_closest_to_centroid(tmp_path: Path) -> None:
    df = pl.concat([track(1, str(t), x0=10.0 * t) for t in range(1, 6)] + [track(2, "4", y0=3.0), track(2, "9")])
    rows, summary, _ = build(tmp_path, df, split="val")
    assert rows["case_id"] == [1, 2] and rows["track_id"] == [3, 4]  # centre car; tie -> lowest id
    assert summary.samples == 2 and summary.complete_cars_unused == 5


def test_parquet_schema_and_metadata(tmp_path: Path) -> None:
    _, _, path = build(tmp_path, track(1, "1"))
    pf = pq.ParquetFile(path)
    shapes = Shapes(A=4, T=10, F=9, C=C, H=44, W=23)
    assert pf.schema_arrow.remove_metadata().equals(arrow_schema(shapes))
    meta = pf.schema_arrow.metadata
    assert meta[b"h2c.schema_version"] == SCHEMA_VERSION.encode()
    assert Shapes.from_json(meta[b"h2c.shapes"]) == shapes
    stage = stage_params(PRE, "DR_TEST")
    assert json.loads(meta[b"h2c.params"]) == stage
    assert meta[b"h2c.params_hash"] == params_hash(stage).encode()
    assert pf.metadata.row_group(0).column(0).compression == "ZSTD"


def test_failure_leaves_no_file(tmp_path: Path) -> None:
    def broken(origin_xy: np.ndarray, origin_psi: np.ndarray) -> np.ndarray:
        raise RuntimeError("killed")

    out = tmp_path / "train" / "DR_TEST.parquet"
    with pytest.raises(RuntimeError):
        write_samples(track(1, "1"), out, scenario="DR_TEST", split="train", preprocess=PRE,
                      patches=broken, n_channels=C)
    assert not out.exists() and list(out.parent.iterdir()) == []


def test_bad_params() -> None:
    with pytest.raises(ParamsError, match="preprocess.max_agents"):
        PreprocessConfig.from_params({**PRE, "max_agents": 0})
    with pytest.raises(ParamsError, match="missing key 'preprocess.seed'"):
        PreprocessConfig.from_params({k: v for k, v in PRE.items() if k != "seed"})


@settings(max_examples=25, deadline=None)
@given(psi=st.floats(-np.pi, np.pi), speed=st.floats(0.5, 30.0), x0=st.floats(-1e3, 1e3), y0=st.floats(-1e3, 1e3))
def test_any_straight_target_has_its_future_on_plus_y(tmp_path_factory, psi: float, speed: float,
                                                      x0: float, y0: float) -> None:
    rows, _, _ = build(tmp_path_factory.mktemp("h"), track(1, "1", x0=x0, y0=y0, psi=psi, speed=speed))
    future = np.array(rows["future"][0]).reshape(30, 2)
    np.testing.assert_allclose(future[:, 0], 0.0, atol=1e-3)
    np.testing.assert_allclose(future[-1, 1], 3.0 * speed, rtol=1e-4)
    assert rows["heading_final"][0] == pytest.approx(np.pi / 2, abs=1e-5)


def test_stage_end_to_end_with_real_map(tmp_path: Path) -> None:
    scenario = "DR_CHN_Roundabout_LN"
    raw = tmp_path / "raw"
    # on LN's drivable area at t_c (the stage refuses splits whose targets lie off the map)
    cases = pl.concat([track(c, str(t), x0=910.0 + 3 * t, y0=1003.0 + c, speed=6.0) for c in (1, 2) for t in (1, 2)])
    write_tracks(cases, raw / "train" / f"{scenario}_train.csv")
    write_tracks(cases.with_columns(pl.col("x") + 1.5), raw / "val" / f"{scenario}_val.csv")  # not the train cases
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({
        "data": {"raw_root": str(raw), "maps_dir": str(Path(__file__).parents[1] / "data" / "maps"),
                 "samples_dir": str(tmp_path / "samples")},
        "preprocess": {**PRE, "raster_resolution": 1.0},
        "stream": {scenario: {"task": 1, "short": "LN", "kind": "roundabout"}},
    }))
    app = typer.Typer()
    app.command()(preprocess.main)
    result = CliRunner().invoke(app, ["--params", str(params), "--scenario", scenario])
    assert result.exit_code == 0, result.output
    assert "4 samples from 2 cases" in result.output and "2 complete cars not chosen" in result.output
    ss = load_samples([tmp_path / "samples" / s / f"{scenario}.parquet" for s in ("train", "val")])
    assert len(ss) == 6 and ss.tensors["raster"].shape[1:] == (N_CHANNELS, 87, 46)

    (raw / "val" / f"{scenario}_val.csv").unlink()
    result = CliRunner().invoke(app, ["--params", str(params), "--scenario", scenario, "--split", "val"])
    assert result.exit_code == 1 and f"{scenario}_val.csv: track file not found" in result.output.replace("\n", "")
    assert "Traceback" not in result.output
