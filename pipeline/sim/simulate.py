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
  takes the next route of its entry's shuffled deck (every route of an entry in turn, reshuffled once
  dealt out, per world, so every entry-exit pair is driven as often as the others) and waits until the
  entry is clear: gap to the nearest vehicle ahead on the route at least ``s0 + v T``, and the newcomer
  must not appear closer than ``s0 + v T`` ahead of any vehicle (as a virtual leader, see below). Closer
  than the IDM's desired gap to its leader (its closing term included) it enters no faster than the
  leader and slow enough to stop comfortably. At most one arrival per world enters per step (others
  stay due); a blocked one retries after 0.5 s.
* **Vehicles**: length ~ U(``length``), width ~ U(``width``), desired speed = speed limit x a
  normal factor (clipped to at most 1), IDM parameters per vehicle.
* **Longitudinal motion**: the enhanced Intelligent Driver Model (Kesting, Treiber and Helbing, 2010:
  the IDM, blended with the constant-acceleration heuristic where the IDM brakes harder than the
  situation needs, e.g. a leader that appears at a short gap without closing in), braking bounded by
  ``max_decel`` (6 m/s^2); closer than s0 / 2 to a vehicle leader the plain IDM brakes, but no harder
  than it takes to match a virtual leader's speed before the gap is gone or to stop ``hard_zone`` m
  before the shared lanelet (at least ``comfortable_decel``), while the follower is still more than
  ``MERGE_BRAKE_ROOM`` (5 m) before that (not at a roundabout entry, whose ring traffic crosses the entry
  first, nor where lines of different lanelets converge, whose cars touch side by side first): a car that
  merges just ahead and drives away is no reason for full braking metres before the merge. The leader is the nearest vehicle ahead whose route shares lanelets with the
  follower's route within ``lookahead`` m, the distance measured along the follower's route.
  Routes that share no lanelet but whose driving lines converge to within 2 m at under 45
  degrees (overlapping intersection lanelets), and the first metres after a diverge while the
  lines are still within 2 m, count as shared too. Vehicles on other routes that converge on a
  shared lanelet (merges, roundabout entries) are projected onto the follower's route by their
  distance to the shared lanelet while both are within ``merge_zone`` m of it (virtual
  leaders), so arrivals at a merge are ordered by who is nearer to it; a virtual leader's gap is
  lengthened by ``MERGE_RELAX`` (0.3) of its distance to the shared lanelet beyond
  ``MERGE_RELAX_FREE`` (15 m), so the later one drops back gently over the whole approach. Right of way (``right_of_way`` elements): a yielding vehicle
  waits before the shared lanelet while a priority vehicle would reach it within
  ``accept_gap`` s (gap acceptance), unless it can no longer stop; a priority vehicle counts a
  yielding one as a virtual leader only while that one moves (>= 1 m/s) or is at the shared
  lanelet, never while it waits. Not virtual leaders either: a vehicle waiting before a conflict
  cluster that lies before the shared lanelet, one not yet at a conflict zone that precedes
  the shared lanelet (the zone's grant orders the two), and one held (< 2 m/s) before an all-way-stop
  line that precedes the shared lanelet more than ``hard_zone`` + 3 m from it (the stop orders the two). Two vehicles projected just ahead of each
  other (side by side at a merge) are mutual leaders; only the one further behind follows. A hard
  limit (a safety net that rarely acts) keeps every vehicle at least 0.3 m behind a leader on the
  shared lanelets or at the merge point. **Footprint watch** (what a driver sees, for the places the
  tables miss): a car whose footprint (grown by ``WATCH_MARGIN``) would touch another's within 1.5 s at
  constant velocities brakes for it as for a leader when it is the one behind (the other lies further
  ahead along its heading than it lies along the other's; ties: the younger car).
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
  approach to a roundabout ring (``RING_ENTRY_ZONE``, 30 m; the merge logic above handles it), the
  routes have a conflict zone (where a route passes one place twice, as round a ring, its other passes
  are searched too); a route's zones closer than ``CONFLICT_CLUSTER_GAP`` form one cluster. Entry
  into a cluster is a grant, recomputed every step (:func:`pipeline.sim.traffic.conflict_grant`): a vehicle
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
* **Lateral motion**: each driver keeps its own line: a share u ~ U(-1, 1) of the lateral room to the
  right (u < 0) or left of the driving line (:func:`pipeline.sim.routes.lateral_room`: the distance to
  the bounds of the route's lanelets and of the lanelets merging into or diverging from it, its slope
  limited to ``ROOM_SLOPE`` and smoothed, never above the raw distance; less the car's half width,
  ``LATERAL_CLEARANCE`` and the sways), blended by 1 - |u| with a
  per-vehicle share (uniform 0..1) of the route's curve-cutting offset
  (:func:`pipeline.sim.routes.cut_offset`: a long-wavelength smoothing spline, clipped to the room
  the lanelets' width leaves, up to ``CUT_MAX`` m on wide lanelets such as roundabout rings), plus
  a small smooth offset (two sinusoids in arc length, amplitude ``lateral_amplitude`` m each);
  conflict zones reach as far as those lines;
  heading ``psi_rad`` is the direction of motion of the offset path, ``vx, vy`` its velocity
  (consistent with finite differences of x, y).
* **Worlds**: a split simulates ``K`` independent replicas of the scenario in one set of arrays
  (:class:`pipeline.sim.traffic.TrafficSim`; vehicles only interact within their world), ``K`` =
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
  skipped. Train and val are independent runs. The route counter (:func:`simulate_scenario`'s
  ``routes``, the stage's ``routes/<SCENARIO>.json``) gives the tracks written per entry-exit route.

Limits: routes are the shortest path of each entry-exit pair only (no alternative lane-level
routes, no discretionary or MOBIL lane changes), so turn pockets that no shortest path uses stay
empty, and a path that leaves an entry pocket by a lane change at once is no route (EP1's 30066); the conflict rules are conservative (a claimant waits for the whole cluster), so a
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

from collections.abc import Callable

import lanelet2
import numpy as np
import polars as pl

from pipeline.data.interaction import N_FRAMES
from pipeline.sim.routes import RoadNetwork, build_network
from pipeline.sim.config import DT, MAX_TARGETS_PER_CASE, SimConfig, split_rng
from pipeline.sim.tables import RouteTables, route_tables
from pipeline.sim.traffic import TrafficSim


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
    tables: RouteTables | None = None,
    route_tracks: np.ndarray | None = None,
) -> pl.DataFrame:
    """Cut cases from ``K`` parallel continuous runs until ``n_samples`` training samples or ``n_cases`` cases.

    Exactly one of ``n_samples`` (train: complete cars, at most 8 per case) and ``n_cases`` (val)
    is given. ``K`` (:func:`n_worlds_for`) depends on the goal and the config only. Windows are
    taken in time order and, within one window, in world order; case ids 1, 2, ... follow that
    order. ``progress`` is called with the increment of the goal (samples or cases) per window.
    ``tables`` (:func:`route_tables` of ``network`` and ``cfg``) saves building them again.
    ``route_tracks`` ([len(network.routes)] int64), if given, is increased by the number of tracks written per route.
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
        if route_tracks is not None:
            first = np.unique(rows["case"] * (1 << 32) + rows["track"], return_index=True)[1]
            np.add.at(route_tracks, rows["route"][first], 1)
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
    routes: list[dict[str, int]] | None = None,
) -> dict[str, pl.DataFrame]:
    """Train and val track tables of one scenario: ``{"train": df, "val": df}``; ``n_val_cases`` 0 simulates no val
    split (no ``"val"`` table; its route counts are 0), and the train table is the same.

    ``progress(split, increment)`` reports samples (train) or cases (val) as they are cut. ``routes``, if given,
    receives the route counter: one record per entry-exit route of the network, ``{"entry": lanelet id, "exit":
    lanelet id, "train_tracks": n, "val_tracks": n}`` (tracks written on that route per split).
    """
    cfg = cfg or SimConfig()
    network = build_network(lmap, scenario)
    tables = route_tables(network, cfg)
    out = {}
    counts = {}
    for split, kw in (("train", {"n_samples": n_train_samples}), ("val", {"n_cases": n_val_cases})):
        counts[split] = np.zeros(len(network.routes), dtype=np.int64)
        if split == "val" and not n_val_cases:
            continue
        cb = (lambda k, sp=split: progress(sp, k)) if progress is not None else None
        out[split] = simulate_split(network, cfg, split_rng(seed, scenario, split), progress=cb, tables=tables,
                                    route_tracks=counts[split], **kw)
    if routes is not None:
        routes.extend({"entry": r.entry, "exit": r.exit, "train_tracks": int(counts["train"][i]),
                       "val_tracks": int(counts["val"][i])} for i, r in enumerate(network.routes))
    return out
