"""The simulator's driver model, piece by piece: the enhanced IDM, the footprint watch, the route deck, the route
counter, conflict zones on a second pass of a route, the lateral room of a driver's own line, and the grant rules
that keep long runs out of gridlock."""
from __future__ import annotations

from dataclasses import replace

import lanelet2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.data.maps import load_scenario_map
from pipeline.sim.config import DT, EMERGENCY_DECEL, SimConfig, split_rng
from pipeline.sim.routes import (
    DS, ROOM_SLOPE, ROOM_SMOOTHING, _leaves_a_pocket_at_once, _polyline, _resample, _slope_limited_smooth, all_way_stop_lines,
    build_network, build_route, entries_and_exits, lanelet_paths, lateral_room, vehicle_rules,
)
from pipeline.sim.simulate import simulate_scenario, simulate_split
from pipeline.sim.tables import route_tables
from pipeline.params import load_params
from pipeline.tasks import PAPER_STREAM
from pipeline.sim.traffic import (LeaderChains, TrafficSim, enhanced_idm, footprint_watch, idm_acceleration,
                                   leader_cycle_breakers)

MAPS = "data/maps"
B = 2.0  # comfortable deceleration (m/s^2)


def _idm(v, v_l, gap, a=1.5, T=1.4, s0=2.0, v0=15.0):
    v, v_l, gap = (np.atleast_1d(np.asarray(x, dtype=float)) for x in (v, v_l, gap))
    return idm_acceleration(v, np.full_like(v, v0), np.full_like(v, a), np.full_like(v, T), B, 6.0, [(gap, v_l, np.full_like(v, s0))])


def test_enhanced_idm_is_the_idm_where_the_idm_does_not_overreact() -> None:
    """Free road and a leader far ahead: the CAH asks for no more than the IDM, so the IDM's value is kept."""
    v, v_l, gap = np.array([10.0, 10.0]), np.array([10.0, 12.0]), np.array([np.inf, 80.0])
    idm = _idm(v, v_l, gap)
    out = enhanced_idm(idm, v, np.full(2, 1.5), gap, v_l, np.zeros(2), B)
    np.testing.assert_array_equal(out, idm)


def test_enhanced_idm_calms_a_merge_but_still_stops_for_a_standing_obstacle() -> None:
    """A leader that appears 5 m ahead at the follower's own speed (a merge): the IDM brakes at its limit, the
    enhanced IDM gently (the gap is not closing). A standing obstacle 20 m ahead at 10 m/s: it brakes at least as
    hard as the kinematic need v^2 / (2 gap), so the car stops before it."""
    a = np.full(1, 1.5)
    merge = enhanced_idm(_idm(10.0, 10.0, 5.0), np.array([10.0]), a, np.array([5.0]), np.array([10.0]), np.zeros(1), B)
    assert _idm(10.0, 10.0, 5.0)[0] <= -5.9 and -B - 0.01 * 6.0 <= merge[0] < 0.0  # 1 % of the IDM stays in the blend
    idm = _idm(10.0, 0.0, 20.0)
    stop = enhanced_idm(idm, np.array([10.0]), a, np.array([20.0]), np.zeros(1), np.zeros(1), B)
    assert idm[0] <= stop[0] <= -(10.0**2) / (2 * 20.0)


def _snap(x, y, psi, v, length=4.5, width=1.8):
    n = len(x)
    psi = np.asarray(psi, dtype=float)
    return {"world": np.zeros(n, dtype=np.int64), "x": np.asarray(x, float), "y": np.asarray(y, float),
            "psi": psi, "vx": np.asarray(v, float) * np.cos(psi), "vy": np.asarray(v, float) * np.sin(psi),
            "length": np.full(n, length), "width": np.full(n, width)}


def test_footprint_watch_makes_the_car_behind_yield() -> None:
    """Crossing at right angles, car 0 heading east 6 m short of car 1's path: car 0 sees car 1 (its gap along
    its heading), car 1 sees nothing. Rear-end: only the follower sees the leader. Two cars side by side in
    adjacent lanes (3.5 m apart) and a car far ahead see nothing."""
    snap = _snap([0.0, 6.0], [0.0, -3.0], [0.0, np.pi / 2], [8.0, 6.0])
    gap, v_seen = footprint_watch(snap, np.array([0, 1]), 1)
    assert np.isfinite(gap[0]) and not np.isfinite(gap[1])
    assert gap[0] == pytest.approx(6.0 - 4.5) and v_seen[0] == pytest.approx(0.0, abs=1e-9)
    rear = footprint_watch(_snap([0.0, 6.0], [0.0, 0.0], [0.0, 0.0], [12.0, 2.0]), np.array([0, 1]), 1)[0]
    assert np.isfinite(rear[0]) and not np.isfinite(rear[1])
    apart = footprint_watch(_snap([0.0, 0.0, 40.0], [0.0, 3.5, 0.0], [0.0, 0.0, 0.0], [10.0, 10.0, 10.0]),
                            np.array([0, 1, 2]), 1)[0]
    assert not np.isfinite(apart).any()


