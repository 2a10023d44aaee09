"""The traffic simulator: INTERACTION format, physical plausibility, determinism, ZS split."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from matplotlib.path import Path as MplPath

from pipeline.data.interaction import read_tracks
from pipeline.data.maps import load_scenario_map
from pipeline.sim.routes import vehicle_rules
from pipeline.data.interaction import COLUMNS, N_FRAMES, write_tracks
from pipeline.params import load_params
from pipeline.sim.quality import lanelet_coverage, overlap_share, stopped_share_by_quarter, yaw_rate_stats
from pipeline.sim.routes import build_network
from pipeline.sim.config import DT, MAX_TARGETS_PER_CASE, SimConfig, split_rng
from pipeline.sim.simulate import simulate_scenario
from pipeline.sim import traffic
from pipeline.sim.traffic import TrafficSim, leaders
from pipeline.tasks import PAPER_STREAM

MAPS = "data/maps"
PARAMS = Path(__file__).resolve().parents[1] / "params.yaml"
CFG = replace(SimConfig(), warmup_s=20.0)
N_TRAIN, N_VAL = 40, 4
SCENARIOS = ["DR_USA_Intersection_MA", "DR_USA_Roundabout_FT"]
SCENARIOS_ALL = list(PAPER_STREAM.scenarios)


@pytest.fixture(scope="module", params=SCENARIOS)
def sim(request: pytest.FixtureRequest) -> tuple[str, object, dict[str, pl.DataFrame]]:
    lmap = load_scenario_map(MAPS, request.param)
    return request.param, lmap, simulate_scenario(lmap, request.param, N_TRAIN, N_VAL, seed=3, cfg=CFG)


def _complete_per_case(df: pl.DataFrame) -> pl.Series:
    n = df.group_by("case_id", "track_id").agg(pl.len().alias("n"))
    return n.group_by("case_id").agg((pl.col("n") == N_FRAMES).sum().alias("c")).sort("case_id")["c"]


def test_csv_format_and_reader(sim, tmp_path: Path) -> None:
    scenario, _, tables = sim
    for split, df in tables.items():
        path = tmp_path / split / f"{scenario}_{split}.csv"
        write_tracks(df, path, float_precision=3)
        lines = path.read_text().splitlines()
        assert lines[0] == ",".join(COLUMNS)
        first = lines[1].split(",")
        assert first[0] == "1.0" and first[1].isdigit() and first[4] == "car"
        assert all(len(v.split(".")[1]) <= 3 for v in first[5:10])
        back = read_tracks(path)  # the project's validating reader
        assert back.height == df.height
        assert set(back["frame_id"].unique().to_list()) == set(range(1, N_FRAMES + 1))
        assert (back["timestamp_ms"] == back["frame_id"] * 100).all()


def test_counts(sim) -> None:
    _, _, tables = sim
    complete = _complete_per_case(tables["train"])
    assert complete.clip(upper_bound=MAX_TARGETS_PER_CASE).sum() >= N_TRAIN
    assert complete.clip(upper_bound=MAX_TARGETS_PER_CASE)[:-1].sum() < N_TRAIN
    assert tables["val"]["case_id"].n_unique() == N_VAL
    assert (_complete_per_case(tables["val"]) >= 1).all()


def _lanelet_paths(lmap) -> list[MplPath]:
    return [MplPath(np.array([(p.x, p.y) for p in ll.polygon2d()])) for ll in lmap.laneletLayer]


def test_inside_drivable_area(sim) -> None:
    _, lmap, tables = sim
    # Positions of each track, a standing car's counted once (queues otherwise dominate the share).
    df = tables["train"].unique(["case_id", "track_id", "x", "y"])
    xy = df.select("x", "y").to_numpy()
    inside = np.zeros(len(xy), dtype=bool)
    for path in _lanelet_paths(lmap):
        # Within 5 cm of a lanelet: the sign of matplotlib's radius follows the polygon's orientation.
        inside |= path.contains_points(xy, radius=0.05) | path.contains_points(xy, radius=-0.05)
    assert inside.mean() >= 0.99


@pytest.fixture(scope="module", params=SCENARIOS_ALL)
def default_train(request: pytest.FixtureRequest, default_train_tracks) -> tuple[str, pl.DataFrame]:
    """The default profile's training tracks of one scenario, as ``dvc repro`` simulates them
    (params.yaml's counts, seed and knobs, per-task demand included; conftest.py, shared with test_sim_all_maps)."""
    return request.param, default_train_tracks(request.param)


@pytest.mark.slow
def test_default_data_has_no_footprint_overlap_and_smooth_yaw(default_train) -> None:
    """On every scenario of the default profile: at most 0.1 % of frames hold two overlapping car
    footprints (oriented boxes at 90 %), and the yaw rate has no vertex spikes (p99 of its change
    per frame bounded; the raw centrelines gave 10-15 deg/s per frame)."""
    _, df = default_train
    assert overlap_share(df) <= 0.001, overlap_share(df)
    stats = yaw_rate_stats(df)
    assert stats["yaw_change_p99"] < 8.0, stats


@pytest.mark.slow
def test_default_data_does_not_gridlock(default_train) -> None:
    """Standing cars (< 0.3 m/s) stay a minority in every quarter of the run and do not pile up over
    it: a deadlock or demand above a junction's capacity shows as a share that grows to 1."""
    _, df = default_train
    quarters = stopped_share_by_quarter(df)
    assert max(quarters) <= 0.5, quarters
    assert quarters[3] <= quarters[0] + 0.25, quarters


@pytest.mark.slow
def test_default_data_drives_every_route_lanelet(default_train) -> None:
    """Every lanelet on an entry-exit path of the routing graph (at least 2 m long: shorter ones are
    connector stubs a car crosses between two frames) carries at least one training track."""
    sc, df = default_train
    cov = lanelet_coverage(df, load_scenario_map(MAPS, sc), sc)
    assert cov["share"] == 1.0, cov["empty"]


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["DR_USA_Intersection_GL", "DR_USA_Intersection_MA", "DR_USA_Roundabout_FT"])
def test_no_long_stop_inside_a_conflict_zone_unless_queued(scenario: str, monkeypatch) -> None:
    """No car stands inside one of its route's conflict clusters for more than 3 s unless it is
    queued (its leader's bumper within 8 m): a granted car clears the cluster."""
    section = load_params(PARAMS)["simulate"]
    cfg = SimConfig.from_params(section, str(PARAMS), PAPER_STREAM.by_scenario(scenario).short)
    net = build_network(load_scenario_map(MAPS, scenario), scenario)
    sim = TrafficSim(net, cfg, split_rng(5, scenario, "train"), n_worlds=4)
    t = sim.tab
    found: dict[str, np.ndarray] = {}

    def recording(tab, cfg, n_worlds, f, c, pairs=None, frame=None):  # the step's own leader search, seen from outside
        out = leaders(tab, cfg, n_worlds, f, c, pairs, frame)
        if f is c:
            found["gap"] = out[0]
        return out

    monkeypatch.setattr(traffic, "leaders", recording)
    standing = np.zeros(len(sim.veh.active))
    worst = 0.0
    for _ in range(int(240 / DT)):
        idx, _ = sim._active_group()
        found["gap"] = np.zeros(0)
        sim.step()
        gap = found["gap"]
        inside = t.in_cluster(sim.veh.route[idx], sim.veh.s[idx], sim.veh.length[idx])
        alone = inside & (sim.veh.v[idx] < 0.3) & (gap > 8.0) & sim.veh.active[idx]
        standing[idx] = np.where(alone, standing[idx] + DT, 0.0)
        worst = max(worst, float(standing.max()))
        standing[~sim.veh.active] = 0.0
    assert worst <= 3.0, worst


