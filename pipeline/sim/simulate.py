"""Traffic simulator writing INTERACTION v1.2 track files on the real lanelet2 maps.

This is a **stand-in for the licensed INTERACTION tracks**, so that the pipeline runs end to end
without them. It is a simple microscopic model on the maps' lanelet graph, not a claim about
real driving behaviour.

Model (10 Hz, ``DT = 0.1`` s, map frame: x east, y north, metres; speeds m/s):

* **Routes** (:mod:`pipeline.sim.routes`): lanelet2 ``RoutingGraph`` (German vehicle rules); entries
  are lanelets without predecessor, exits without successor, one shortest path per connected
  pair; lane changes are smooth blends between centrelines; every driving line is a cubic
  smoothing spline (curvature-continuous, no heading kinks at centreline vertices). On the shared
  ZS map, ZS0 keeps the westbound routes (northern carriageway) and ZS2 the eastbound ones.
* **Arrivals**: a Poisson process per entry lanelet (``arrival_rate`` vehicles/s, one number or one
  per task in params.yaml: the busy junctions get less demand than they could not clear); an arrival
  picks a route from that entry uniformly and waits until the entry is clear: gap to the
  nearest vehicle ahead on the route at least ``s0 + v T``, and the newcomer must not appear
  closer than ``s0 + v T`` ahead of any vehicle (as a virtual leader, see below). At most one
  arrival per world enters per step (others stay due); a blocked one retries after 0.5 s.
* **Vehicles**: length ~ U(``length``), width ~ U(``width``), desired speed = speed limit x a
  normal factor (clipped to at most 1), IDM parameters per vehicle.
* **Longitudinal motion**: Intelligent Driver Model, braking bounded by ``max_decel``
  (6 m/s^2). The leader is the nearest vehicle ahead whose route shares lanelets with the
  follower's route within ``lookahead`` m, the distance measured along the follower's route.
  Routes that share no lanelet but whose driving lines converge to within 2 m at under 45
  degrees (overlapping intersection lanelets), and the first metres after a diverge while the
  lines are still within 2 m, count as shared too. Vehicles on other routes that converge on a
  shared lanelet (merges, roundabout entries) are projected onto the follower's route by their
  distance to the shared lanelet while both are within ``merge_zone`` m of it (virtual
  leaders), so arrivals at a merge are ordered by who is nearer to it and the later one brakes
  early and within ``max_decel``. Right of way (``right_of_way`` elements): a yielding vehicle
  waits before the shared lanelet while a priority vehicle would reach it within
  ``accept_gap`` s (gap acceptance), unless it can no longer stop; a priority vehicle counts a
  yielding one as a virtual leader only while that one moves (>= 1 m/s) or is at the shared
  lanelet, never while it waits. Not virtual leaders either: a vehicle waiting before a conflict
  cluster that lies before the shared lanelet, and one not yet at a conflict zone that precedes
  the shared lanelet (the zone's grant orders the two). Two vehicles projected just ahead of each
  other (side by side at a merge) are mutual leaders; only the one further behind follows. A hard
  limit (a safety net that rarely acts) keeps every vehicle at least 0.3 m behind a leader on the
  shared lanelets or at the merge point.
* **Speed caps**: the speed limit of the lanelet (``speed_limit`` regulatory elements) and the
  curvature (lateral acceleration at most ``max_lateral_accel`` using the peak curvature over
  about 1 m, :func:`pipeline.sim.routes.peak_curvature`), as a braking-feasible envelope so vehicles
  slow down before curves; speeds never exceed the limit. Finite differences of ``vx, vy``
  stay below 9 m/s^2 (checked by the tests for >= 99.9 % of steps).
* **All-way stops** (MA, EP0): every vehicle stops with its front at the stop line, waits
  ``stop_dwell`` s, then proceeds; the order through the intersection is then that of the
  conflict zones below (first to arrive).
* **Conflict zones**: where two routes' driving lines come within ``CONFLICT_DIST`` (plus their
  curve-cutting offsets) on lanelets that the routing graph reports as conflicting
  (``RoutingGraph.conflicting``), except at the same place of a lanelet run both drive (within
  ``SHARED_TOL``; a crossing with a later part of the other route stays a zone) and on the
  approach to a roundabout ring (which the merge logic above handles), the routes have a
  conflict zone; a route's zones closer than ``CONFLICT_CLUSTER_GAP`` form one cluster. Entry
  into a cluster is a grant, recomputed every step (:meth:`TrafficSim._conflict_wait`): a vehicle
  inside a cluster, or unable to stop before it braking at ``COMMIT_DECEL``, holds every zone of
  the cluster it has not cleared; a claimant (within ``APPROACH_DIST`` of the cluster) is granted
  when no zone of its cluster is held by another vehicle, its exit has room (the box rule: its
  leader faster than ``BOX_LEADER_SPEED`` or room for the car beyond the cluster; not on a
  roundabout ring, whose circulating cars must always be able to reach their exit), no
  priority vehicle (map ``right_of_way``, else the ring) that is ready to go would reach a zone
  within ``accept_gap`` s, and no conflicting claimant that precedes it is granted. Precedence
  among claimants is first to arrive (arrival times latched before the cluster, ties to the
  smaller vehicle id), a strict total order, so the greedy grant is well defined and the first
  claimant of every conflict group whose exit has room goes; a claimant that is not granted
  waits before the cluster and holds nothing. Newcomers spawn slow enough to stop before their
  first cluster, never next to a car of another route passing their entry, and never inside a
  cluster that a conflicting car holds or approaches. IDM braking is capped at ``max_decel``
  (6 m/s^2).
* **Lateral motion**: a per-vehicle share (uniform 0..1) of the route's curve-cutting offset
  (:func:`pipeline.sim.routes.cut_offset`: a long-wavelength smoothing spline, clipped to the room
  the lanelets' width leaves, up to ``CUT_MAX`` m on wide lanelets such as roundabout rings), plus
  a small smooth offset (two sinusoids in arc length, amplitude ``lateral_amplitude`` m each);
  heading ``psi_rad`` is the direction of motion of the offset path, ``vx, vy`` its velocity
  (consistent with finite differences of x, y).
* **Worlds**: a split simulates ``K`` independent replicas of the scenario in one set of arrays
  (:class:`TrafficSim`; vehicles only interact within their world), ``K`` =
  ``ceil(expected cases / windows_per_world)`` clipped to ``[1, max_worlds]``
  (:func:`n_worlds_for`; expected cases = samples / 8 for train). The warm-up is paid once per
  world. ``K`` depends on the requested count, so a larger request is not an extension of a
  smaller one.
* **Cases**: after ``warmup_s`` s, every world's continuous run is cut into disjoint 40-frame
  windows (frame 1..40, ``timestamp_ms = 100 * frame_id``); every vehicle present in a window
  is written for the frames it is present (track ids renumbered 1.. per case). Case ids follow
  (window, world) order. Train: cases are cut until the number of training samples (cars with a
  complete 40-frame track, at most 8 per case) reaches the requested count. Val: the requested
  number of cases, each with at least one complete car. Windows without a complete car are
  skipped. Train and val are independent runs.

Limits: routes are the shortest path of each entry-exit pair only (no alternative lane-level
routes, no discretionary or MOBIL lane changes), so turn pockets that no shortest path uses stay
empty; the conflict rules are conservative (a claimant waits for the whole cluster), so a
junction's capacity is below a real one's and the per-task demand in params.yaml is set below it
(at 0.12 arrivals/s per entry, MA, EP0 and GL run at about 60 % standing cars and FT's ring
fills up). No pedestrians or cyclists, constant demand, equal demand on every entry lanelet of
a scenario, no traffic lights. On ZS0 the whole westbound carriageway (which bows south to
y ~ 951 m mid-map) carries traffic, so only ~45 % of ZS0's targets fall in the y ~ 958-966 m
band of the real data (median ~958 m); ZS2's match their band (y ~ 938-951 m). Randomness: one
``numpy.random.Generator`` per (seed, scenario, split), so outputs are byte-identical for a
seed and params.
"""
from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import lanelet2
import numpy as np
import polars as pl
from scipy.spatial import cKDTree

from pipeline.data.interaction import N_FRAMES
from pipeline.errors import clip
from pipeline.params import ParamsError, check_keys, number
from pipeline.tasks import TASKS
from pipeline.sim.routes import CUT_MAX, DS, RoadNetwork, Route, build_network, speed_cap

