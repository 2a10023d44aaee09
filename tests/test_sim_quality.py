"""Quality measures (pipeline.sim.quality) on hand-made tracks: footprint overlap, yaw-rate spikes,
lanelet coverage, lateral spread over wide lanelets, hard braking."""
from __future__ import annotations

import lanelet2
import numpy as np
import polars as pl
import pytest

from pipeline.data.maps import load_scenario_map
from pipeline.sim.quality import (
    _assign_lanelets,
    MIN_COVERAGE_LENGTH,
    CAR_WIDTH,
    boxes_overlap,
    braking_shares,
    flow_by_quarter,
    lanelet_coverage,
    lanelet_width,
    lateral_spread,
    overlap_share,
    route_lanelets,
    stopped_share_by_quarter,
    yaw_rate_stats,
)
from pipeline.sim.routes import build_network

MAPS = "data/maps"


def _frame(rows: list[tuple]) -> pl.DataFrame:
    cols = ("case_id", "track_id", "frame_id", "x", "y", "vx", "vy", "psi_rad", "length", "width")
    return pl.DataFrame([dict(zip(cols, r)) for r in rows])


def test_boxes_overlap_separating_axis() -> None:
    half = np.array([[2.0, 1.0]])
    c0 = np.zeros((1, 2))
    # Side by side 2.1 m apart: apart; 1.9 m apart: overlapping; crossed at 90 degrees, corner gap.
    assert not boxes_overlap(c0, np.zeros(1), half, np.array([[0.0, 2.1]]), np.zeros(1), half)[0]
    assert boxes_overlap(c0, np.zeros(1), half, np.array([[0.0, 1.9]]), np.zeros(1), half)[0]
    assert boxes_overlap(c0, np.zeros(1), half, np.array([[2.5, 0.0]]), np.array([np.pi / 2]), half)[0]
    assert not boxes_overlap(c0, np.zeros(1), half, np.array([[3.1, 0.0]]), np.array([np.pi / 2]), half)[0]
    # Rotated 45 degrees: the axis-aligned boxes would overlap, the oriented ones do not.
    assert not boxes_overlap(c0, np.full(1, np.pi / 4), half, np.array([[2.2, -2.2]]), np.full(1, np.pi / 4), half)[0]


def test_overlap_share_counts_frames() -> None:
    rows = []
    for f in range(1, 11):
        rows.append((1.0, 1, f, 0.0, 0.0, 1.0, 0.0, 0.0, 4.5, 1.8))
        rows.append((1.0, 2, f, 3.0 if f <= 3 else 10.0, 0.0, 1.0, 0.0, 0.0, 4.5, 1.8))  # overlaps in 3 of 10 frames
    assert overlap_share(_frame(rows)) == pytest.approx(0.3)


def test_yaw_rate_stats_detect_vertex_spikes() -> None:
    def track(psi: np.ndarray) -> pl.DataFrame:
        return _frame([(1.0, 1, f + 1, 0.0, 0.0, 5 * np.cos(p), 5 * np.sin(p), float(p), 4.5, 1.8) for f, p in enumerate(psi)])

    smooth = yaw_rate_stats(track(np.linspace(0.0, np.pi / 2, 100)))
    kinked = yaw_rate_stats(track(np.repeat(np.linspace(0.0, np.pi / 2, 10), 10)))
    assert smooth["yaw_change_p99"] < 1.0 < kinked["yaw_change_p99"]
    assert smooth["yaw_rate_p50"] == pytest.approx(np.degrees(np.pi / 2 / 99 / 0.1), rel=1e-6)


def test_lanelet_coverage_of_one_route() -> None:
    sc = "DR_DEU_Roundabout_OF"
    lmap = load_scenario_map(MAPS, sc)
    net = build_network(lmap, sc)
    r = net.routes[0]
    psi = np.arctan2(np.gradient(r.xy[:, 1]), np.gradient(r.xy[:, 0]))
    rows = [(1.0, 1, k + 1, float(x), float(y), 1.0, 0.0, float(p), 4.5, 1.8) for k, ((x, y), p) in enumerate(zip(r.xy[::2], psi[::2]))]
    cov = lanelet_coverage(_frame(rows), lmap, sc)
    used = {lid for lid, n in cov["counts"].items() if n}
    # Overlapping lanelets (intersection interiors) may catch a few samples of a neighbour.
    counted = {lid for lid in r.lanelets if lanelet2.geometry.length2d(lmap.laneletLayer[lid]) >= MIN_COVERAGE_LENGTH}
    assert len(used - counted) <= 1 and len(used & counted) >= len(counted) - 2
    long_enough = [ll for ll in route_lanelets(lmap, sc) if lanelet2.geometry.length2d(ll) >= MIN_COVERAGE_LENGTH]
    assert cov["n_lanelets"] == len(long_enough) and 0 < cov["share"] < 1


def test_stopped_share_by_quarter_follows_case_order() -> None:
    # 8 cases, one row each: the first four move, the last four stand.
    df = pl.DataFrame({"case_id": [float(c) for c in range(1, 9)], "vx": [5.0] * 4 + [0.1] * 4, "vy": [0.0] * 8})
    assert stopped_share_by_quarter(df.sample(fraction=1.0, shuffle=True, seed=1)) == [0.0, 0.0, 1.0, 1.0]


