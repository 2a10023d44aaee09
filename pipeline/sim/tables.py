"""Route, pair and conflict tables of a road network: everything about the routes that does not change while the
traffic runs, as flat numpy arrays for vectorised lookups (built once per network and config; train and val
share them). The model: :mod:`pipeline.sim.simulate`."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from pipeline.sim.routes import DS, RoadNetwork, Route, smooth_heading, speed_cap
from pipeline.sim.config import (
    CONFLICT_CLUSTER_GAP, CONFLICT_DIST, CONVERGE_DIST, LATERAL_CLEARANCE, RING_ENTRY_ZONE, SHARED_TOL, SPAWN_REACH,
    SimConfig,
)


def route_tables(network: RoadNetwork, cfg: SimConfig) -> RouteTables:
    """The flat route, shared-run and conflict-zone tables of ``network`` (built once per network
    and config; :class:`TrafficSim` takes them ready-made so train and val share them)."""
    return RouteTables(network.routes, network.yields, network.conflicts, network.ring, cfg)


class RouteTables:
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
        #: cos, sin of the heading averaged over +-3 m (:func:`~pipeline.sim.routes.smooth_heading`), whose normal a
        #: car's lateral offset is taken along, and its curvature (1/m): a car metres off the line does not turn the
        #: line's curvature noise into speed noise (braking) and yaw jitter
        smooth = [smooth_heading(r.heading) for r in routes]
        offset_heading = np.concatenate(smooth)
        self.offset_cos, self.offset_sin = np.cos(offset_heading), np.sin(offset_heading)
        self.offset_curv = np.concatenate([_slope(np.unwrap(h)) for h in smooth])
        self.cut = np.concatenate([r.cut for r in routes])
        self.cut_slope = np.concatenate([_slope(r.cut) for r in routes])
        #: room (m) from the driving line to the left / right lanelet bounds, and its slope along the route
        self.room_left = np.concatenate([r.room_left for r in routes])
        self.room_right = np.concatenate([r.room_right for r in routes])
        self.room_left_slope = np.concatenate([_slope(r.room_left) for r in routes])
        self.room_right_slope = np.concatenate([_slope(r.room_right) for r in routes])
        # Per route: the largest lateral offset (m) a car's centre may take from the driving line, per sample.
        reach = [np.maximum(np.abs(r.cut), np.maximum(r.room_left, r.room_right) - 0.5 * cfg.width[0] - LATERAL_CLEARANCE)
                 for r in routes]
        self.env = np.concatenate([speed_cap(r, cfg.max_lateral_accel, cfg.comfortable_decel) for r in routes])
        self.limit = np.concatenate([r.speed_limit for r in routes])
        nstop = max([len(r.stop_s) for r in routes] + [1])
        self.stops = np.full((len(routes), nstop + 1), np.inf)
        for i, r in enumerate(routes):
            self.stops[i, : len(r.stop_s)] = r.stop_s
        pair = _pair_tables(routes, yields)
        pair["on_ring"] = _runs_beginning_on_ring(routes, pair["b0"], ring)
        self.spawn_lo, self.spawn_hi = _spawn_tables(routes)
        zone, self.cluster_start, self.cluster_end, self.cluster_ring = _conflict_tables(
            routes, pair, yields, conflicts, ring, RING_ENTRY_ZONE, reach
        )
        #: [R, C] free stretch (m) between cluster c and cluster c + 1 of a route (+inf after the last): a car that
        #: cannot stand in it enters the two as one span (:func:`pipeline.sim.traffic.cluster_spans`)
        self.cluster_gap = np.full(self.cluster_start.shape, np.inf)
        both = np.isfinite(self.cluster_start[:, 1:])
        self.cluster_gap[:, :-1][both] = self.cluster_start[:, 1:][both] - self.cluster_end[:, :-1][both]
        # Per zone z: [R, R] arrays (see _conflict_tables), and the route pairs with any zone.
        self.zone = [{name: np.ascontiguousarray(arr[:, :, z]) for name, arr in zone.items()} for z in range(zone["a0"].shape[2])]
        self.has_zone = np.isfinite(zone["a0"]).any(axis=2)
        #: [R, R] first cluster entry (m) on route b (column) of its zones with route a (row)
        self.zone_first_b = zone["eb"].min(axis=2)
        # Per run k: [K, R, R] arrays (run first, contiguous: one gather [:, ra, rb] serves every run).
        self.off, self.b0, self.b1, self.prio = (
            np.ascontiguousarray(np.moveaxis(pair[name], 2, 0)) for name in ("off", "b0", "b1", "prio")
        )
        #: [K, R, R] a run that a follower cannot stop short of merely by stopping before it: one that begins on a
        #: roundabout ring (on route b; the ring's traffic crosses the entry's path before the shared lanelets), or
        #: driving lines of different lanelets converging (cars side by side touch before the lines meet)
        self.run_unsheltered = np.isfinite(self.b0) & np.moveaxis(pair["on_ring"] | pair["converged"], 2, 0)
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

    def in_cluster(self, route: np.ndarray, s: np.ndarray, length: np.ndarray) -> np.ndarray:
        """Per car (``route`` index, arc length ``s`` of its centre along it, ``length``; m): whether its footprint
        overlaps one of its route's conflict clusters."""
        front, rear = (s + 0.5 * length)[:, None], (s - 0.5 * length)[:, None]
        return ((front > self.cluster_start[route]) & (rear < self.cluster_end[route])).any(axis=1)

    def pair_index(self, ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
        """Flat index of the route pairs ``(ra[k], rb[k])`` into the [R, R] tables, for :meth:`by_pair`."""
        return ra * len(self.npts) + rb

    @staticmethod
    def by_pair(table: np.ndarray, pair: np.ndarray) -> np.ndarray:
        """``table[..., ra, rb]`` of an [R, R] or [K, R, R] table at the :meth:`pair_index` ``pair``: one ``take``,
        3-4x faster than the two-array fancy index."""
        return table.reshape(*table.shape[:-2], -1).take(pair, axis=-1)


def _pair_tables(routes: list[Route], yields: frozenset[tuple[int, int]]) -> dict[str, np.ndarray]:
    """Shared runs of every route pair, as [R, R, K] arrays (padded with b0 = +inf).

    For follower route a and other route b, run k covers positions ``b0 .. b1`` (m) on b (the
    shared lanelets) and maps a position ``s_b`` to ``s_b + off`` on a. ``prio`` is +1 where a
    reaches the run from a right-of-way lanelet and b from a yielding one (a ignores b's vehicles
    not yet on the run), -1 in the opposite case (a yields to b's vehicles about to enter the run),
    0 where the map says nothing (vehicles are ordered by their distance to the run). ``converged`` marks the runs of
    two driving lines that share no lanelet but converge (see below).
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
                run += [prio, False]
            runs[ia, ib] = out
    # Routes that share no lanelet but whose driving lines converge (overlapping lanelets of an
    # intersection, e.g. a turn ending alongside a straight lane): the converged stretch counts
    # as a shared run without priority.
    trees = [cKDTree(r.xy) for r in routes]
    near = _near_pairs([r.xy for r in routes], CONVERGE_DIST)
    for ia, ra_ in enumerate(routes):
        for ib, rb_ in enumerate(routes):
            if ia != ib:  # after a diverge, b's vehicles stay relevant while the lines are close
                for run in runs[ia, ib]:
                    j1 = int(np.ceil(run[2] / DS))
                    if j1 < len(rb_.xy) - 1:
                        run[2] = max(run[2], (j1 + _first_far(trees[ia], rb_.xy[j1:], CONVERGE_DIST)) * DS)
            if ia == ib or runs[ia, ib] or not near[ia, ib]:
                continue
            d, jb = trees[ib].query(ra_.xy, distance_upper_bound=CONVERGE_DIST)
            close = np.isfinite(d)
            if not close.any():
                continue
            jb = np.where(close, jb, 0)
            dpsi = np.abs(np.angle(np.exp(1j * (ra_.heading - rb_.heading[jb]))))
            close &= dpsi < np.pi / 4
            # Every converged stretch (the first, and any later one at least CONVERGE_MIN_RUN m long: two lines
            # that touch, part and run side by side again).
            for n, (i0, i1) in enumerate(_intervals(close)):
                if n and (i1 - i0) * DS < CONVERGE_MIN_RUN:
                    continue
                sa0, sb0, sb1 = i0 * DS, jb[i0] * DS, jb[i1 - 1] * DS
                runs[ia, ib].append([sa0 - sb0, sb0, max(sb1, sb0 + DS), sa0, 0.0, True])
    k = max([len(v) for v in runs.values()] + [1])
    nr = len(routes)
    tab = {
        "off": np.zeros((nr, nr, k)),
        "b0": np.full((nr, nr, k), np.inf),
        "b1": np.full((nr, nr, k), -np.inf),
        "prio": np.zeros((nr, nr, k)),
        "converged": np.zeros((nr, nr, k), dtype=bool),
    }
    for (ia, ib), lst in runs.items():
        for j, (o, lo, hi, _, prio, converged) in enumerate(lst):
            tab["off"][ia, ib, j], tab["b0"][ia, ib, j], tab["b1"][ia, ib, j] = o, lo, hi
            tab["prio"][ia, ib, j], tab["converged"][ia, ib, j] = prio, converged
    return tab


def _near_pairs(lines: list[np.ndarray], dist: float) -> np.ndarray:
    """[R, R] bool: whether some point of line a may lie within ``dist`` (m) of some point of line b. A grid of
    cells a little larger than ``dist`` (a margin for rounding): two points that close lie in the same or adjacent
    cells, so False is exact (True may not be)."""
    cell = dist * (1.0 + 1e-6)
    cells = [np.unique(np.floor(xy / cell).astype(np.int64) @ np.array([1 << 32, 1])) for xy in lines]
    around = np.array([(dx << 32) + dy for dx in (-1, 0, 1) for dy in (-1, 0, 1)], dtype=np.int64)
    grown = [np.unique((c[:, None] + around).ravel()) for c in cells]
    nr = len(lines)
    out = np.zeros((nr, nr), dtype=bool)
    for ia in range(nr):
        for ib in range(ia, nr):
            out[ia, ib] = out[ib, ia] = len(np.intersect1d(grown[ia], cells[ib], assume_unique=True)) > 0
    return out


def _first_far(tree: cKDTree, xy: np.ndarray, dist: float) -> int:
    """Index of the first point of ``xy`` with no point of ``tree`` within ``dist`` (``len(xy)`` if none), queried
    in growing chunks from the start (each point's query is independent of the others)."""
    start, step = 0, 16
    while start < len(xy):
        d, _ = tree.query(xy[start:start + step], distance_upper_bound=dist)
        far = ~np.isfinite(d)
        if far.any():
            return start + int(np.argmax(far))
        start, step = start + step, 4 * step
    return len(xy)


def _slope(a: np.ndarray) -> np.ndarray:
    """d a / d s of a per-sample route array (per m)."""
    return np.gradient(a) / DS if len(a) > 1 else np.zeros(len(a))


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


#: a later stretch of converged lines shorter than this (m) is not a run of its own
CONVERGE_MIN_RUN = 2.0
#: samples of another route this far apart in arc length (m) from its nearest sample lie on another pass of it
OTHER_PASS = 20.0


def _intervals(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs ``[i0, i1)`` of True in a 1-D bool array."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


class _PassesAgain:
    """The samples of a driving line that another sample of it, more than :data:`OTHER_PASS` m of arc length
    away, lies within ``span`` m of (a margin for rounding added): ``mask`` [P] bool, ``index`` (their indices)
    and a k-d ``tree`` of them."""

    def __init__(self, xy: np.ndarray, tree: cKDTree, span: float) -> None:
        pairs = tree.query_pairs(span + 1e-6, output_type="ndarray")
        pairs = pairs[np.abs(pairs[:, 0] - pairs[:, 1]) * DS > OTHER_PASS]
        self.mask = np.zeros(len(xy), dtype=bool)
        self.mask[pairs.ravel()] = True
        self.index = np.flatnonzero(self.mask)
        self.tree = cKDTree(xy[self.index])


def _runs_beginning_on_ring(routes: list[Route], b0: np.ndarray, ring: frozenset[int]) -> np.ndarray:
    """[R, R, K]: whether run k of route pair (a, b) begins on a roundabout ring lanelet (``ring``), judged on route
    b at the run's start ``b0`` (m; +inf: no run k)."""
    ring_ids = np.fromiter(ring, dtype=np.int64, count=len(ring))
    out = np.zeros(b0.shape, dtype=bool)
    for ib, route in enumerate(routes):
        on_ring = np.isin(_lanelet_per_sample(route), ring_ids)
        start = b0[:, ib, :]
        valid = np.isfinite(start)
        sample = np.clip(np.round(np.where(valid, start, 0.0) / DS).astype(np.int64), 0, len(on_ring) - 1)
        out[:, ib, :] = valid & on_ring[sample]
    return out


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
    entry_zone: float,
    reach: list[np.ndarray],
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Conflict zones of every route pair, as [R, R, Z] arrays (padded with a0 = +inf).

    A zone of follower route a and other route b is a stretch where the two driving lines come
    within :data:`CONFLICT_DIST` (plus the largest lateral offsets, ``reach`` m per sample, that cars on either line take
    there) of each other on lanelets that the routing graph reports as
    conflicting (``conflicts``: crossing or merging inside an intersection or roundabout), where both are
    not inside the same shared run, nor ``entry_zone`` m before one that begins on a roundabout ring
    (entries into the circulating stream are followed, not negotiated; other merges are negotiated). ``a0 .. a1`` and ``b0 .. b1`` are the zone on a and on b (m); ``ea`` / ``eb``
    the entry of the zone's cluster on a / b (zones closer than :data:`CONFLICT_CLUSTER_GAP` are
    entered as one, so a vehicle never stops between them); ``prio`` is -1 where the map makes a
    yield to b (``right_of_way``: a route through a yield lanelet of a right-of-way lanelet of b),
    +1 in the opposite case; without such elements, a route on a roundabout ring (``ring``) at the
    zone has priority over one that is not; 0 otherwise (first to arrive).
    """
    nr = len(routes)
    trees = [cKDTree(r.xy) for r in routes]
    boxes = [(r.xy.min(axis=0), r.xy.max(axis=0)) for r in routes]
    lanelets = [set(r.lanelets) for r in routes]
    sample_ll = [_lanelet_per_sample(r) for r in routes]
    conflict_arr = np.array(sorted(conflicts), dtype=np.int64).reshape(-1, 2)
    conflict_keys = np.unique(conflict_arr[:, 0] * (1 << 32) + conflict_arr[:, 1])

    def conflicting(la: np.ndarray, lb: np.ndarray) -> np.ndarray:
        """Element-wise: lanelets ``la[k]`` and ``lb[k]`` conflict in the routing graph."""
        key = la * (1 << 32) + lb
        at = np.minimum(np.searchsorted(conflict_keys, key), len(conflict_keys) - 1)
        return conflict_keys[at] == key if len(conflict_keys) else np.zeros(len(key), dtype=bool)

    def excluded(ia: int, ib: int, ia_idx: np.ndarray, jb: np.ndarray) -> np.ndarray:
        """Sample pairs (``ia_idx`` on route ia, ``jb`` on route ib) on the same lanelet, at the same place of a
        shared run, or both within ``entry_zone`` m before a shared run that begins on a roundabout ring (an
        entry into the circulating stream: followed, not negotiated)."""
        sa = ia_idx * DS
        sb = jb * DS
        out = sample_ll[ia][ia_idx] == sample_ll[ib][jb]
        for k in range(pair["b0"].shape[2]):
            b0 = pair["b0"][ia, ib, k]
            if np.isfinite(b0):
                b1, off = pair["b1"][ia, ib, k], pair["off"][ia, ib, k]
                # The same place of a shared run (not a crossing with a later part of the other route).
                out |= (sb >= b0 - SHARED_TOL) & (sb <= b1 + SHARED_TOL) & (np.abs(sa - (sb + off)) < SHARED_TOL)
                a0 = b0 + off
                if pair["on_ring"][ia, ib, k]:
                    out |= (sa >= a0 - entry_zone) & (sa <= a0) & (sb >= b0 - entry_zone) & (sb <= b0)
        return out

    def close(ia: int, ib: int, bound: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per sample of route ia: whether the nearest sample of route ib is in conflict with it (closer than
        CONFLICT_DIST plus both reaches, on conflicting lanelets, not excluded), that sample (index on ib) and its
        distance (m). Where the nearest is not, the nearest of route ib's samples within ``bound`` m that lie on
        another pass of route ib (more than :data:`OTHER_PASS` m of arc length from the nearest) is tried: a route
        round a ring drives beside its own entry's neighbour late and crosses it early."""
        xa, xb = routes[ia].xy, routes[ib].xy
        # only the samples of ia within ``bound`` of route ib's bounding box (a margin for rounding added) can have a
        # neighbour on ib (the others get what the query gives a point without one: distance inf, index len(xb))
        lo, hi = boxes[ib][0] - (bound + 1e-6), boxes[ib][1] + (bound + 1e-6)
        inside = np.flatnonzero(((xa >= lo) & (xa <= hi)).all(axis=1))
        d, jb = np.full(len(xa), np.inf), np.full(len(xa), len(xb), dtype=np.intp)
        if len(inside):
            d[inside], jb[inside] = trees[ib].query(xa[inside], distance_upper_bound=bound)
        jb = np.minimum(jb, len(xb) - 1)
        idx = np.arange(len(xa))

        def conflict(i: np.ndarray, j: np.ndarray, dist: np.ndarray) -> np.ndarray:
            ok = dist < CONFLICT_DIST + reach[ia][i] + reach[ib][j]
            return ok & ~excluded(ia, ib, i, j) & conflicting(sample_ll[ia][i], sample_ll[ib][j])

        ok = conflict(idx, jb, d)
        # another pass of ib within ``bound`` of a sample is within 2 bound <= span of its nearest sample jb, and more
        # than OTHER_PASS m of arc length from it: both are samples of ib that pass again (:data:`again`), and only
        # those are searched
        rest = np.flatnonzero(~ok & np.isfinite(d) & again[ib].mask[jb]) if returns[ib] else np.zeros(0, dtype=np.int64)
        if len(rest):
            pairs = cKDTree(xa[rest]).sparse_distance_matrix(again[ib].tree, bound, output_type="ndarray")
            ii, jj, dist = rest[pairs["i"]], again[ib].index[pairs["j"]].astype(np.int64), pairs["v"]
            other = np.abs(jj - jb[ii]) * DS > OTHER_PASS  # filtered before sorting: most pairs are the same pass
            ii, jj, dist = ii[other], jj[other], dist[other]
            # per sample of ia, the nearest other-pass sample (ties: the first on ib)
            order = np.lexsort((jj, dist, ii))
            first = order[np.concatenate([[True], ii[order][1:] != ii[order][:-1]])] if len(order) else order
            i2, j2, d2 = ii[first], jj[first], dist[first]
            hit = conflict(i2, j2, d2)
            i2, j2, d2 = i2[hit], j2[hit], d2[hit]
            ok[i2], jb[i2], d[i2] = True, j2, d2
        return ok, jb, d

    # Only pairs with a conflicting lanelet pair can have a zone.
    conflict_of: dict[int, set[int]] = {}
    for x, y in conflicts:
        conflict_of.setdefault(x, set()).add(y)
    reach_set = [set().union(*(conflict_of.get(lid, set()) for lid in lanelets[ia])) for ia in range(nr)]
    # Routes that pass one place twice (samples closer than twice the largest conflict reach in space, more than
    # OTHER_PASS m apart along the route): only there can the nearest sample hide a crossing.
    span = 2.0 * (CONFLICT_DIST + 2.0 * max(float(r.max()) for r in reach))
    returns, again = [], []
    for r, tree in zip(routes, trees):
        pairs = tree.query_pairs(span, output_type="ndarray")
        returns.append(bool(len(pairs)) and bool((np.abs(pairs[:, 0] - pairs[:, 1]) * DS > OTHER_PASS + span).any()))
        again.append(_PassesAgain(r.xy, tree, span) if returns[-1] else None)
    zones: dict[tuple[int, int], list[list[float]]] = {}
    for ia in range(nr):
        for ib in range(ia + 1, nr):
            if reach_set[ia].isdisjoint(lanelets[ib]):
                continue
            bound = CONFLICT_DIST + reach[ia].max() + reach[ib].max()
            close_a, jb, d = close(ia, ib, bound)
            if not close_a.any():
                continue
            close_b, _, _ = close(ib, ia, bound)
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