DT = 0.1  #: simulation step (s), the INTERACTION frame interval
MAX_TARGETS_PER_CASE = 8  #: training samples counted per case at most
SPAWN_RETRY_S = 0.5  #: a blocked arrival tries again after this long (s)
CONVERGE_DIST = 2.0  #: driving lines closer than this (m), at under 45 degrees, have converged
STOP_LINE_GAP = 0.5  #: distance of the stopped front bumper before an all-way-stop line (m)
CONFLICT_DIST = 3.2  #: driving lines closer than this (m), sharing no lanelet, form a conflict zone
CONFLICT_CLUSTER_GAP = 6.0  #: conflict zones of a route closer than this (m) are entered as one
CONFLICT_MARGIN = 1.0  #: a yielding vehicle stops this far (m) before the conflict zone
CONFLICT_MIN_SPEED = 2.0  #: speed floor (m/s) of the arrival-time estimate at a conflict zone
APPROACH_DIST = 40.0  #: a vehicle's arrival time at its next conflict cluster is fixed this far before it (m)
QUEUE_GAP = 2.0  #: a vehicle this close (m, bumper gap beyond s0) behind a slow leader is queued
BOX_LEADER_SPEED = 5.0  #: a leader slower than this (m/s) beyond a conflict cluster blocks its entry
SPAWN_REACH = 6.5  #: a newcomer waits while a car of another route is this close (m) to its start point
SHARED_TOL = 3.0  #: samples of two routes this close (m) to the same place of a shared run are not in conflict
COMMIT_DECEL = 5.0  #: a vehicle that would need more than this to stop before a zone goes on (m/s^2)


@dataclass(frozen=True)
class SimConfig:
    """Knobs of the simulator (units in the names' comments); see ``simulate:`` in params.yaml."""

    arrival_rate: float = 0.06  #: Poisson arrivals per entry lanelet (1/s); params.yaml sets it per task
    warmup_s: float = 40.0  #: simulated time before the first case (s)
    lookahead: float = 60.0  #: leader search distance along the route (m)
    merge_zone: float = 30.0  #: distance before a shared lanelet within which converging vehicles interact (m)
    accept_gap: float = 3.0  #: a yielding vehicle waits while a priority vehicle is this close in time (s)
    max_lateral_accel: float = 2.5  #: curvature speed cap (m/s^2)
    comfortable_decel: float = 2.0  #: IDM b and the braking envelope before curves (m/s^2)
    max_decel: float = 6.0  #: physical braking limit (m/s^2)
    max_accel: tuple[float, float] = (1.0, 2.0)  #: IDM a, uniform range (m/s^2)
    time_headway: tuple[float, float] = (1.0, 1.8)  #: IDM T, uniform range (s)
    min_gap: tuple[float, float] = (1.5, 3.0)  #: IDM s0, uniform range (m)
    desired_speed_factor: tuple[float, float] = (0.9, 0.1)  #: mean, std of v0 / speed limit (clipped to [0.5, 1])
    length: tuple[float, float] = (4.0, 5.5)  #: vehicle length, uniform range (m)
    width: tuple[float, float] = (1.6, 2.1)  #: vehicle width, uniform range (m)
    lateral_amplitude: float = 0.15  #: amplitude of each lateral sinusoid (m)
    stop_dwell: float = 1.0  #: standstill time at an all-way stop line (s)
    max_vehicles: int = 400  #: simultaneous vehicles per world at most (arrivals wait beyond)
    hard_zone: float = 2.0  #: virtual leaders count for the no-overlap limit this close to the shared run (m)
    max_worlds: int = 128  #: parallel replicas of the scenario simulated at once, at most
    windows_per_world: int = 16  #: cases aimed at per world when choosing the number of worlds

    @classmethod
    def from_params(cls, section: dict[str, Any], source: str = "params.yaml", task: str | None = None) -> SimConfig:
        """Config from the ``simulate`` params section (keys named like the fields; the stage's own keys
        are not read here). Each value is checked against :data:`_RANGES`; :class:`ParamsError` names it.

        ``arrival_rate`` may be one number or a mapping from task short name (``MA``, ``FT``, ...) to a
        number (per-scenario demand); a mapping needs ``task``, the short name of the scenario simulated."""
        kw: dict[str, Any] = {}
        for f in fields(cls):
            if f.name not in section:
                continue
            value, key = section[f.name], f"simulate.{f.name}"
            if f.name == "arrival_rate" and isinstance(value, dict):
                shorts = [t.short for t in TASKS]
                check_keys(value, shorts, key, source)
                if task is None or task not in value:
                    raise ParamsError(f"{source}: {key} has no entry for task {task}; expected a number per task: "
                                      + ", ".join(shorts))
                value, key = value[task], f"{key}.{task}"
            low, high, low_open = _RANGES[f.name]
            if isinstance(f.default, tuple):
                if not isinstance(value, (list, tuple)) or len(value) != 2:
                    raise ParamsError(f"{source}: {key} is {clip(value)}; expected a pair [low, high]")
                pair = tuple(number(v, key, low=low, high=high, low_open=low_open, source=source) for v in value)
                if f.name != "desired_speed_factor" and pair[0] > pair[1]:
                    raise ParamsError(f"{source}: {key} is {clip(value)}; expected [low, high] with low <= high")
                kw[f.name] = pair
            else:
                integer = isinstance(f.default, int)
                kw[f.name] = number(value, key, integer=integer, low=low, high=high, low_open=low_open, source=source)
        return cls(**kw)


#: Field -> (low, high, low excluded) of :class:`SimConfig` values (pairs: each element).
_RANGES: dict[str, tuple[float, float, bool]] = {
    "arrival_rate": (0.0, 100.0, True),
    "warmup_s": (0.0, 3600.0, False),
    "lookahead": (0.0, 1000.0, True),
    "merge_zone": (0.0, 1000.0, False),
    "accept_gap": (0.0, 60.0, False),
    "max_lateral_accel": (0.0, 20.0, True),
    "comfortable_decel": (0.0, 20.0, True),
    "max_decel": (0.0, 20.0, True),
    "max_accel": (0.0, 20.0, True),
    "time_headway": (0.0, 10.0, True),
    "min_gap": (0.0, 50.0, True),
    "desired_speed_factor": (0.0, 2.0, False),
    "length": (0.0, 30.0, True),
    "width": (0.0, 6.0, True),
    "lateral_amplitude": (0.0, 5.0, False),
    "stop_dwell": (0.0, 60.0, False),
    "max_vehicles": (1, 100_000, False),
    "hard_zone": (0.0, 100.0, False),
    "max_worlds": (1, 4096, False),
    "windows_per_world": (1, 100_000, False),
}


def split_rng(seed: int, scenario: str, split: str) -> np.random.Generator:
    """The generator of one (seed, scenario, split); stable across processes and platforms."""
    return np.random.default_rng([int(seed), zlib.crc32(scenario.encode()), zlib.crc32(split.encode())])


def route_tables(network: RoadNetwork, cfg: SimConfig) -> _Tables:
    """The flat route, shared-run and conflict-zone tables of ``network`` (built once per network
    and config; :class:`TrafficSim` takes them ready-made so train and val share them)."""
    return _Tables(network.routes, network.yields, network.conflicts, network.ring, cfg)