def test_flow_by_quarter_is_the_summed_speed_per_frame() -> None:
    # 8 cases of 2 frames: cases 1-4 hold two cars at 5 and 3 m/s (8 m/s per frame), cases 5-8 one car at 0.5 m/s
    # in one of their frames and none in the other (0.25 m/s per frame): a jam whose traffic no longer covers ground.
    rows = [(c, t, f, 5.0 if t == 1 else 3.0) for c in range(1, 5) for t in (1, 2) for f in (1, 2)]
    rows += [(c, 1, 1, 0.5) for c in range(5, 9)] + [(c, 2, 2, 0.0) for c in range(5, 9)]
    df = pl.DataFrame(rows, schema=["case_id", "track_id", "frame_id", "vx"], orient="row").with_columns(vy=pl.lit(0.0))
    assert flow_by_quarter(df.sample(fraction=1.0, shuffle=True, seed=1)) == [8.0, 8.0, 0.25, 0.25]


def _along(ll: lanelet2.core.ConstLanelet, offsets: np.ndarray) -> list[tuple]:
    """One car per offset (m, + left), each driving the lanelet's centreline shifted by its offset."""
    c = np.array([(p.x, p.y) for p in ll.centerline])
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(c, axis=0).T))])
    u = np.linspace(0.05, 0.95, 60) * cum[-1]
    xy = np.column_stack([np.interp(u, cum, c[:, 0]), np.interp(u, cum, c[:, 1])])
    psi = np.unwrap(np.arctan2(*np.gradient(xy, axis=0).T[::-1]))
    normal = np.column_stack([-np.sin(psi), np.cos(psi)])
    return [(1.0, k + 1, f + 1, *(xy[f] + d * normal[f]), 5 * np.cos(psi[f]), 5 * np.sin(psi[f]), float(psi[f]), 4.5, 1.8)
            for k, d in enumerate(offsets) for f in range(len(u))]


def test_lateral_spread_measures_how_much_of_a_wide_lanelet_the_cars_use() -> None:
    sc = "DR_USA_Roundabout_FT"
    lmap = load_scenario_map(MAPS, sc)
    ll = max(route_lanelets(lmap, sc), key=lanelet_width)
    width = lanelet_width(ll)
    assert width > 5.0  # FT's ring is about two lanes wide
    # 21 cars at offsets -1..1 m: the 5th-95th percentile range is 1.8 m, whichever the lanelet's direction
    spread = lateral_spread(_frame(_along(ll, np.linspace(-1.0, 1.0, 21))), lmap, sc)[ll.id]
    assert spread["spread"] == pytest.approx(1.8, abs=0.1)
    assert spread["share"] == pytest.approx(spread["spread"] / (width - CAR_WIDTH))
    on_line = lateral_spread(_frame(_along(ll, np.zeros(21))), lmap, sc)[ll.id]
    assert on_line["spread"] < 0.05
    # fewer frames than min_frames: not measured
    assert ll.id not in lateral_spread(_frame(_along(ll, np.zeros(2))), lmap, sc)


def test_lateral_spread_counts_a_car_for_the_lanelet_of_its_path_where_two_overlap() -> None:
    # OF's ring lanelet 30040 overlaps 30038, which joins it: 21 cars drive a route through 30040 at offsets of
    # -2..2 m from its driving line. Those on 30038's side are nearer 30038's centreline, but their path (first
    # frame to last) runs through 30040: the spread is the cars' 5th-95th percentile range, about 3.6 m.
    sc = "DR_DEU_Roundabout_OF"
    lmap = load_scenario_map(MAPS, sc)
    route = next(r for r in build_network(lmap, sc).routes if 30040 in r.lanelets)
    assert 30038 not in route.lanelets and lanelet2.geometry.overlaps2d(lmap.laneletLayer[30040], lmap.laneletLayer[30038])
    xy = route.xy[::2]
    psi = np.unwrap(np.arctan2(*np.gradient(xy, axis=0).T[::-1]))
    normal = np.column_stack([-np.sin(psi), np.cos(psi)])
    rows = [(1.0, k + 1, f + 1, *(xy[f] + d * normal[f]), 5 * np.cos(psi[f]), 5 * np.sin(psi[f]), float(psi[f]), 4.5, 1.8)
            for k, d in enumerate(np.linspace(-2.0, 2.0, 21)) for f in range(len(xy))]
    df = _frame(rows)
    spread = lateral_spread(df, lmap, sc, min_frames=50)[30040]["spread"]
    assert spread == pytest.approx(3.6, abs=0.3)
    # the nearest centreline alone gives the cars on 30038's side to 30038
    lanelets = route_lanelets(lmap, sc)
    best, offset = _assign_lanelets(df.select("x", "y").to_numpy(), df["psi_rad"].to_numpy(), lanelets, np.pi / 4)
    nearest = offset[best == [ll.id for ll in lanelets].index(30040)]
    assert np.subtract(*np.percentile(nearest, [95, 5])) < spread - 1.0


def test_braking_shares_count_decelerating_steps_within_a_track() -> None:
    # 11 frames, 10 steps: 3 brake at 5 m/s^2 (0.5 m/s per frame), 1 at 6 m/s^2, the rest keep the speed
    speeds = [10.0, 9.5, 9.0, 8.5, 7.9, 7.9, 7.9, 7.9, 7.9, 7.9, 7.9]
    rows = [(1.0, 1, f + 1, 0.0, 0.0, v, 0.0, 0.0, 4.5, 1.8) for f, v in enumerate(speeds)]
    # a second track that starts slow is no deceleration of the first; a gap of frames is no step
    rows += [(1.0, 2, f + 1, 0.0, 0.0, 1.0, 0.0, 0.0, 4.5, 1.8) for f in range(11)]
    rows += [(1.0, 3, f, 0.0, 0.0, v, 0.0, 0.0, 4.5, 1.8) for f, v in ((1, 9.0), (5, 1.0))]
    shares = braking_shares(_frame(rows))
    assert shares[4.0] == pytest.approx(4 / 20) and shares[5.5] == pytest.approx(1 / 20)