def test_longitudinal_acceleration_bounds(sim) -> None:
    """Speed changes between frames stay within [-6.5, 3] m/s^2 (IDM braking is capped at 6) for at least 99.9 % of the steps (the
    reported speed includes the lateral offset's share, so a few steps reach a little beyond), and
    never beyond [-8, 3.5]."""
    _, _, tables = sim
    df = tables["train"].sort("case_id", "track_id", "frame_id")
    speed = np.hypot(df["vx"].to_numpy(), df["vy"].to_numpy())
    same = (df["track_id"].to_numpy()[1:] == df["track_id"].to_numpy()[:-1]) & (
        df["case_id"].to_numpy()[1:] == df["case_id"].to_numpy()[:-1]
    )
    acc = np.diff(speed)[same] / 0.1
    assert ((acc >= -6.5) & (acc <= 3.05)).mean() >= 0.999, (acc.min(), acc.max())
    assert acc.min() >= -8.0 and acc.max() <= 3.5, (acc.min(), acc.max())


def test_speeds_headings_and_finite_differences(sim) -> None:
    _, lmap, tables = sim
    rules = vehicle_rules()
    limit = max(rules.speedLimit(ll).speedLimit for ll in lmap.laneletLayer) / 3.6
    df = tables["train"].sort("case_id", "track_id", "frame_id")
    speed = np.hypot(df["vx"].to_numpy(), df["vy"].to_numpy())
    assert speed.max() <= limit * 1.02 and speed.min() >= 0
    moving = speed > 1.0
    dpsi = np.angle(np.exp(1j * (df["psi_rad"].to_numpy() - np.arctan2(df["vy"].to_numpy(), df["vx"].to_numpy()))))
    assert np.abs(dpsi[moving]).max() < 0.01
    assert df["length"].is_between(4.0, 5.5).all() and df["width"].is_between(1.6, 2.1).all()
    # (x[t+1] - x[t]) / 0.1 against the mean of the reported velocities.
    nxt = df.with_columns(
        [pl.col(c).shift(-1).over("case_id", "track_id").alias(c + "1") for c in ("x", "y", "vx", "vy", "frame_id")]
    ).filter(pl.col("frame_id1") == pl.col("frame_id") + 1)
    fd = np.column_stack([(nxt["x1"] - nxt["x"]).to_numpy(), (nxt["y1"] - nxt["y"]).to_numpy()]) / 0.1
    mean_v = 0.5 * np.column_stack([(nxt["vx"] + nxt["vx1"]).to_numpy(), (nxt["vy"] + nxt["vy1"]).to_numpy()])
    err = np.hypot(*(fd - mean_v).T)
    assert np.quantile(err, 0.99) < 0.3 and np.quantile(err, 0.999) < 0.3 and err.max() < 1.0
    # Accelerations implied by finite differences of the velocity: |a| <= 9 m/s^2 (a velocity
    # jump below 0.9 m/s per 0.1 s step) for at least 99.9 % of the steps.
    dv = np.hypot((nxt["vx1"] - nxt["vx"]).to_numpy(), (nxt["vy1"] - nxt["vy"]).to_numpy())
    assert (dv < 0.9).mean() >= 0.999, (dv >= 0.9).mean()
    assert dv.max() < 2.0


