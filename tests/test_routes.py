"""Route extraction on the real maps: counts, geometry, speed limits, stop lines, ZS split."""
from __future__ import annotations

import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.data.maps import load_scenario_map
from pipeline.sim.routes import DS, build_network, speed_cap
from pipeline.tasks import PAPER_STREAM

MAPS = "data/maps"
#: (entries, exits, routes) per map, as listed in DESIGN section 3.
COUNTS = {"MA": (8, 7, 35), "FT": (7, 6, 42), "LN": (6, 7, 42), "ZS2": (7, 7, 23), "OF": (3, 3, 9),
          "EP0": (8, 7, 37), "GL": (9, 8, 46)}


@functools.cache
def _network(scenario: str, split: str | None = None):
    """The map of ``scenario`` and its road network for ``split`` (default: the scenario's own), built once per
    module: several tests read the same networks and none changes them."""
    lmap = load_scenario_map(MAPS, scenario)
    return lmap, build_network(lmap, split or scenario)


@pytest.mark.parametrize("short", sorted(COUNTS))
def test_route_counts(short: str) -> None:
    task = next(t for t in PAPER_STREAM.tasks if t.short == short)
    _, net = _network(task.scenario, "whole-map")  # no direction split
    assert (len(net.entries), len(net.exits), len(net.routes)) == COUNTS[short]
    for r in net.routes:
        assert r.entry in net.entries and r.exit in net.exits
        step = np.hypot(*np.diff(r.xy, axis=0).T)
        assert np.allclose(step, DS, atol=0.02)
        assert np.all(np.isfinite(r.speed_limit)) and np.all(r.speed_limit > 0)


def test_zs_split_by_direction() -> None:
    zs0 = _network("DR_CHN_Merging_ZS0")[1].routes
    zs2 = _network("DR_CHN_Merging_ZS0", "DR_CHN_Merging_ZS2")[1].routes
    assert len(zs0) + len(zs2) == 23 and zs0 and zs2
    assert all(np.cos(r.mean_heading) < -0.9 for r in zs0)
    assert all(np.cos(r.mean_heading) > 0.9 for r in zs2)
    assert min(r.xy[:, 1].mean() for r in zs0) > max(r.xy[:, 1].mean() for r in zs2)


def test_speed_limits_and_stop_lines() -> None:
    ma = _network("DR_USA_Intersection_MA")[1]
    limit = ma.routes[0].speed_limit
    assert np.allclose(limit, 40 * 0.44704, atol=0.01)  # 40 mph sign
    assert sum(len(r.stop_s) > 0 for r in ma.routes) >= len(ma.routes) // 2  # all-way stop
    for r in ma.routes:
        assert np.all((r.stop_s >= 0) & (r.stop_s <= r.length))
        env = speed_cap(r, 2.5, 2.0)
        assert np.all(env <= r.speed_limit + 1e-9)
        assert np.all(env**2 * np.abs(r.curvature) <= 2.5 + 1e-6)
    ft = _network("DR_USA_Roundabout_FT")[1]
    assert all(len(r.stop_s) == 0 for r in ft.routes) and ft.yields


@pytest.mark.parametrize("task", PAPER_STREAM.tasks, ids=lambda t: t.short)
def test_lane_changes_never_cross_a_solid_line(task) -> None:
    """Every lane change a route makes joins lanelets that lanelet2 lists as left/right neighbours
    with a lane change allowed (``RoutingGraph.left/right``), and their shared boundary is not a
    solid line (no ``solid`` or ``solid_solid`` subtype). The routes make such changes on six of the
    eight maps (MA 16, LN 36, ZS2 8, EP0 16, GL 14, ZS0 15 lanelet pairs; none on FT and OF)."""
    import lanelet2
    from lanelet2.routing import RelationType

    from pipeline.sim.routes import vehicle_rules

    lmap, net = _network(task.scenario)
    graph = lanelet2.routing.RoutingGraph(lmap, vehicle_rules())
    for r in net.routes:
        for a_id, b_id in zip(r.lanelets[:-1], r.lanelets[1:]):
            a, b = lmap.laneletLayer[a_id], lmap.laneletLayer[b_id]
            rel = graph.routingRelation(a, b)
            if rel == RelationType.Successor:
                continue
            assert rel in (RelationType.Left, RelationType.Right), (a_id, b_id, rel)
            allowed = graph.left(a) if rel == RelationType.Left else graph.right(a)
            assert allowed is not None and allowed.id == b_id, (a_id, b_id)
            shared = a.leftBound if rel == RelationType.Left else a.rightBound
            subtype = shared.attributes["subtype"] if "subtype" in shared.attributes else ""
            assert "solid" not in subtype, (a_id, b_id, subtype)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(5, 300), seed=st.integers(0, 2**32 - 1), lam=st.floats(1e-3, 1e3))
def test_smoothing_spline_is_scipys_bit_for_bit(n: int, seed: int, lam: float) -> None:
    """The vectorised penalty matrix changes no bit of scipy's fit: same knots, coefficients and values."""
    from scipy.interpolate import make_smoothing_spline

    from pipeline.sim.routes import smoothing_spline

    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.uniform(0.05, 2.0, n))
    y = rng.normal(scale=20.0, size=(n, 2))
    ours, scipys = smoothing_spline(x, y, lam), make_smoothing_spline(x, y, lam=lam)
    assert np.array_equal(ours.t, scipys.t) and np.array_equal(ours.c, scipys.c)
    u = np.linspace(x[0] - 1.0, x[-1] + 1.0, 500)
    assert np.array_equal(ours(u), scipys(u))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), dist=st.floats(0.5, 10.0))
def test_the_near_pairs_grid_never_misses_two_close_lines(seed: int, dist: float) -> None:
    """The route tables skip the k-d query of a route pair that the grid calls far: that must mean no two points
    within ``dist``, lines touching at exactly ``dist`` included."""
    from scipy.spatial import cKDTree

    from pipeline.sim.tables import _near_pairs

    rng = np.random.default_rng(seed)
    lines = [np.cumsum(rng.normal(scale=dist, size=(int(rng.integers(1, 30)), 2)), axis=0) + rng.uniform(-40, 40, 2)
             for _ in range(6)]
    lines.append(lines[0][:1] + np.array([[dist, 0.0]]))  # exactly dist from a point of line 0
    near = _near_pairs(lines, dist)
    for a, la in enumerate(lines):
        for b, lb in enumerate(lines):
            d, _ = cKDTree(lb).query(la, distance_upper_bound=dist * (1 + 1e-12))
            if np.isfinite(d).any():
                assert near[a, b], (a, b, d.min())