class _Tables:
    """Routes as flat arrays for vectorised lookups."""

    def __init__(
        self,
        routes: list[Route],
        yields: frozenset[tuple[int, int]],
        conflicts: frozenset[tuple[int, int]],
        ring: frozenset[int],
        cfg: SimConfig,
    ) -> None:
        n = [len(r.xy) for r in routes]
        self.offset = np.concatenate([[0], np.cumsum(n)[:-1]]).astype(np.int64)
        self.npts = np.array(n, dtype=np.int64)
        self.length = np.array([r.length for r in routes])
        self.x = np.concatenate([r.xy[:, 0] for r in routes])
        self.y = np.concatenate([r.xy[:, 1] for r in routes])
        self.heading = np.concatenate([r.heading for r in routes])
        self.curv = np.concatenate([r.curvature for r in routes])
        #: curvature of the driving line as sampled (1/m, unsmoothed): the offset path's velocity
        self.line_curv = np.concatenate([np.gradient(r.heading) / DS if len(r.heading) > 1 else np.zeros(len(r.heading)) for r in routes])
        self.cut = np.concatenate([r.cut for r in routes])
        self.cut_slope = np.concatenate([np.gradient(r.cut) / DS if len(r.cut) > 1 else np.zeros(len(r.cut)) for r in routes])
        self.env = np.concatenate([speed_cap(r, cfg.max_lateral_accel, cfg.comfortable_decel) for r in routes])
        self.limit = np.concatenate([r.speed_limit for r in routes])
        nstop = max([len(r.stop_s) for r in routes] + [1])
        self.stops = np.full((len(routes), nstop + 1), np.inf)
        for i, r in enumerate(routes):
            self.stops[i, : len(r.stop_s)] = r.stop_s
        pair = _pair_tables(routes, yields)
        self.spawn_lo, self.spawn_hi = _spawn_tables(routes)
        zone, self.cluster_start, self.cluster_end, self.cluster_ring = _conflict_tables(
            routes, pair, yields, conflicts, ring, cfg.merge_zone
        )
        # Per zone z: [R, R] arrays (see _conflict_tables), and the route pairs with any zone.
        self.zone = [{name: np.ascontiguousarray(arr[:, :, z]) for name, arr in zone.items()} for z in range(zone["a0"].shape[2])]
        self.has_zone = np.isfinite(zone["a0"]).any(axis=2)
        #: [R, R] first cluster entry (m) on route b (column) of its zones with route a (row)
        self.zone_first_b = zone["eb"].min(axis=2)
        # Per run k: [K] lists of [R, R] arrays (contiguous, for cheap gathers).
        self.off, self.b0, self.b1, self.prio = (
            [np.ascontiguousarray(pair[name][:, :, k]) for k in range(pair["b0"].shape[2])]
            for name in ("off", "b0", "b1", "prio")
        )
        # Per route pair, over its runs: bounds used to discard pairs that cannot interact.
        valid = np.isfinite(pair["b0"])
        self.has_run = valid.any(axis=2)  # [R, R]: the routes share lanelets
        self.b0_min = pair["b0"].min(axis=2)
        self.b0_max = np.where(valid, pair["b0"], -np.inf).max(axis=2)
        self.b1_max = pair["b1"].max(axis=2)
        self.off_min = np.where(valid, pair["off"], np.inf).min(axis=2)
        self.off_max = np.where(valid, pair["off"], -np.inf).max(axis=2)
        self.yields_any = (valid & (pair["prio"] < 0)).any(axis=2)

    def index(self, route: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat sample index (left neighbour) and interpolation weight of positions ``s`` (m)."""
        f = np.clip(s, 0.0, None) / DS
        i = np.minimum(f.astype(np.int64), self.npts[route] - 2)
        return self.offset[route] + i, np.clip(f - i, 0.0, 1.0)

    def lerp(self, arr: np.ndarray, idx: np.ndarray, w: np.ndarray) -> np.ndarray:
        return arr[idx] * (1.0 - w) + arr[idx + 1] * w


def _pair_tables(routes: list[Route], yields: frozenset[tuple[int, int]]) -> dict[str, np.ndarray]:
    """Shared runs of every route pair, as [R, R, K] arrays (padded with b0 = +inf).

    For follower route a and other route b, run k covers positions ``b0 .. b1`` (m) on b (the
    shared lanelets) and maps a position ``s_b`` to ``s_b + off`` on a. ``prio`` is +1 where a
    reaches the run from a right-of-way lanelet and b from a yielding one (a ignores b's vehicles
    not yet on the run), -1 in the opposite case (a yields to b's vehicles about to enter the run),
    0 where the map says nothing (vehicles are ordered by their distance to the run).
    """
    ranges = [sorted(r.lanelet_ranges, key=lambda x: (x[1], x[2])) for r in routes]
    by_id = [{lid: (a, b) for lid, a, b in rr} for rr in ranges]

    approach: dict[tuple[int, float], set[int]] = {}

    def before(ia: int, s0: float) -> set[int]:
        """Lanelets of route ia that end where position s0 begins (its approach)."""
        key = (ia, s0)
        if key not in approach:
            approach[key] = {lid for lid, a, b in ranges[ia] if abs(b - s0) < 1.0 and a < s0 - 1e-6}
        return approach[key]

    runs: dict[tuple[int, int], list[list[float]]] = {}
    keys = [set(rb) for rb in by_id]
    for ia, ra in enumerate(by_id):
        for ib, rb in enumerate(by_id):
            common = keys[ia] & keys[ib]
            if not common:
                runs[ia, ib] = []
                continue
            shared = sorted((ra[lid][0], ra[lid][1], rb[lid][0], rb[lid][1]) for lid in common)
            out: list[list[float]] = []
            for a0, a1, b0, b1 in shared:
                off = a0 - b0
                if out and abs(out[-1][0] - off) < 1.0 and b0 <= out[-1][2] + 1.0:
                    out[-1][2] = max(out[-1][2], b1)
                else:
                    out.append([off, b0, b1, a0])
            for run in out:
                prio = 0.0
                if yields:
                    pa, pb = before(ia, run[3]), before(ib, run[1])
                    a_yields = any((x, y) in yields for x in pa for y in pb)
                    b_yields = any((y, x) in yields for x in pa for y in pb)
                    prio = float(b_yields and not a_yields) - float(a_yields and not b_yields)
                run.append(prio)
            runs[ia, ib] = out
    # Routes that share no lanelet but whose driving lines converge (overlapping lanelets of an
    # intersection, e.g. a turn ending alongside a straight lane): the converged stretch counts
    # as a shared run without priority.
    trees = [cKDTree(r.xy) for r in routes]
    for ia, ra_ in enumerate(routes):
        for ib, rb_ in enumerate(routes):
            if ia != ib:  # after a diverge, b's vehicles stay relevant while the lines are close
                for run in runs[ia, ib]:
                    j1 = int(np.ceil(run[2] / DS))
                    if j1 < len(rb_.xy) - 1:
                        d, _ = trees[ia].query(rb_.xy[j1:], distance_upper_bound=CONVERGE_DIST)
                        far = ~np.isfinite(d)
                        run[2] = max(run[2], (j1 + (int(np.argmax(far)) if far.any() else len(d))) * DS)
            if ia == ib or runs[ia, ib]:
                continue
            d, jb = trees[ib].query(ra_.xy, distance_upper_bound=CONVERGE_DIST)
            close = np.isfinite(d)
            if not close.any():
                continue
            jb = np.where(close, jb, 0)
            dpsi = np.abs(np.angle(np.exp(1j * (ra_.heading - rb_.heading[jb]))))
            close &= dpsi < np.pi / 4
            if not close.any():
                continue
            i0 = int(np.argmax(close))
            i1 = i0 + int(np.argmin(close[i0:])) if not close[i0:].all() else len(close)
            sa0, sb0, sb1 = i0 * DS, jb[i0] * DS, jb[i1 - 1] * DS
            runs[ia, ib] = [[sa0 - sb0, sb0, max(sb1, sb0 + DS), sa0, 0.0]]
    k = max([len(v) for v in runs.values()] + [1])
    nr = len(routes)
    tab = {
        "off": np.zeros((nr, nr, k)),
        "b0": np.full((nr, nr, k), np.inf),
        "b1": np.full((nr, nr, k), -np.inf),
        "prio": np.zeros((nr, nr, k)),
    }
    for (ia, ib), lst in runs.items():
        for j, (o, lo, hi, _, prio) in enumerate(lst):
            tab["off"][ia, ib, j], tab["b0"][ia, ib, j], tab["b1"][ia, ib, j] = o, lo, hi
            tab["prio"][ia, ib, j] = prio
    return tab


def _spawn_tables(routes: list[Route]) -> tuple[np.ndarray, np.ndarray]:
    """[R, R] arc-length ranges (m) on route b (column) whose driving line passes within
    :data:`SPAWN_REACH` of route a's (row) start point (+inf, -inf where none; none for a = b,
    whose vehicles the arrival's gap check handles)."""
    nr = len(routes)
    lo, hi = np.full((nr, nr), np.inf), np.full((nr, nr), -np.inf)
    starts = np.array([r.xy[0] for r in routes])
    for ib, rb in enumerate(routes):
        for ia, near in enumerate(cKDTree(rb.xy).query_ball_point(starts, SPAWN_REACH)):
            if near and ia != ib:
                lo[ia, ib], hi[ia, ib] = min(near) * DS, max(near) * DS
    return lo, hi


def _intervals(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs ``[i0, i1)`` of True in a 1-D bool array."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _lanelet_per_sample(route: Route) -> np.ndarray:
    """Lanelet id of every driving-line sample of ``route`` (the first range holding its arc length)."""
    s = np.arange(len(route.xy)) * DS
    out = np.full(len(s), route.lanelets[-1], dtype=np.int64)
    for lid, a, b in reversed(route.lanelet_ranges):
        out[(s >= a - 1e-6) & (s <= b + 1e-6)] = lid
    return out


def _conflict_tables(
    routes: list[Route],
    pair: dict[str, np.ndarray],
    yields: frozenset[tuple[int, int]],
    conflicts: frozenset[tuple[int, int]],
    ring: frozenset[int],
    merge_zone: float,
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Conflict zones of every route pair, as [R, R, Z] arrays (padded with a0 = +inf).

    A zone of follower route a and other route b is a stretch where the two driving lines come
    within :data:`CONFLICT_DIST` (plus both lines' curve-cutting offsets there) of each other on lanelets that the routing graph reports as
    conflicting (``conflicts``: crossing or merging inside an intersection or roundabout), where both are
    not inside the same shared run, nor ``merge_zone`` m before one that begins on a roundabout ring
    (entries into the circulating stream are followed, not negotiated; other merges are negotiated). ``a0 .. a1`` and ``b0 .. b1`` are the zone on a and on b (m); ``ea`` / ``eb``
    the entry of the zone's cluster on a / b (zones closer than :data:`CONFLICT_CLUSTER_GAP` are
    entered as one, so a vehicle never stops between them); ``prio`` is -1 where the map makes a
    yield to b (``right_of_way``: a route through a yield lanelet of a right-of-way lanelet of b),
    +1 in the opposite case; without such elements, a route on a roundabout ring (``ring``) at the
    zone has priority over one that is not; 0 otherwise (first to arrive).
    """
    nr = len(routes)
    trees = [cKDTree(r.xy) for r in routes]
    lanelets = [set(r.lanelets) for r in routes]
    sample_ll = [_lanelet_per_sample(r) for r in routes]
    conflict_arr = np.array(sorted(conflicts), dtype=np.int64).reshape(-1, 2)
    conflict_keys = np.unique(conflict_arr[:, 0] * (1 << 32) + conflict_arr[:, 1])

    def conflicting(la: np.ndarray, lb: np.ndarray) -> np.ndarray:
        """Element-wise: lanelets ``la[k]`` and ``lb[k]`` conflict in the routing graph."""
        return np.isin(la * (1 << 32) + lb, conflict_keys)

    def excluded(ia: int, ib: int, jb: np.ndarray) -> np.ndarray:
        """Samples of route ia on a lanelet that route ib also drives, or (with their nearest sample
        ``jb`` on route ib) both within ``merge_zone`` m before a shared run that begins on a
        roundabout ring (an entry into the circulating stream: followed, not negotiated)."""
        sa = np.arange(len(routes[ia].xy)) * DS
        sb = jb * DS
        out = sample_ll[ia] == sample_ll[ib][jb]
        for k in range(pair["b0"].shape[2]):
            b0 = pair["b0"][ia, ib, k]
            if np.isfinite(b0):
                b1, off = pair["b1"][ia, ib, k], pair["off"][ia, ib, k]
                # The same place of a shared run (not a crossing with a later part of the other route).
                out |= (sb >= b0 - SHARED_TOL) & (sb <= b1 + SHARED_TOL) & (np.abs(sa - (sb + off)) < SHARED_TOL)
                a0 = b0 + off
                first = int(sample_ll[ib][min(int(round(b0 / DS)), len(sample_ll[ib]) - 1)])
                if first in ring:
                    out |= (sa >= a0 - merge_zone) & (sa <= a0) & (sb >= b0 - merge_zone) & (sb <= b0)
        return out

    # Only pairs with a conflicting lanelet pair can have a zone.
    conflict_of: dict[int, set[int]] = {}
    for x, y in conflicts:
        conflict_of.setdefault(x, set()).add(y)
    reach_set = [set().union(*(conflict_of.get(lid, set()) for lid in lanelets[ia])) for ia in range(nr)]
    zones: dict[tuple[int, int], list[list[float]]] = {}
    for ia in range(nr):
        for ib in range(ia + 1, nr):
            if reach_set[ia].isdisjoint(lanelets[ib]):
                continue
            reach = CONFLICT_DIST + 2.0 * CUT_MAX
            d, jb = trees[ib].query(routes[ia].xy, distance_upper_bound=reach)
            jb = np.minimum(jb, len(routes[ib].xy) - 1)
            close_a = d < CONFLICT_DIST + np.abs(routes[ia].cut) + np.abs(routes[ib].cut[jb])
            close_a &= ~excluded(ia, ib, jb) & conflicting(sample_ll[ia], sample_ll[ib][jb])
            if not close_a.any():
                continue
            d2, ja = trees[ia].query(routes[ib].xy, distance_upper_bound=reach)
            ja = np.minimum(ja, len(routes[ia].xy) - 1)
            close_b = d2 < CONFLICT_DIST + np.abs(routes[ib].cut) + np.abs(routes[ia].cut[ja])
            close_b &= ~excluded(ib, ia, ja) & conflicting(sample_ll[ib], sample_ll[ia][ja])
            iv_b = _intervals(close_b)
            a_yields = any((x, y) in yields for x in lanelets[ia] for y in lanelets[ib])
            b_yields = any((y, x) in yields for x in lanelets[ia] for y in lanelets[ib])
            map_prio = float(b_yields and not a_yields) - float(a_yields and not b_yields)
            for i0, i1 in _intervals(close_a):
                i = i0 + int(np.argmin(d[i0:i1]))
                j = int(jb[i])
                prio = map_prio
                if prio == 0:
                    prio = float(int(sample_ll[ia][i]) in ring) - float(int(sample_ll[ib][j]) in ring)
                match = [(j0, j1) for j0, j1 in iv_b if j0 <= j < j1]
                if not match:
                    continue
                j0, j1 = match[0]
                a0, a1, b0, b1 = i0 * DS, (i1 - 1) * DS, j0 * DS, (j1 - 1) * DS
                zones.setdefault((ia, ib), []).append([a0, a1, b0, b1, prio])
                zones.setdefault((ib, ia), []).append([b0, b1, a0, a1, -prio])
    # Clusters per route over all its zones: [start, end] (m), and each zone's cluster entry.
    entry: dict[tuple[int, float], float] = {}
    clusters: list[list[list[float]]] = []
    for ia in range(nr):
        iv = sorted({(z[0], z[1]) for (x, _), lst in zones.items() if x == ia for z in lst})
        mine: list[list[float]] = []
        for a0, a1 in iv:
            if not mine or a0 > mine[-1][1] + CONFLICT_CLUSTER_GAP:
                mine.append([a0, a1])
            mine[-1][1] = max(mine[-1][1], a1)
            entry[ia, a0] = mine[-1][0]
        clusters.append(mine)
    nc = max([len(c) for c in clusters] + [1])
    cluster_start, cluster_end = np.full((nr, nc), np.inf), np.full((nr, nc), np.inf)
    cluster_ring = np.zeros((nr, nc), dtype=bool)  # the cluster begins on a roundabout ring (no box rule)
    for ia, mine in enumerate(clusters):
        for c, (a0, a1) in enumerate(mine):
            cluster_start[ia, c], cluster_end[ia, c] = a0, a1
            cluster_ring[ia, c] = int(sample_ll[ia][min(int(round(a0 / DS)), len(sample_ll[ia]) - 1)]) in ring
    k = max([len(v) for v in zones.values()] + [1])
    tab = {name: np.full((nr, nr, k), np.inf) for name in ("a0", "a1", "b0", "b1", "ea", "eb")}
    tab["prio"] = np.zeros((nr, nr, k))
    for (ia, ib), lst in zones.items():
        for z, (a0, a1, b0, b1, prio) in enumerate(lst):
            tab["a0"][ia, ib, z], tab["a1"][ia, ib, z], tab["b0"][ia, ib, z], tab["b1"][ia, ib, z] = a0, a1, b0, b1
            tab["ea"][ia, ib, z], tab["eb"][ia, ib, z], tab["prio"][ia, ib, z] = entry[ia, a0], entry[ib, b0], prio
    return tab, cluster_start, cluster_end, cluster_ring


class _Group:
    """A set of vehicles (or would-be vehicles) for the pairwise interaction: world index (sorted
    ascending for candidate sets), position s (m), route, length (m), speed (m/s), yielding-wait flag."""

    __slots__ = ("w", "s", "r", "L", "v", "wait", "zone_stop")

    def __init__(self, w, s, r, L, v, wait=None, zone_stop=None) -> None:
        self.w, self.s, self.r, self.L, self.v = w, s, r, L, v
        self.wait = np.zeros(len(s), dtype=bool) if wait is None else wait
        #: where on its route (m) a vehicle waiting before a conflict cluster stops (+inf: not waiting)
        self.zone_stop = np.full(len(s), np.inf) if zone_stop is None else zone_stop


def _same_world_pairs(fw: np.ndarray, cw: np.ndarray, n_worlds: int) -> tuple[np.ndarray, np.ndarray]:
    """All (follower, candidate) index pairs in the same world; ``cw`` sorted ascending.

    Pairs come out sorted by follower, then candidate (candidate order = slot order)."""
    ws = np.arange(n_worlds)
    start = np.searchsorted(cw, ws, "left")
    cnt = (np.searchsorted(cw, ws, "right") - start)[fw]
    ii = np.repeat(np.arange(len(fw)), cnt)
    jj = np.arange(len(ii)) + np.repeat(start[fw] - (np.cumsum(cnt) - cnt), cnt)
    return ii, jj


class TrafficSim:
    """Continuous simulation of ``n_worlds`` independent replicas ("worlds") of one road network.

    All worlds share one set of flat slot arrays (slot = world * capacity + k, ``capacity =
    cfg.max_vehicles``), so the per-step numpy overhead is paid once for all of them; vehicles
    only ever interact with vehicles of their own world. The step has no Python loop over
    vehicles or worlds.
    """

    def __init__(
        self,
        network: RoadNetwork,
        cfg: SimConfig,
        rng: np.random.Generator,
        n_worlds: int = 1,
        tables: _Tables | None = None,
    ) -> None:
        if not network.routes:
            raise ValueError("road network has no routes")
        if n_worlds < 1:
            raise ValueError(f"n_worlds must be >= 1, got {n_worlds}")
        self.cfg, self.rng = cfg, rng
        self.routes = network.routes
        self.tab = tables if tables is not None else route_tables(network, cfg)
        entries = sorted({r.entry for r in network.routes})
        per_entry = [[i for i, r in enumerate(network.routes) if r.entry == e] for e in entries]
        self.entry_nroutes = np.array([len(p) for p in per_entry], dtype=np.int64)
        self.entry_routes = np.zeros((len(entries), int(self.entry_nroutes.max())), dtype=np.int64)
        for e, p in enumerate(per_entry):
            self.entry_routes[e, : len(p)] = p
        self.n_worlds, self.cap = int(n_worlds), int(cfg.max_vehicles)
        self.time = 0.0
        self.next_arrival = rng.exponential(1.0 / cfg.arrival_rate, (self.n_worlds, len(entries)))
        self.pending_route = np.full((self.n_worlds, len(entries)), -1, dtype=np.int64)
        c = self.n_worlds * self.cap
        self.active = np.zeros(c, dtype=bool)
        self.waiting = np.zeros(c, dtype=bool)  # yielding (waiting for a priority vehicle) in the last step
        # Waiting before a conflict cluster in the last step: where on its route (m) it stops, else +inf.
        self.zone_stop = np.full(c, np.inf)
        self.vid = np.zeros(c, dtype=np.int64)
        self.route = np.zeros(c, dtype=np.int64)
        self.s = np.zeros(c)
        self.v = np.zeros(c)
        self.next_stop = np.zeros(c, dtype=np.int64)
        self.stop_timer = np.zeros(c)
        # Conflict negotiation: next cluster (index on the route, -1 none) and the latched arrival
        # time there (s, +inf until latched).
        self.arrive_c = np.full(c, -1, dtype=np.int64)
        self.arrive_t = np.full(c, np.inf)
        # Per-vehicle constants: desired speed factor, IDM a, T, s0, size, lateral sinusoids.
        self.v0f, self.a, self.T, self.s0 = (np.ones(c) for _ in range(4))
        self.length, self.width = np.ones(c), np.ones(c)
        self.lat_amp = np.zeros((c, 2))
        self.cut_share = np.zeros(c)  # share (0..1) of the route's curve-cutting offset the driver takes
        self.lat_k = np.ones((c, 2))
        self.lat_ph = np.zeros((c, 2))
        self.n_spawned = 0  # vehicle ids are unique over all worlds, increasing with spawn time

    def _active_group(self) -> tuple[np.ndarray, _Group]:
        idx = np.flatnonzero(self.active)
        return idx, _Group(idx // self.cap, self.s[idx], self.route[idx], self.length[idx], self.v[idx], self.waiting[idx], self.zone_stop[idx])

    # ---------------------------------------------------------------- interaction
    def _interact(self, f: _Group, c: _Group) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Leader of each follower in ``f`` among the candidates ``c`` (same world only).

        Returns, per follower: the bumper gap (m, +inf if none) and speed (m/s) of the effective
        leader (a yield wait counts as a standing leader), the smallest bumper gap to a leader that
        is already on the shared lanelets (m, +inf if none; the hard no-overlap limit), and whether
        the follower is yielding. A follower never leads itself (strictly ahead).
        """
        t, cfg = self.tab, self.cfg
        n = len(f.s)
        gap, v_l, hard, wait = np.full(n, np.inf), np.zeros(n), np.full(n, np.inf), np.full(n, np.inf)
        if n and len(c.s):
            ii, jj = _same_world_pairs(f.w, c.w, self.n_worlds)
            ra, rb = f.r[ii], c.r[jj]
            sj, si, hj = c.s[jj], f.s[ii], 0.5 * c.L[jj]
            # Cheap bounds over the pair's runs first: most pairs cannot interact.
            b0_min = t.b0_min[ra, rb]
            lead = (sj + t.off_max[ra, rb] - si > 1e-6) & (sj + t.off_min[ra, rb] - si < cfg.lookahead)
            lead &= (sj - hj <= t.b1_max[ra, rb]) & (sj >= b0_min - cfg.merge_zone)
            yld = t.yields_any[ra, rb] & (sj - hj < t.b0_max[ra, rb] + 1.0) & (b0_min - sj < cfg.lookahead)
            keep = np.flatnonzero(lead | yld)
            ii, jj, ra, rb, sj, si, hj = ii[keep], jj[keep], ra[keep], rb[keep], sj[keep], si[keep], hj[keep]
            vj, vi, hi, wj = c.v[jj], f.v[ii], 0.5 * f.L[ii], c.wait[jj]
            d_all, d_hard, d_wait = (np.full(len(ii), np.inf) for _ in range(3))
            zfb = t.zone_first_b[ra, rb]
            c_stop = c.zone_stop[jj]
            for off_k, b0_k, b1_k, prio_k in zip(t.off, t.b0, t.b1, t.prio):
                off, b0, b1, prio = off_k[ra, rb], b0_k[ra, rb], b1_k[ra, rb], prio_k[ra, rb]
                ahead = sj + off - si
                a0 = b0 + off
                on_run = sj >= b0
                # Virtual leaders: a vehicle about to reach the shared run is projected onto the
                # follower's route by its distance to the run while both are within merge_zone of
                # it. A priority follower ignores a yielding vehicle only while that one waits.
                near = (sj >= b0 - cfg.merge_zone) & ((prio <= 0) | (~wj & ((vj >= 1.0) | (sj + hj >= b0 - cfg.hard_zone))))
                near &= ~(c_stop <= b0) & (si >= a0 - cfg.merge_zone)
                # Where a conflict zone precedes the run, the zone's grant orders the two vehicles:
                # one not yet at that zone's cluster is not a virtual leader.
                near &= ~((zfb <= b0 + 1.0) & (sj + hj < zfb - CONFLICT_MARGIN))
                ok = (sj - hj <= b1) & (ahead > 1e-6) & (ahead < cfg.lookahead)
                d_all = np.minimum(d_all, np.where(ok & (on_run | near), ahead, np.inf))
                # The hard limit: leaders on the run, and virtual ones once the follower is at the run.
                real = on_run | (near & (si + hi >= a0 - cfg.hard_zone))
                d_hard = np.minimum(d_hard, np.where(ok & real, ahead - hi - hj, np.inf))
                # Yielding: wait before the run while a priority vehicle will reach it within
                # accept_gap or is entering it; one that can no longer stop before the run with
                # max_decel goes on.
                eta = (b0 - sj) / np.maximum(vj, 1.0)
                wait_gap = a0 - si - hi - 1.0
                conflict = (prio < 0) & (si + hi < a0 + 0.5) & (sj - hj < b0 + 1.0) & (eta < cfg.accept_gap)
                conflict &= (b0 - sj < cfg.lookahead) & (wait_gap >= vi**2 / (2.0 * cfg.max_decel))
                d_wait = np.minimum(d_wait, np.where(conflict, wait_gap, np.inf))
            if f is c:
                # Mutual leaders (two vehicles side by side, each projected just ahead of the other
                # through different runs): only the one behind in the map follows, judged by the
                # offset between the two along the sum of their headings (antisymmetric; ties: the
                # larger slot index follows).
                key, rev = ii * n + jj, jj * n + ii
                pos = np.minimum(np.searchsorted(key, rev), len(key) - 1)
                mutual = np.flatnonzero((key[pos] == rev) & np.isfinite(d_all) & np.isfinite(d_all[pos]))
                if len(mutual):
                    mi, mj = ii[mutual], jj[mutual]
                    pi, wi = t.index(f.r[mi], f.s[mi])
                    pj, wj_ = t.index(c.r[mj], c.s[mj])
                    dx = t.lerp(t.x, pj, wj_) - t.lerp(t.x, pi, wi)
                    dy = t.lerp(t.y, pj, wj_) - t.lerp(t.y, pi, wi)
                    hi_, hj_ = t.lerp(t.heading, pi, wi), t.lerp(t.heading, pj, wj_)
                    ahead_map = dx * (np.cos(hi_) + np.cos(hj_)) + dy * (np.sin(hi_) + np.sin(hj_))
                    drop = mutual[(ahead_map < 0) | ((ahead_map == 0) & (mi < mj))]
                    d_all[drop], d_hard[drop] = np.inf, np.inf
            best = np.full(n, np.inf)
            np.minimum.at(best, ii, d_all)
            np.minimum.at(hard, ii, d_hard)
            np.minimum.at(wait, ii, d_wait)
            # The leader: the first candidate (slot order) at the smallest distance.
            sel = np.flatnonzero(np.isfinite(d_all) & (d_all == best[ii]))
            sel = sel[np.concatenate([[True], ii[sel][1:] != ii[sel][:-1]])] if len(sel) else sel
            fi, cj = ii[sel], jj[sel]
            gap[fi] = best[fi] - 0.5 * (f.L[fi] + c.L[cj])
            v_l[fi] = c.v[cj]
        use_wait = wait < gap
        return np.where(use_wait, np.maximum(wait, 0.0), gap), np.where(use_wait, 0.0, v_l), hard, use_wait

    def _latch_arrivals(self, idx: np.ndarray) -> None:
        """Update each active vehicle's next conflict cluster and its latched arrival time there.

        The next cluster is the first one on the route whose stop point (``CONFLICT_MARGIN`` m
        before its entry) is still ahead of the vehicle's front bumper. Once the front is within
        :data:`APPROACH_DIST` of it, the vehicle's arrival time is fixed at ``now + distance /
        max(v, CONFLICT_MIN_SPEED)`` (s) and kept until the vehicle passes the stop point: the
        first-to-arrive order at a cluster never changes afterwards.
        """
        t = self.tab
        r, s, v, L = self.route[idx], self.s[idx], self.v[idx], self.length[idx]
        start = t.cluster_start[r]
        ahead = np.isfinite(start) & (start - CONFLICT_MARGIN > (s + 0.5 * L)[:, None])
        c = np.where(ahead.any(axis=1), np.argmax(ahead, axis=1), -1)
        changed = c != self.arrive_c[idx]
        self.arrive_c[idx] = c
        self.arrive_t[idx] = np.where(changed, np.inf, self.arrive_t[idx])
        dist = np.where(c >= 0, start[np.arange(len(c)), np.maximum(c, 0)], np.inf) - CONFLICT_MARGIN - (s + 0.5 * L)
        latch = ~np.isfinite(self.arrive_t[idx]) & (dist < APPROACH_DIST)
        eta = self.time + np.maximum(dist, 0.0) / np.maximum(v, CONFLICT_MIN_SPEED)
        self.arrive_t[idx] = np.where(latch, eta, self.arrive_t[idx])

    def _conflict_wait(self, idx: np.ndarray, g: _Group, gap: np.ndarray, v_l: np.ndarray) -> np.ndarray:
        """Distance (m) from each active vehicle's front bumper to the stop point of its next
        conflict cluster where it must wait (+inf where it may go on); ``gap`` and ``v_l`` are the
        bumper gap (m) and speed (m/s) of its leader.

        The rule is a grant, recomputed every step:

        * a vehicle **holds** every zone of a cluster from the cluster's stop point (its front
          ``CONFLICT_MARGIN`` m before the entry) until its rear clears the zone (plus
          ``CONFLICT_MARGIN``), and from the moment it can no longer stop before the cluster
          braking at :data:`COMMIT_DECEL`; holders never wait (they clear the zone);
        * a **claimant** (stop point within ``APPROACH_DIST``, not holding) may enter its next
          cluster only if (1) no other vehicle holds one of the cluster's zones, (2) its exit has
          room (its leader is faster than :data:`BOX_LEADER_SPEED` or leaves room for the car
          beyond the cluster), (3) at zones where the map gives the other route the right of way
          (``right_of_way`` elements, else the roundabout ring), no priority vehicle that is ready
          to go (not queued behind a slow leader) would reach the zone within ``accept_gap`` s, and
          (4) no claimant of a conflicting zone that precedes it is granted. Precedence among
          claimants is first to arrive (latched by :meth:`_latch_arrivals`), ties to the smaller
          vehicle id: a strict total order, so the greedy grant in that order is well defined and
          the first claimant of every conflict group whose exit has room always goes;
        * a claimant that is not granted holds nothing: it neither blocks others nor keeps a place.

        A queued car (exit blocked) waits before the cluster, never inside it, so queues never
        reach into an intersection and cannot close a cycle through it.
        """
        t, cfg = self.tab, self.cfg
        n = len(g.s)
        wait = np.full(n, np.inf)
        if not n or not t.zone:
            return wait
        c = self.arrive_c[idx]
        has = c >= 0
        front, rear = g.s + 0.5 * g.L, g.s - 0.5 * g.L
        entry = np.where(has, t.cluster_start[g.r, np.maximum(c, 0)], np.inf)
        exit_ = np.where(has, t.cluster_end[g.r, np.maximum(c, 0)], 0.0)
        to_stop = entry - CONFLICT_MARGIN - front
        committed = has & (to_stop < g.v**2 / (2.0 * COMMIT_DECEL))
        claimant = has & ~committed & (to_stop < APPROACH_DIST)
        queued = (gap < self.s0[idx] + QUEUE_GAP) & (v_l < BOX_LEADER_SPEED)
        room = np.where(has, gap - (exit_ + CONFLICT_MARGIN - front) - g.L - 1.0, np.inf)
        ring = has & t.cluster_ring[g.r, np.maximum(c, 0)]
        box_ok = ring | (v_l >= BOX_LEADER_SPEED) | (room >= 0.0)
        ii, jj = _same_world_pairs(g.w, g.w, self.n_worlds)
        keep = np.flatnonzero(t.has_zone[g.r[ii], g.r[jj]] & (ii != jj) & claimant[ii])
        ii, jj = ii[keep], jj[keep]
        ra, rb = g.r[ii], g.r[jj]
        entry_i, entry_j = entry[ii], entry[jj]
        fj, rj, vj = front[jj], rear[jj], g.v[jj]
        blocked = np.zeros(len(ii), dtype=bool)  # by a holder or a priority vehicle
        contend = np.zeros(len(ii), dtype=bool)  # both claim conflicting zones of their next clusters
        for z in t.zone:
            ea = z["ea"][ra, rb]
            mine = np.isfinite(ea) & (ea == entry_i)
            if not mine.any():
                continue
            b0, b1, eb, prio = z["b0"][ra, rb], z["b1"][ra, rb], z["eb"][ra, rb], z["prio"][ra, rb]
            holds = mine & (((fj >= eb - CONFLICT_MARGIN) & (rj <= b1 + CONFLICT_MARGIN)) | (committed[jj] & (eb == entry_j)))
            eta_j = (b0 - fj) / np.maximum(vj, CONFLICT_MIN_SPEED)
            priority = mine & (prio < 0) & (fj < b0) & (eta_j < cfg.accept_gap) & ~queued[jj]
            blocked |= holds | priority
            contend |= mine & (prio == 0) & claimant[jj] & (eb == entry_j)
        free = claimant & box_ok
        np.logical_and.at(free, ii, ~blocked)
        # Greedy grant in precedence order, in parallel rounds: a free claimant is granted once every
        # contender that precedes it is decided and none of those is granted.
        sel = np.flatnonzero(contend & free[jj])
        ci, cj = ii[sel], jj[sel]
        ti, tj = self.arrive_t[idx[ci]], self.arrive_t[idx[cj]]
        first = (tj < ti) | ((tj == ti) & (self.vid[idx[cj]] < self.vid[idx[ci]]))
        ci, cj = ci[first], cj[first]
        undecided, granted = free.copy(), np.zeros(n, dtype=bool)
        while undecided.any():
            lost = np.zeros(n, dtype=bool)
            np.logical_or.at(lost, ci, granted[cj])
            pending = np.zeros(n, dtype=bool)
            np.logical_or.at(pending, ci, undecided[cj])
            win = undecided & ~lost & ~pending
            granted |= win
            undecided &= ~(win | lost)
        stop = claimant & ~granted
        wait[stop] = np.maximum(to_stop[stop], 0.0)
        return wait

    # ---------------------------------------------------------------- dynamics
    def step(self) -> None:
        """Advance all vehicles by ``DT``, remove those past their exit, admit arrivals."""
        cfg, t = self.cfg, self.tab
        idx, grp = self._active_group()
        if len(idx):
            r, s, v, L = grp.r, grp.s, grp.v, grp.L
            gap, v_l, hard_gap, waiting = self._interact(grp, grp)
            self._latch_arrivals(idx)
            zone_wait = self._conflict_wait(idx, grp, gap, v_l)
            yielding = zone_wait < gap
            gap, v_l = np.where(yielding, zone_wait, gap), np.where(yielding, 0.0, v_l)
            hard_gap = np.minimum(hard_gap, zone_wait + 0.3)
            stop_s = t.stops[r, self.next_stop[idx]]
            stop_gap = stop_s - (s + 0.5 * L)
            a, T, s0 = self.a[idx], self.T[idx], self.s0[idx]
            fi, fw = t.index(r, s)
            env = t.lerp(t.env, fi, fw)
            v0 = np.maximum(np.minimum(self.v0f[idx] * t.lerp(t.limit, fi, fw), env), 0.5)
            sqab = 2.0 * np.sqrt(a * cfg.comfortable_decel)
            inter = np.zeros_like(v)
            # The stop line is a standing obstacle approached to within STOP_LINE_GAP.
            for g, vl, gmin in ((gap, v_l, s0), (stop_gap, np.zeros_like(v), STOP_LINE_GAP)):
                star = gmin + np.maximum(v * T + v * (v - vl) / sqab, 0.0)
                inter = np.maximum(inter, np.where(np.isfinite(g), (star / np.maximum(g, 0.1)) ** 2, 0.0))
            acc = np.clip(a * (1.0 - (v / v0) ** 4 - inter), -cfg.max_decel, a)
            v_new = np.clip(v + acc * DT, 0.0, env)
            ds = 0.5 * (v + v_new) * DT
            # Hard limit (a safety net; rare): never closer than 0.3 m behind a vehicle already on
            # the shared lanelets, never past the stop line.
            hard = np.minimum(np.maximum(hard_gap - 0.3, 0.0), np.where(np.isfinite(stop_gap), np.maximum(stop_gap, 0.0), np.inf))
            clamp = ds > hard
            ds = np.where(clamp, hard, ds)
            v_new = np.where(clamp, np.clip(2.0 * ds / DT - v, 0.0, v_new), v_new)
            # All-way stops: standing still close to the line for stop_dwell releases it.
            at_line = np.isfinite(stop_gap) & (stop_gap < STOP_LINE_GAP + 1.0) & (v_new < 0.2)
            timer = np.where(at_line, self.stop_timer[idx] + DT, self.stop_timer[idx])
            done = timer >= cfg.stop_dwell
            self.next_stop[idx] += done
            self.stop_timer[idx] = np.where(done, 0.0, timer)
            self.s[idx] = s + ds
            self.v[idx] = v_new
            self.waiting[idx] = waiting
            self.zone_stop[idx] = np.where(yielding, s + 0.5 * L + zone_wait, np.inf)
            self.active[idx] = self.s[idx] < t.length[r]
            self.n_clamped = int(clamp.sum())
        self.time += DT
        self._arrivals()

    def _arrivals(self) -> None:
        """Admit due arrivals: at most one per world and step (the others stay due), vectorised."""
        cfg, rng, t = self.cfg, self.rng, self.tab
        due = self.next_arrival <= self.time
        if not due.any():
            return
        need = np.flatnonzero(due & (self.pending_route < 0))
        if len(need):
            e = need % due.shape[1]
            pick = rng.integers(0, self.entry_nroutes[e])
            self.pending_route.flat[need] = self.entry_routes[e, pick]
        wd = np.flatnonzero(due.any(axis=1))
        ed = due[wd].argmax(axis=1)
        route = self.pending_route[wd, ed]
        n = len(wd)
        length = rng.uniform(*cfg.length, n)
        mean, std = cfg.desired_speed_factor
        v0f = np.clip(rng.normal(mean, std, n), 0.5, 1.0)
        T, s0 = rng.uniform(*cfg.time_headway, n), rng.uniform(*cfg.min_gap, n)
        first = t.offset[route]
        v = np.minimum(v0f * t.limit[first], t.env[first])
        # A newcomer can still stop comfortably before its route's first conflict cluster.
        to_cluster = np.maximum(t.cluster_start[route, 0] - CONFLICT_MARGIN - 0.5 * length, 0.0)
        v = np.minimum(v, np.sqrt(2.0 * cfg.comfortable_decel * to_cluster))
        idx, act = self._active_group()
        # The newcomer as a follower: room for it at the start of its route (it may enter slower).
        new = _Group(wd, np.full(n, -0.01), route, length, v)
        gap, v_l, _, waiting = self._interact(new, act)
        short = gap < s0 + v * T
        v = np.where(short, np.minimum(np.minimum(v, v_l), np.sqrt(2.0 * cfg.comfortable_decel * np.maximum(gap - s0, 0.0))), v)
        ok = ~((gap < s0 + v * T) | (gap < s0))
        # The newcomer as a leader: it must not appear closer than s0 + v T ahead of anyone
        # (e.g. as a virtual leader projected onto a route it merges into).
        sub = np.flatnonzero(np.isin(act.w, wd))
        if len(sub):
            fol = idx[sub]
            g_back, _, _, _ = self._interact(
                _Group(act.w[sub], act.s[sub], act.r[sub], act.L[sub], act.v[sub]),
                _Group(wd, np.zeros(n), route, length, v, waiting),
            )
            bad = g_back < self.s0[fol] + self.v[fol] * self.T[fol]
            ok[np.isin(wd, fol[bad] // self.cap)] = False
        ok &= ~self._spawn_blocked(wd, route, length, v)
        blocks = self.active.reshape(self.n_worlds, self.cap)[wd]
        ok &= ~blocks.all(axis=1)
        slot = wd * self.cap + blocks.argmin(axis=1)
        self.next_arrival[wd[~ok], ed[~ok]] = self.time + SPAWN_RETRY_S  # blocked: try again later
        if not ok.any():
            return
        slot, m = slot[ok], int(ok.sum())
        self.pending_route[wd[ok], ed[ok]] = -1
        self.next_arrival[wd[ok], ed[ok]] = self.time + rng.exponential(1.0 / cfg.arrival_rate, m)
        self.active[slot], self.waiting[slot], self.zone_stop[slot] = True, waiting[ok], np.inf
        self.vid[slot] = self.n_spawned + np.arange(m)
        self.n_spawned += m
        self.route[slot], self.s[slot], self.v[slot] = route[ok], 0.0, v[ok]
        self.next_stop[slot], self.stop_timer[slot] = 0, 0.0
        self.arrive_c[slot], self.arrive_t[slot] = -1, np.inf
        self.v0f[slot], self.a[slot], self.T[slot], self.s0[slot] = v0f[ok], rng.uniform(*cfg.max_accel, m), T[ok], s0[ok]
        self.length[slot], self.width[slot] = length[ok], rng.uniform(*cfg.width, m)
        self.lat_amp[slot] = rng.uniform(0.3, 1.0, (m, 2)) * cfg.lateral_amplitude
        self.lat_k[slot] = 2.0 * np.pi / rng.uniform(40.0, 160.0, (m, 2))
        self.lat_ph[slot] = rng.uniform(0.0, 2.0 * np.pi, (m, 2))
        self.cut_share[slot] = rng.uniform(0.0, 1.0, m)

    def _spawn_blocked(self, wd: np.ndarray, route: np.ndarray, length: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Per newcomer (world ``wd``, route, length m, speed m/s): whether it must not appear yet.

        Blocked while a vehicle of another route of its world is within :data:`SPAWN_REACH` of the
        newcomer's start point (it passes the entry), or, when the newcomer would appear inside
        (or unable to stop before) its route's first conflict cluster, while a vehicle of a
        conflicting route is inside that zone's cluster or less than ``APPROACH_DIST`` before it.
        """
        t = self.tab
        idx, act = self._active_group()
        ii, jj = _same_world_pairs(wd, act.w, self.n_worlds)
        ra, rb, sj = route[ii], act.r[jj], act.s[jj]
        near = (sj >= t.spawn_lo[ra, rb]) & (sj <= t.spawn_hi[ra, rb])
        first = t.cluster_start[route, 0]
        inside = first - CONFLICT_MARGIN - 0.5 * length < v**2 / (2.0 * COMMIT_DECEL)
        fj, rj = sj + 0.5 * act.L[jj], sj - 0.5 * act.L[jj]
        for z in t.zone:
            ea, eb, b1 = z["ea"][ra, rb], z["eb"][ra, rb], z["b1"][ra, rb]
            near |= inside[ii] & (ea == first[ii]) & (fj >= eb - CONFLICT_MARGIN - APPROACH_DIST) & (rj <= b1 + CONFLICT_MARGIN)
        blocked = np.zeros(len(wd), dtype=bool)
        np.logical_or.at(blocked, ii, near)
        return blocked

    # ---------------------------------------------------------------- output
    def snapshot(self, idx: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Active vehicles now (or the slots ``idx``, ascending): world, id, x, y (m), vx, vy (m/s),
        psi (rad), length, width (m)."""
        t = self.tab
        idx = np.flatnonzero(self.active) if idx is None else idx
        r, s, v = self.route[idx], self.s[idx], self.v[idx]
        fi, fw = t.index(r, s)
        px, py = t.lerp(t.x, fi, fw), t.lerp(t.y, fi, fw)
        th, kappa = t.lerp(t.heading, fi, fw), t.lerp(t.line_curv, fi, fw)
        amp, k, ph = self.lat_amp[idx], self.lat_k[idx], self.lat_ph[idx]
        arg = k * s[:, None] + ph
        f = self.cut_share[idx]
        d = (amp * np.sin(arg)).sum(axis=1) + f * t.lerp(t.cut, fi, fw)
        dd = (amp * k * np.cos(arg)).sum(axis=1) + f * t.lerp(t.cut_slope, fi, fw)
        c, sn = np.cos(th), np.sin(th)
        # Direction of motion of the offset path p + d n: (1 - kappa d) t + d' n.
        ux = (1.0 - kappa * d) * c - dd * sn
        uy = (1.0 - kappa * d) * sn + dd * c
        return {
            "world": idx // self.cap,
            "vid": self.vid[idx],
            "x": px - d * sn,
            "y": py + d * c,
            "vx": v * ux,
            "vy": v * uy,
            "psi": np.arctan2(uy, ux),
            "length": self.length[idx],
            "width": self.width[idx],
        }


def _window_cases(frames: list[dict[str, np.ndarray]], n_worlds: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Rows of one 40-frame window of every world, sorted by (world, track, frame), with
    ``track`` renumbered 1.. per world in vehicle-id order, and the number of complete tracks
    per world ([n_worlds])."""
    cols = {k: np.concatenate([f[k] for f in frames]) for k in frames[0]}
    cols["frame"] = np.concatenate([np.full(len(f["vid"]), i + 1, dtype=np.int64) for i, f in enumerate(frames)])
    uniq, first, inv, counts = np.unique(cols["vid"], return_index=True, return_inverse=True, return_counts=True)
    uw = cols["world"][first]
    o = np.lexsort((uniq, uw))
    rank = np.empty(len(uniq), dtype=np.int64)
    rank[o] = np.arange(len(uniq)) - np.searchsorted(uw[o], uw[o], "left")
    cols["track"] = rank[inv] + 1
    order = np.lexsort((cols["frame"], cols["track"], cols["world"]))
    complete = np.bincount(uw[counts == N_FRAMES], minlength=n_worlds)
    return {k: v[order] for k, v in cols.items()}, complete


def n_worlds_for(goal: int, per_case: float, cfg: SimConfig) -> int:
    """Number of parallel worlds for a goal of ``goal`` samples (``per_case`` per case): enough
    that every world yields about ``cfg.windows_per_world`` cases, at most ``cfg.max_worlds``."""
    cases = goal / per_case
    return int(np.clip(np.ceil(cases / cfg.windows_per_world), 1, cfg.max_worlds))


def simulate_split(
    network: RoadNetwork,
    cfg: SimConfig,
    rng: np.random.Generator,
    *,
    n_samples: int | None = None,
    n_cases: int | None = None,
    progress: Callable[[int], None] | None = None,
    tables: _Tables | None = None,
) -> pl.DataFrame:
    """Cut cases from ``K`` parallel continuous runs until ``n_samples`` training samples or ``n_cases`` cases.

    Exactly one of ``n_samples`` (train: complete cars, at most 8 per case) and ``n_cases`` (val)
    is given. ``K`` (:func:`n_worlds_for`) depends on the goal and the config only. Windows are
    taken in time order and, within one window, in world order; case ids 1, 2, ... follow that
    order. ``progress`` is called with the increment of the goal (samples or cases) per window.
    ``tables`` (:func:`route_tables` of ``network`` and ``cfg``) saves building them again.
    Returns the INTERACTION columns (see :func:`to_frame`).
    """
    if (n_samples is None) == (n_cases is None):
        raise ValueError("give exactly one of n_samples and n_cases")
    goal = n_samples if n_samples is not None else n_cases
    assert goal is not None
    n_worlds = n_worlds_for(goal, MAX_TARGETS_PER_CASE if n_samples is not None else 1, cfg)
    sim = TrafficSim(network, cfg, rng, n_worlds, tables)
    for _ in range(int(round(cfg.warmup_s / DT))):  # once per world, all worlds at once
        sim.step()
    cases: list[dict[str, np.ndarray]] = []
    reached = n_case = 0
    idle = 0
    while reached < goal:
        frames = []
        for _ in range(N_FRAMES):
            sim.step()
            frames.append(sim.snapshot())
        if not sum(len(f["vid"]) for f in frames):
            idle += 1
            if idle > 1000:
                raise ValueError("simulation produced no vehicles in 1000 windows; check arrival_rate")
            continue
        rows, complete = _window_cases(frames, n_worlds)
        gain = np.minimum(complete, MAX_TARGETS_PER_CASE) if n_samples is not None else (complete > 0).astype(np.int64)
        # Worlds in order until the goal is reached; windows without a complete car are skipped.
        before = reached + np.cumsum(gain) - gain
        take = (gain > 0) & (before < goal)
        if not take.any():
            continue
        case_of_world = np.zeros(n_worlds, dtype=np.int64)
        case_of_world[take] = n_case + np.arange(1, int(take.sum()) + 1)
        keep = take[rows["world"]]
        rows = {k: v[keep] for k, v in rows.items()}
        rows["case"] = case_of_world[rows["world"]]
        cases.append(rows)
        inc = int(np.minimum(gain[take], goal - before[take]).sum())
        n_case += int(take.sum())
        reached += inc
        if progress is not None:
            progress(inc)
    return to_frame(cases)


def to_frame(cases: list[dict[str, np.ndarray]]) -> pl.DataFrame:
    """INTERACTION-typed frame: case_id f64, track_id i64, frame_id i64, timestamp_ms i64,
    agent_type str, x, y, vx, vy, psi_rad (rounded to 3 decimals), length, width (2 decimals)."""
    cols = {k: np.concatenate([c[k] for c in cases]) for k in cases[0]}
    return pl.DataFrame(
        {
            "case_id": cols["case"].astype(np.float64),
            "track_id": cols["track"],
            "frame_id": cols["frame"],
            "timestamp_ms": cols["frame"] * 100,
            "agent_type": np.full(len(cols["case"]), "car"),
            "x": np.round(cols["x"], 3),
            "y": np.round(cols["y"], 3),
            "vx": np.round(cols["vx"], 3),
            "vy": np.round(cols["vy"], 3),
            "psi_rad": np.round(cols["psi"], 3),
            "length": np.round(cols["length"], 2),
            "width": np.round(cols["width"], 2),
        }
    )


def simulate_scenario(
    lmap: lanelet2.core.LaneletMap,
    scenario: str,
    n_train_samples: int,
    n_val_cases: int,
    seed: int,
    cfg: SimConfig | None = None,
    progress: Callable[[str, int], None] | None = None,
) -> dict[str, pl.DataFrame]:
    """Train and val track tables of one scenario: ``{"train": df, "val": df}``.

    ``progress(split, increment)`` reports samples (train) or cases (val) as they are cut.
    """
    cfg = cfg or SimConfig()
    network = build_network(lmap, scenario)
    tables = route_tables(network, cfg)
    out = {}
    for split, kw in (("train", {"n_samples": n_train_samples}), ("val", {"n_cases": n_val_cases})):
        cb = (lambda k, sp=split: progress(sp, k)) if progress is not None else None
        out[split] = simulate_split(network, cfg, split_rng(seed, scenario, split), progress=cb, tables=tables, **kw)
    return out