@pytest.mark.slow
def test_route_deck_drives_every_route_of_an_entry_in_turn() -> None:
    """Every route of an entry is dealt once before any is dealt again (per world): over the arrivals of a run the
    number of vehicles per route of one entry differs by at most one, plus the one still pending. At twice
    params.yaml's demand (0.1 arrivals/s per entry) for 400 s: six times it (0.3) runs MA's all-way stop so far
    above capacity that an entry can stand blocked for minutes, and then no route of it is dealt at all."""
    sc = "DR_USA_Intersection_MA"
    net = build_network(load_scenario_map(MAPS, sc), sc)
    sim = TrafficSim(net, replace(SimConfig(), arrival_rate=0.1), split_rng(0, sc, "train"), n_worlds=3)
    seen: dict[int, int] = {}
    for _ in range(int(400 / DT)):
        sim.step()
        for slot in np.flatnonzero(sim.veh.active):
            seen.setdefault(int(sim.veh.vid[slot]), int(slot // sim.cap) * 10_000 + int(sim.veh.route[slot]))
    counts: dict[tuple[int, int], int] = {}
    for key in seen.values():
        world, route = divmod(key, 10_000)
        counts[world, route] = counts.get((world, route), 0) + 1
    for world in range(3):
        for e in range(len(sim.entry_nroutes)):
            per_route = [counts.get((world, int(r)), 0) for r in sim.entry_routes[e, : sim.entry_nroutes[e]]]
            assert max(per_route) - min(per_route) <= 2, (world, e, per_route)
            assert min(per_route) >= 1


@pytest.mark.slow
def test_route_counter_counts_the_written_tracks() -> None:
    """The route counter: one record per entry-exit route, and its train and val counts add up to the tracks
    (case, track) of the written tables."""
    sc = "DR_USA_Roundabout_FT"
    lmap = load_scenario_map(MAPS, sc)
    routes: list[dict[str, int]] = []
    tables = simulate_scenario(lmap, sc, 40, 4, seed=1, cfg=replace(SimConfig(), warmup_s=20.0), routes=routes)
    net = build_network(lmap, sc)
    assert [(r["entry"], r["exit"]) for r in routes] == [(r.entry, r.exit) for r in net.routes]
    for split in ("train", "val"):
        assert sum(r[f"{split}_tracks"] for r in routes) == tables[split].select("case_id", "track_id").n_unique()


class _EveryRouteDriven(Exception):
    """Raised by the progress callback of :func:`test_the_paper_profile_drives_every_entry_exit_pair`."""


@pytest.mark.slow
@pytest.mark.parametrize("scenario", PAPER_STREAM.scenarios)
def test_the_paper_profile_drives_every_entry_exit_pair(scenario: str) -> None:
    """The `paper` profile's training split (params.yaml's counts, seed and per-task knobs) writes a track on every
    entry-exit route of the network. The split is cut window by window, in time order, so the run stopped at the
    first window after which every route has a track is a prefix of the stage's run (same worlds, same random
    stream): what that prefix drove, the whole split drives. The paper's counts take about 50 min to simulate;
    every route is driven within the first 1-6 % of them (GL 1.0 %, LN 5.8 %)."""
    section = load_params("params.yaml")["simulate"]
    short = PAPER_STREAM.by_scenario(scenario).short
    cfg = SimConfig.from_params(section, "params.yaml", short)
    goal = section["profiles"]["paper"]["train_samples"][short]
    net = build_network(load_scenario_map(MAPS, scenario), scenario)
    tracks = np.zeros(len(net.routes), dtype=np.int64)

    def stop_once_every_route_is_driven(_: int) -> None:
        if (tracks > 0).all():
            raise _EveryRouteDriven

    with pytest.raises(_EveryRouteDriven):
        simulate_split(net, cfg, split_rng(section["seed"], scenario, "train"), n_samples=goal,
                       progress=stop_once_every_route_is_driven, tables=route_tables(net, cfg), route_tracks=tracks)
        pytest.fail(f"{scenario}: no track on {[(r.entry, r.exit) for r, k in zip(net.routes, tracks) if not k]}")


@pytest.mark.slow
def test_a_route_round_the_ring_has_a_zone_where_it_crosses_its_entry_neighbour() -> None:
    """FT: the route from lanelet 30025 round the ring to exit 30007 crosses, near its entry, the lanelet by
    which the route from 30011 leaves for the same exit; the nearest sample of the first route there is its own
    later pass beside the second, so only a search over its other passes finds the crossing (an overlap of two
    cars at right angles before the fix)."""
    sc = "DR_USA_Roundabout_FT"
    net = build_network(load_scenario_map(MAPS, sc), sc)
    tab = route_tables(net, SimConfig())
    idx = {(r.entry, r.exit): i for i, r in enumerate(net.routes)}
    a, b = idx[30025, 30007], idx[30011, 30007]
    assert tab.has_zone[a, b] and tab.has_zone[b, a]


@pytest.mark.slow
def test_lateral_room_never_exceeds_the_distance_to_the_bounds() -> None:
    """A driver's room on either side is at most the distance from the driving line to the nearest left / right
    bound of its lanelets, and at least zero; on FT's wide ring it leaves the widest car (2.1 m) about 2 m to
    move."""
    sc = "DR_USA_Roundabout_FT"
    lmap = load_scenario_map(MAPS, sc)
    net = build_network(lmap, sc)
    paths = {(p[0].id, p[-1].id): p for p in lanelet_paths(lmap)}
    widest = 0.0
    for route in net.routes:
        path = paths[route.entry, route.exit]
        for room, side in ((route.room_left, "leftBound"), (route.room_right, "rightBound")):
            pts = np.concatenate([_resample(_polyline(getattr(ll, side)), DS)[0] for ll in path])
            raw, _ = cKDTree(pts).query(route.xy)
            assert (room >= -1e-9).all() and (room <= raw + 1e-6).all()
        widest = max(widest, float((route.room_left + route.room_right).max()))
    assert widest > 4.0
    graph = lanelet2.routing.RoutingGraph(lmap, vehicle_rules())
    left, right = lateral_room(net.routes[0].xy, net.routes[0].heading, paths[net.routes[0].entry, net.routes[0].exit], graph)
    np.testing.assert_array_equal(left, net.routes[0].room_left)
    np.testing.assert_array_equal(right, net.routes[0].room_right)


def test_room_smoothing_stays_below_the_raw_room_with_a_bounded_slope_and_bend() -> None:
    """The smoothed room never exceeds the raw one, is never negative, changes by at most ``ROOM_SLOPE`` m per m
    and, where above zero, bends by at most what three moving averages of that slope allow; a constant room and the middle of
    a long wide stretch keep their whole width (the averaging is paid for only where the room bends down), and a short wide
    stretch keeps part of it (what the old +-18 m minimum filter took away)."""
    rng = np.random.default_rng(0)
    half = int(round(ROOM_SMOOTHING / DS))
    for k in range(300):
        n = int(rng.integers(5, 2000))
        if k % 3 == 0:  # steps: the nearest bound jumps
            raw = np.repeat(rng.uniform(0.0, 8.0, n // 20 + 1), 20)[:n]
        elif k % 3 == 1:  # noise
            raw = np.abs(rng.normal(3.0, 1.5, n))
        else:  # a smooth width with narrow spots
            raw = 3.0 + 2.0 * np.sin(np.arange(n) * DS / rng.uniform(2.0, 40.0)) ** 3
        room = _slope_limited_smooth(raw)
        assert (room >= 0.0).all() and (room <= raw + 1e-9).all()
        assert (np.abs(np.diff(room)) <= ROOM_SLOPE * DS + 1e-9).all()
        positive = (room[:-2] > 0.0) & (room[1:-1] > 0.0) & (room[2:] > 0.0)  # it bends where clipped at zero
        assert (np.abs(np.diff(room, 2))[positive] <= 2.0 * ROOM_SLOPE * DS / (2 * half + 1) + 1e-9).all()
    np.testing.assert_allclose(_slope_limited_smooth(np.full(400, 3.0)), 3.0)
    long = np.full(int(140 / DS), 1.0)
    long[int(20 / DS):int(120 / DS)] = 4.0  # 100 m at 4 m between narrow stretches
    room = _slope_limited_smooth(long)
    np.testing.assert_allclose(room[int(60 / DS):int(80 / DS)], 4.0)
    short = np.full(int(60 / DS), 1.0)
    short[int(20 / DS):int(40 / DS)] = 4.0  # 20 m at 4 m
    assert _slope_limited_smooth(short)[int(30 / DS)] > 1.0 + 0.5 * ROOM_SLOPE * 10.0


def test_leader_chains_tell_whether_one_car_is_queued_behind_the_other() -> None:
    """Random forests of leader chains (each car's leader has a smaller index, or none, then the slots shuffled):
    a pair (a, b) is on the chain exactly when following b's leaders reaches a."""
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 17, 200):
        for _ in range(20):
            lead = np.array([rng.integers(-1, k) if k else -1 for k in range(n)])
            perm = rng.permutation(n)  # any slot order
            inv = np.argsort(perm)
            lead = np.where(lead[perm] >= 0, inv[np.maximum(lead[perm], 0)], -1)
            a, b = rng.integers(0, n, 300), rng.integers(0, n, 300)
            expect = []
            for x, y in zip(a, b):
                chain = []
                while lead[y] >= 0:
                    y = lead[y]
                    chain.append(y)
                expect.append(x in chain)
            np.testing.assert_array_equal(LeaderChains(lead).contains(a, b), np.array(expect))


@pytest.mark.slow
def test_gl_long_run_does_not_lock_where_it_did() -> None:
    """GL at params.yaml's demand, two worlds, seed 0, ten minutes: each 120-s window keeps most cars moving in both
    worlds. Before the rules that break waits in a circle (a holder queued behind the claimant does not hold it
    back; a priority car standing at its own wait point is not about to come; the footprint watch does not yield to
    a car queued behind) world 1 stood still (98 % standing in 480-600 s): a queue from one cluster that backed up
    to the next, whose first car waited for a car of that very queue."""
    section = load_params("params.yaml")["simulate"]
    cfg = SimConfig.from_params(section, "params.yaml", "GL")
    net = build_network(load_scenario_map(MAPS, "DR_USA_Intersection_GL"), "DR_USA_Intersection_GL")
    sim = TrafficSim(net, cfg, np.random.default_rng(0), 2, route_tables(net, cfg))
    window = int(round(120.0 / DT))
    standing, present = np.zeros(2), np.zeros(2)
    for k in range(5 * window):
        sim.step()
        slots = np.flatnonzero(sim.veh.active)
        np.add.at(present, slots // sim.cap, 1.0)
        np.add.at(standing, slots // sim.cap, sim.veh.v[slots] < 0.1)
        if (k + 1) % window == 0:
            share = standing / np.maximum(present, 1.0)
            assert (share < 0.9).all(), f"window ending at {sim.time:.0f} s: standing share per world {share}"
            standing[:], present[:] = 0.0, 0.0


def _longest_stand(sim: TrafficSim, seconds: float) -> float:
    """Run ``sim`` for ``seconds``: the longest time (s) one car stood (< 0.3 m/s) without a break."""
    streak, owner, worst = np.zeros(len(sim.veh.v)), np.full(len(sim.veh.v), -1), 0.0
    for _ in range(int(round(seconds / DT))):
        sim.step()
        slots = np.flatnonzero(sim.veh.active)
        fresh = owner[slots] != sim.veh.vid[slots]
        owner[slots] = sim.veh.vid[slots]
        streak[slots] = np.where(sim.veh.v[slots] < 0.3, np.where(fresh, 0.0, streak[slots]) + DT, 0.0)
        worst = max(worst, float(streak[slots].max(initial=0.0)))
    return worst


@pytest.mark.slow
def test_no_car_waits_for_ever_at_an_all_way_stop() -> None:
    """MA at params.yaml's demand, four worlds, seed 0, five minutes: no car stands for more than 100 s. Before a car
    queued behind another approach's stop line stopped being a virtual leader, cars did (144 s; 1,400 s in a
    half-hour run): one inside the junction waited for its projected leader, queued at another approach behind a car
    that waited for the junction to clear."""
    section = load_params("params.yaml")["simulate"]
    cfg = SimConfig.from_params(section, "params.yaml", "MA")
    net = build_network(load_scenario_map(MAPS, "DR_USA_Intersection_MA"), "DR_USA_Intersection_MA")
    sim = TrafficSim(net, cfg, split_rng(0, "DR_USA_Intersection_MA", "train"), 4, route_tables(net, cfg))
    assert _longest_stand(sim, 300.0) <= 100.0


@pytest.mark.slow
def test_no_route_appears_in_a_pocket_to_leave_it_at_once() -> None:
    """EP1's entry 30066 is a pocket that opens 17 m along lane 30065: its routes that change to 30065 at once are
    dropped (a car there comes along 30065), the route that changes from 30065 into the pocket is kept, and no route
    of the paper's scenarios is dropped. The line of a lane change into a lane that began before the pocket stays
    within 25 degrees of the lanes' direction (65 when the joined lane was placed from its own start)."""
    sc = "DR_USA_Intersection_EP1"
    lmap = load_scenario_map(MAPS, sc)
    graph = lanelet2.routing.RoutingGraph(lmap, vehicle_rules())
    pocket, lane = lmap.laneletLayer[30066], lmap.laneletLayer[30065]
    leaving = list(graph.shortestPath(pocket, lmap.laneletLayer[30037]))
    assert leaving[1].id == 30065 and _leaves_a_pocket_at_once(leaving, graph)
    entering = list(graph.shortestPath(lane, lmap.laneletLayer[30020]))
    assert entering[1].id == 30066 and not _leaves_a_pocket_at_once(entering, graph)
    net = build_network(lmap, sc)
    assert not any(r.entry == 30066 and r.lanelets[1] == 30065 for r in net.routes)
    assert any(r.lanelets[:2] == (30065, 30066) for r in net.routes)
    route = build_route(leaving, graph, vehicle_rules(), all_way_stop_lines(lmap))
    direction = np.arctan2(*np.diff(_polyline(lane.centerline)[[0, -1]], axis=0)[0][::-1])
    early = route.heading[: int(20.0 / DS)]
    assert np.degrees(np.abs(np.angle(np.exp(1j * (early - direction))))).max() < 25.0
    for scenario in PAPER_STREAM.scenarios:
        m = load_scenario_map(MAPS, scenario)
        g = lanelet2.routing.RoutingGraph(m, vehicle_rules())
        entries, exits = entries_and_exits(m, g)
        assert not any(_leaves_a_pocket_at_once(list(p), g) for a in entries for b in exits
                       if (p := g.shortestPath(a, b)) is not None), scenario


def _cycles_naive(lead: np.ndarray) -> list[set[int]]:
    cycles, seen = [], set()
    for start in range(len(lead)):
        path, i = [], start
        while i >= 0 and i not in path and i not in seen:
            path.append(i)
            i = int(lead[i])
        if i >= 0 and i in path:
            cycles.append(set(path[path.index(i):]))
        seen.update(path)
    return cycles


def test_leader_cycle_breakers_frees_exactly_the_oldest_car_of_each_cycle() -> None:
    """On random follower -> leader maps (forests hanging off cycles, and no-leader cars): one car per cycle is
    freed, the one with the smallest vid, and no car off a cycle."""
    rng = np.random.default_rng(7)
    for _ in range(300):
        n = int(rng.integers(1, 40))
        lead = np.where(rng.random(n) < 0.2, -1, rng.integers(0, n, n))
        lead[lead == np.arange(n)] = -1  # nobody leads itself
        vid = rng.permutation(10 * n)[:n]
        want = np.zeros(n, dtype=bool)
        for cycle in _cycles_naive(lead):
            want[min(cycle, key=lambda k: vid[k])] = True
        assert (leader_cycle_breakers(lead, vid) == want).all(), (lead, vid)


def test_the_freed_car_of_a_leader_cycle_is_not_held_by_its_projected_leaders_gap(monkeypatch) -> None:
    """Two moving cars made each other's leader with no room to the hard no-overlap limit (a leader cycle of
    projections at a merge): the older one drives on, the other brakes as hard as a car can (EMERGENCY_DECEL: the
    limit appeared at once). With the hard limit kept for the freed car too, both stood (GL, seed 3: a world at
    96 % standing after 22 min)."""
    from pipeline.sim import traffic

    scenario = "DR_CHN_Merging_ZS2"
    cfg = SimConfig.from_params(load_params("params.yaml")["simulate"], "params.yaml", "ZS2")
    net = build_network(load_scenario_map(MAPS, scenario), scenario)
    sim = TrafficSim(net, cfg, np.random.default_rng(0), 1, route_tables(net, cfg))
    while (sim.veh.active & (sim.veh.v > 3.0)).sum() < 2:
        sim.step()
    pair = np.flatnonzero(sim.veh.active & (sim.veh.v > 3.0))[:2]

    def cycle_of_two(tab, cfg, n_worlds, f, c, pairs=None, frame=None):
        n = len(f.s)
        lead = np.full(n, -1, dtype=np.int64)
        if f is not c or n < 2:  # a newcomer's check: nothing ahead
            return np.full(n, np.inf), np.zeros(n), np.full(n, np.inf), np.zeros(n, dtype=bool), lead, np.zeros(n)
        idx = np.flatnonzero(sim.veh.active)
        a, b = (int(np.flatnonzero(idx == k)[0]) for k in pair)
        lead[a], lead[b] = b, a
        hard = np.full(n, np.inf)
        hard[[a, b]] = 0.0
        return np.full(n, 8.0), f.v.copy(), hard, np.zeros(n, dtype=bool), lead, np.zeros(n)

    monkeypatch.setattr(traffic, "leaders", cycle_of_two)
    before, v_before = sim.veh.s[pair].copy(), sim.veh.v[pair].copy()
    sim.step()
    moved = sim.veh.s[pair] - before
    oldest = int(np.argmin(sim.veh.vid[pair]))
    held = 1 - oldest
    v_held = max(v_before[held] - EMERGENCY_DECEL * DT, 0.0)
    assert sim.veh.v[pair[held]] == pytest.approx(v_held)
    assert moved[held] == pytest.approx(0.5 * (v_before[held] + v_held) * DT)
    assert moved[oldest] > moved[held] + 0.05 and sim.veh.v[pair[oldest]] > v_held + 0.5, (moved, sim.veh.vid[pair])


def _run_pair(scenario: str, short: str, unsheltered: bool = False):
    """A scenario's network, config and tables, and a route pair (a, b) sharing a run that begins more than 40 m
    along both routes, ``RouteTables.run_unsheltered`` or not: b0 on b and a0 = b0 + off on a (m)."""
    cfg = SimConfig.from_params(load_params("params.yaml")["simulate"], "params.yaml", short)
    net = build_network(load_scenario_map(MAPS, scenario), scenario)
    tab = route_tables(net, cfg)
    a0 = tab.b0 + tab.off
    k, ra, rb = next((k, a, b) for k, a, b in zip(*np.nonzero(np.isfinite(tab.b0)))
                     if a != b and tab.b0[k, a, b] > 40.0 and a0[k, a, b] > 40.0 and tab.run_unsheltered[k, a, b] == unsheltered)
    return net, cfg, tab, ra, rb, tab.b0[k, ra, rb], a0[k, ra, rb]


@pytest.mark.parametrize("scenario, short, unsheltered", [("DR_CHN_Merging_ZS2", "ZS2", False),
                                                          ("DR_USA_Roundabout_FT", "FT", True)])
def test_leaders_report_how_far_the_follower_is_from_a_virtual_leaders_run(scenario, short, unsheltered) -> None:
    """A candidate 3 m before a shared run, the follower's front 20 m before it: the candidate is a virtual leader
    and the follower is 20 m from its run (ZS2); at a run that stopping before it does not shelter (here a
    roundabout entry: the run begins on FT's ring, whose traffic crosses the entry before it) 0, as for a leader
    on the run (the candidate 5 m into it)."""
    from pipeline.sim.traffic import VehicleGroup, leaders

    _, cfg, tab, ra, rb, b0, a0 = _run_pair(scenario, short, unsheltered)
    length = np.array([4.5, 4.5])

    def lead_of_follower(s_b: float) -> tuple[int, float]:
        group = VehicleGroup(np.zeros(2, dtype=np.int64), np.array([a0 - 20.0 - 2.25, s_b]), np.array([ra, rb]),
                             length, np.array([8.0, 8.0]))
        out = leaders(tab, cfg, 1, group, group)
        return int(out[4][0]), float(out[5][0])

    lead, merge_dist = lead_of_follower(b0 - 3.0)
    assert lead == 1 and merge_dist == pytest.approx(0.0 if unsheltered else 20.0)
    assert lead_of_follower(b0 + 5.0) == (1, 0.0)


def test_a_run_of_converging_lines_is_unsheltered_and_a_shared_lanelet_is_not() -> None:
    """EP0: 30056 -> 30047 and 30019 -> 30029 share no lanelet; their lines converge to within 2 m for a few metres
    (a run of converged lines, where cars side by side touch before the lines meet). 30056 -> 30029 and
    30021 -> 30029 share their exit lanelet 30029, a run that a follower stopping before it keeps clear of."""
    scenario = "DR_USA_Intersection_EP0"
    cfg = SimConfig.from_params(load_params("params.yaml")["simulate"], "params.yaml", "EP0")
    net = build_network(load_scenario_map(MAPS, scenario), scenario)
    tab = route_tables(net, cfg)
    route = {(r.entry, r.exit): i for i, r in enumerate(net.routes)}

    def runs(a: tuple[int, int], b: tuple[int, int]) -> np.ndarray:
        ia, ib = route[a], route[b]
        return tab.run_unsheltered[np.isfinite(tab.b0[:, ia, ib]), ia, ib]

    assert runs((30056, 30047), (30019, 30029)).tolist() == [True]
    assert runs((30056, 30029), (30021, 30029)).tolist() == [False]


def test_a_car_merging_just_ahead_is_no_reason_for_full_braking_far_from_the_merge(monkeypatch) -> None:
    """A virtual leader projected 0.5 m into a moving car's front (gap -0.5 m), 1 m/s faster: 40 m before the
    shared run the follower brakes no harder than it takes to stop hard_zone m before it (v^2 / (2 x 38 m), at
    least comfortably); 4 m before it (within MERGE_BRAKE_ROOM of the hard zone) it brakes at max_decel, as the
    plain IDM does this close. (LN, seed 0: 0.10 % of steps braked at 5.5 m/s^2 or more, three in four of them
    for such a leader with the follower 10 m or more before the run.)"""
    from pipeline.sim import traffic

    net, cfg, tab, *_ = _run_pair("DR_CHN_Merging_ZS2", "ZS2")

    def decel_of_follower(merge_dist: float) -> tuple[float, float]:
        sim = TrafficSim(net, cfg, np.random.default_rng(0), 1, tab)
        while (sim.veh.active & (sim.veh.v > 3.0)).sum() < 2:
            sim.step()
        car, other = np.flatnonzero(sim.veh.active & (sim.veh.v > 3.0))[:2]

        def virtual_leader(tab, cfg, n_worlds, f, c, pairs=None, frame=None):
            n = len(f.s)
            out = [np.full(n, np.inf), np.zeros(n), np.full(n, np.inf), np.zeros(n, dtype=bool), np.full(n, -1),
                   np.zeros(n)]
            if f is c:
                idx = np.flatnonzero(sim.veh.active)
                a, b = (int(np.flatnonzero(idx == k)[0]) for k in (car, other))
                out[0][a], out[1][a], out[4][a], out[5][a] = -0.5, f.v[a] + 1.0, b, merge_dist
            return tuple(out)

        v = float(sim.veh.v[car])
        with monkeypatch.context() as m:
            m.setattr(traffic, "leaders", virtual_leader)
            m.setattr(traffic, "conflict_grant", lambda tab, cfg, veh, nw, idx, *a: np.full(len(idx), np.inf))
            m.setattr(traffic, "footprint_watch", lambda snap, vid, *a, **k: (np.full(len(vid), np.inf),
                                                                            np.zeros(len(vid))))
            sim.step()
        return v, (v - float(sim.veh.v[car])) / DT

    v, far = decel_of_follower(40.0)
    assert 0.0 < far <= max(B, v**2 / (2.0 * (40.0 - cfg.hard_zone))) + 1e-9, (v, far)
    _, near = decel_of_follower(4.0)
    assert near == pytest.approx(cfg.max_decel), near


def test_cluster_spans_join_the_clusters_a_car_cannot_stand_between() -> None:
    """Clusters 0-10, 14-20, 40-50 and 56-60 m of one route (free stretches 4, 20 and 6 m): a car needing 5 m to
    stand (7 m with the 1 m margins) enters clusters 0 and 1 as one span, cluster 2 and 3 as another; one needing
    3 m (5 m) stands between 2 and 3 but not between 0 and 1; a car at cluster 1 or 3 is inside its span."""
    from types import SimpleNamespace

    from pipeline.sim.traffic import cluster_spans

    # clusters at 0-10, 14-20, 40-50 and 56-60 m: the free stretches between them
    tab = SimpleNamespace(cluster_gap=np.array([[4.0, 20.0, 6.0, np.inf, np.inf]]))
    route = np.zeros(8, dtype=np.int64)
    c = np.array([0, 1, 2, 3, 0, 1, 2, 3])
    need = np.array([5.0] * 4 + [3.0] * 4)
    last, inside = cluster_spans(tab, route, c, need)
    assert last.tolist() == [1, 1, 3, 3, 1, 1, 2, 3]
    assert inside.tolist() == [False, True, False, True, False, True, False, False]


@pytest.mark.slow
def test_neighbour_bounds_inside_the_path_do_not_limit_the_room() -> None:
    """On FT's ring (one lanelet 14-18 m wide), the bounds of the entries and exits reach into the route's own
    lanelets; they are no limit there, so a driver's line has metres of room at the median sample (left + right;
    0.31 m when they counted)."""
    sc = "DR_USA_Roundabout_FT"
    net = build_network(load_scenario_map(MAPS, sc), sc)
    room = np.concatenate([r.room_left + r.room_right for r in net.routes])
    assert np.median(room) > 3.0, np.median(room)


def test_a_leader_beside_the_car_is_no_hard_limit() -> None:
    """Two cars of ZS2 routes that share a run, the leader 1 m (bumper to bumper) ahead along the route: with
    their footprints in line the hard no-overlap limit is that 1 m; with the leader 3 m to the side (another line
    of a wide lanelet, 1.2 m clear) there is none, and the IDM still sees the leader."""
    from pipeline.sim.traffic import VehicleGroup, leaders

    scenario = "DR_CHN_Merging_ZS2"
    cfg = SimConfig.from_params(load_params("params.yaml")["simulate"], "params.yaml", "ZS2")
    tab = route_tables(build_network(load_scenario_map(MAPS, scenario), scenario), cfg)
    ra, rb = next((a, b) for a, b in zip(*np.nonzero(tab.has_run)) if a != b)
    k = int(np.flatnonzero(np.isfinite(tab.b0[:, ra, rb]))[0])
    b0, off = tab.b0[k, ra, rb], tab.off[k, ra, rb]
    length = np.array([4.5, 4.5])
    s_b = b0 + 10.0
    group = VehicleGroup(np.zeros(2, dtype=np.int64), np.array([s_b + off - length.mean() - 1.0, s_b]),
                         np.array([ra, rb]), length, np.array([8.0, 8.0]))

    def frame(side: float) -> dict[str, np.ndarray]:
        return {"x": np.array([0.0, 5.5]), "y": np.array([0.0, side]), "psi": np.zeros(2), "width": np.full(2, 1.8)}

    in_line = leaders(tab, cfg, 1, group, group, frame=frame(0.0))
    beside = leaders(tab, cfg, 1, group, group, frame=frame(3.0))
    assert in_line[2][0] == pytest.approx(1.0) and in_line[4][0] == 1
    assert not np.isfinite(beside[2][0]) and beside[4][0] == 1 and beside[0][0] == pytest.approx(in_line[0][0])


def test_a_parked_car_is_ignored_only_by_the_cars_that_ignore_it() -> None:
    """A car standing at its wait point (``ignored``) 6 m ahead of a moving one: a watcher inside a conflict cluster
    (``ignoring``) leaves it to the grant; one outside brakes for it, as for any car (EP1: a car outside every
    cluster ran into one parked at its wait point, 25 % of frames overlapping)."""
    snap = _snap([0.0, 6.0], [0.0, 0.0], [0.0, 0.0], [8.0, 0.0])
    parked = np.array([False, True])
    outside = footprint_watch(snap, np.array([0, 1]), 1, parked, ignoring=np.array([False, False]))[0]
    inside = footprint_watch(snap, np.array([0, 1]), 1, parked, ignoring=np.array([True, False]))[0]
    assert outside[0] == pytest.approx(6.0 - 4.5) and not np.isfinite(inside[0])
    assert not np.isfinite(footprint_watch(snap, np.array([0, 1]), 1, parked)[0][0])  # default: every car ignores


def test_a_parked_car_is_left_to_the_grant_only_by_cars_of_routes_with_a_zone_with_its_own() -> None:
    """The same parked car and a watcher inside a cluster: where their routes have a conflict zone (``granted``)
    the grant orders them and the watcher ignores it; where they have none (the parked car waits for a third car)
    the watcher brakes for it (EP0: cars passing one that stood at its cluster 2 m beside their line touched it,
    0.68 % of seed 1's frames)."""
    snap = {**_snap([0.0, 6.0], [0.0, 0.0], [0.0, 0.0], [8.0, 0.0]), "route": np.array([0, 1])}
    parked, inside = np.array([False, True]), np.array([True, False])
    zone = np.array([[False, True], [True, False]])
    with_zone = footprint_watch(snap, np.array([0, 1]), 1, parked, ignoring=inside, granted=zone)[0]
    without = footprint_watch(snap, np.array([0, 1]), 1, parked, ignoring=inside, granted=np.zeros((2, 2), bool))[0]
    assert not np.isfinite(with_zone[0]) and without[0] == pytest.approx(6.0 - 4.5)