def test_deterministic(tmp_path: Path) -> None:
    sc = "DR_DEU_Roundabout_OF"
    lmap = load_scenario_map(MAPS, sc)
    runs = [simulate_scenario(lmap, sc, 16, 2, seed=seed, cfg=CFG) for seed in (0, 0, 1)]
    blobs = []
    for k, tables in enumerate(runs):
        path = tmp_path / f"{k}.csv"
        write_tracks(tables["train"], path, float_precision=3)
        blobs.append(path.read_bytes())
    assert blobs[0] == blobs[1] and blobs[0] != blobs[2]
    # no val split (the tests that check only training tracks): the same training tracks, and no val table
    train_only = simulate_scenario(lmap, sc, 16, 0, seed=0, cfg=CFG)
    assert set(train_only) == {"train"} and train_only["train"].equals(runs[0]["train"])


def test_zs0_zs2_directions(default_train_tracks) -> None:
    """On the default profile's training tracks of the shared ZS map: ZS0 drives west, ZS2 east, on DESIGN's bands."""
    ys = {}
    for sc, cos_sign, (ylo, yhi) in (("DR_CHN_Merging_ZS0", -1, (958.0, 966.0)), ("DR_CHN_Merging_ZS2", 1, (938.0, 951.0))):
        df = default_train_tracks(sc)
        n = df.group_by("case_id", "track_id").agg(pl.len().alias("n"))
        targets = df.join(n.filter(pl.col("n") == N_FRAMES), on=["case_id", "track_id"]).filter(pl.col("frame_id") == 10)
        assert targets.height >= 600
        assert (np.sign(np.cos(targets["psi_rad"].to_numpy())) == cos_sign).mean() > 0.95
        y = targets["y"].to_numpy()
        ys[sc] = y
        assert (np.abs(y - 0.5 * (ylo + yhi)) <= 0.5 * (yhi - ylo) + 5.0).mean() > 0.85
        in_band = ((y >= ylo) & (y <= yhi)).mean()
        if cos_sign > 0:  # ZS2: DESIGN's band (real targets: y ~ 938-951 m) holds for most targets
            assert ylo <= np.median(y) <= yhi and in_band > 0.85
        else:
            # ZS0: the simulated westbound carriageway is used over its whole length and all lanes
            # (it bows south to y ~ 951 m mid-map, and every entry lane gets the same demand), so
            # only ~47 % of the targets fall in DESIGN's band of the real data (y ~ 958-966 m) and
            # the median is ~959 m; see the simulator's limits.
            assert in_band > 0.35 and np.median(y) > 956.0
    # The two tasks are separated: ZS0's targets lie north of ZS2's.
    zs0, zs2 = ys["DR_CHN_Merging_ZS0"], ys["DR_CHN_Merging_ZS2"]
    assert np.quantile(zs0, 0.05) > np.quantile(zs2, 0.95)
    assert np.median(zs0) - np.median(zs2) > 8.0
