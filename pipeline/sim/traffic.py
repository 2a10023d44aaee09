"""The traffic step: vehicle state, leader choice, the conflict-zone grant, IDM and arrivals of
:class:`TrafficSim` (many independent worlds in one set of arrays). The model: :mod:`pipeline.sim.simulate`."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.sim.routes import RoadNetwork
from pipeline.sim.config import (
    APPROACH_DIST, BESIDE_CLEARANCE, BESIDE_RANGE, BOX_LEADER_SPEED, COMMIT_DECEL, CONFLICT_MARGIN, CONFLICT_MIN_SPEED,
    COOLNESS, DT, EMERGENCY_DECEL, LATERAL_CLEARANCE, MERGE_BRAKE_ROOM, MERGE_RELAX, MERGE_RELAX_FREE, QUEUE_GAP,
    ROOM_SOFTNESS, SPAWN_RETRY_S, STOP_LINE_GAP, WATCH_HORIZON, WATCH_MARGIN, WATCH_MIN_SPEED, WATCH_RANGE, SimConfig,
)
from pipeline.sim.geometry import boxes_overlap
from pipeline.sim.tables import RouteTables, route_tables


@dataclass
class Vehicles:
    """Every vehicle slot's state, as flat arrays of one length (slot = world * capacity + k): whether it holds a
    vehicle, its route, position s along it (m), speed v (m/s), all-way-stop and conflict-negotiation state, and
    its constants (drawn at arrival): desired speed factor, IDM a (m/s^2), T (s), s0 (m), size (m), lateral
    line and offsets."""

    active: np.ndarray  # bool
    waiting: np.ndarray  # bool: yielding (waiting for a priority vehicle) in the last step
    zone_stop: np.ndarray  # waiting before a conflict cluster in the last step: where on its route it stops (m), else +inf
    vid: np.ndarray  # int64: unique over all worlds, increasing with spawn time
    route: np.ndarray  # int64
    s: np.ndarray
    v: np.ndarray
    acc: np.ndarray  # acceleration of the last step (m/s^2)
    next_stop: np.ndarray  # int64: index of the next all-way-stop line on the route
    stop_timer: np.ndarray  # s stood at that line
    arrive_c: np.ndarray  # int64: next conflict cluster (index on the route, -1: none)
    arrive_t: np.ndarray  # latched arrival time there (s, +inf until latched)
    v0f: np.ndarray
    a: np.ndarray
    T: np.ndarray
    s0: np.ndarray
    length: np.ndarray
    width: np.ndarray
    lat_amp: np.ndarray  # [n, 2] m: the two lateral sinusoids
    cut_share: np.ndarray  # share (0..1) of the route's curve-cutting offset the driver takes
    lane_pref: np.ndarray  # -1..1: the driver's own line, as a share of the lateral room to the right (< 0) or left
    lat_k: np.ndarray  # [n, 2] rad/m
    lat_ph: np.ndarray  # [n, 2] rad

    @classmethod
    def empty(cls, n: int) -> Vehicles:
        """``n`` free slots."""
        return cls(
            active=np.zeros(n, dtype=bool), waiting=np.zeros(n, dtype=bool), zone_stop=np.full(n, np.inf),
            vid=np.zeros(n, dtype=np.int64), route=np.zeros(n, dtype=np.int64), s=np.zeros(n), v=np.zeros(n),
            acc=np.zeros(n), next_stop=np.zeros(n, dtype=np.int64), stop_timer=np.zeros(n), arrive_c=np.full(n, -1, dtype=np.int64),
            arrive_t=np.full(n, np.inf), v0f=np.ones(n), a=np.ones(n), T=np.ones(n), s0=np.ones(n), length=np.ones(n),
            width=np.ones(n), lat_amp=np.zeros((n, 2)), cut_share=np.zeros(n), lane_pref=np.zeros(n), lat_k=np.ones((n, 2)),
            lat_ph=np.zeros((n, 2)),
        )


def idm_acceleration(v: np.ndarray, v0: np.ndarray, a: np.ndarray, T: np.ndarray, comfortable_decel: float,
                     max_decel: float, obstacles: list[tuple[np.ndarray, np.ndarray, np.ndarray | float]]) -> np.ndarray:
    """Intelligent Driver Model acceleration (m/s^2; Treiber et al., 2000) of vehicles at speed ``v`` with desired
    speed ``v0`` (m/s), maximum acceleration ``a`` and time headway ``T`` (s), bounded to [-max_decel, a]. Each
    obstacle is (bumper gap m, +inf: none; its speed m/s; the minimum gap s0 m): the strongest interaction counts."""
    sqab = 2.0 * np.sqrt(a * comfortable_decel)
    inter = np.zeros_like(v)
    for g, vl, gmin in obstacles:
        star = gmin + np.maximum(v * T + v * (v - vl) / sqab, 0.0)
        inter = np.maximum(inter, np.where(np.isfinite(g), (star / np.maximum(g, 0.1)) ** 2, 0.0))
    return np.clip(a * (1.0 - (v / v0) ** 4 - inter), -max_decel, a)


def enhanced_idm(acc_idm: np.ndarray, v: np.ndarray, a: np.ndarray, gap: np.ndarray, v_l: np.ndarray, a_l: np.ndarray,
                 comfortable_decel: float) -> np.ndarray:
    """The enhanced IDM's acceleration (m/s^2; Kesting, Treiber and Helbing, 2010, the ACC model): where the IDM's
    ``acc_idm`` brakes harder than the constant-acceleration heuristic (CAH) says the situation needs (a leader that
    appears at a short gap while not closing in, as at a merge), a blend of the two that brakes about as much as the
    CAH; otherwise the IDM. ``gap`` bumper gap (m, +inf: none), ``v_l`` and ``a_l`` the leader's speed (m/s) and
    acceleration (m/s^2), ``a`` the IDM's maximum acceleration."""
    al = np.minimum(a_l, a)
    g = np.where(np.isfinite(gap), np.maximum(gap, 0.1), 1.0)
    denom = v_l**2 - 2.0 * g * al
    quiet = (v_l * (v - v_l) <= -2.0 * g * al) & (denom > 1e-9)
    cah = np.where(quiet, v**2 * al / np.where(quiet, denom, 1.0), al - np.maximum(v - v_l, 0.0) ** 2 / (2.0 * g))
    cah = np.where(np.isfinite(gap), cah, np.inf)
    b = comfortable_decel
    blend = (1.0 - COOLNESS) * acc_idm + COOLNESS * (cah + b * np.tanh((acc_idm - cah) / b))
    return np.where(~np.isfinite(gap) | (acc_idm >= cah), acc_idm, blend)


class VehicleGroup:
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


def leaders(tab: RouteTables, cfg: SimConfig, n_worlds: int, f: VehicleGroup, c: VehicleGroup,
            pairs: tuple[np.ndarray, np.ndarray] | None = None,
            frame: dict[str, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                                 np.ndarray]:
    """Leader of each follower in ``f`` among the candidates ``c`` (same world only; ``pairs``: their
    :func:`_same_world_pairs`, when the caller has them). ``frame``: where ``f`` is ``c``, their
    :meth:`TrafficSim.snapshot` (x, y, psi, width per vehicle), so that a leader *beside* the follower (a bumper
    gap along the route under :data:`BESIDE_RANGE` m, sideways clear of it by :data:`BESIDE_CLEARANCE` m: two cars
    on different lines of one wide lanelet) is left to the IDM and the footprint watch rather than to the hard
    limit, which would stop the follower within one step.

    Returns, per follower: the bumper gap (m, +inf if none) and speed (m/s) of the effective
    leader (a yield wait counts as a standing leader), the smallest bumper gap to a leader that
    is already on the shared lanelets (m, +inf if none; the hard no-overlap limit), and whether
    the follower is yielding, the leader's index in ``c`` (-1: none, or a yield wait), and how far (m) the
    follower's front is from the shared run that places a virtual leader (0: a leader on the run, or none). A
    follower never leads itself (strictly ahead).
    """
    t, cfg = tab, cfg
    n = len(f.s)
    gap, v_l, hard, wait = np.full(n, np.inf), np.zeros(n), np.full(n, np.inf), np.full(n, np.inf)
    merge_dist = np.zeros(n)
    lead_of = np.full(n, -1, dtype=np.int64)
    if n and len(c.s):
        ii, jj = pairs if pairs is not None else _same_world_pairs(f.w, c.w, n_worlds)
        rr, at = t.pair_index(f.r[ii], c.r[jj]), t.by_pair
        sj, si, hj = c.s[jj], f.s[ii], 0.5 * c.L[jj]
        # Cheap bounds over the pair's runs first: most pairs cannot interact.
        b0_min = at(t.b0_min, rr)
        lead = (sj + at(t.off_max, rr) - si > 1e-6) & (sj + at(t.off_min, rr) - si < cfg.lookahead)
        lead &= (sj - hj <= at(t.b1_max, rr)) & (sj >= b0_min - cfg.merge_zone)
        yld = at(t.yields_any, rr) & (sj - hj < at(t.b0_max, rr) + 1.0) & (b0_min - sj < cfg.lookahead)
        keep = np.flatnonzero(lead | yld)
        if not len(keep):  # what the full path below gives when no pair can interact
            return gap, v_l, hard, np.zeros(n, dtype=bool), lead_of, merge_dist
        ii, jj, rr, sj, si, hj = ii[keep], jj[keep], rr[keep], sj[keep], si[keep], hj[keep]
        vj, vi, hi, wj = c.v[jj], f.v[ii], 0.5 * f.L[ii], c.wait[jj]
        zfb = at(t.zone_first_b, rr)
        c_stop = c.zone_stop[jj]
        # Every run of the pair at once: [K, pairs] arrays, the vehicles' values broadcast over the runs.
        off, b0, b1, prio = at(t.off, rr), at(t.b0, rr), at(t.b1, rr), at(t.prio, rr)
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
        # So does an all-way stop: a candidate held before a stop line of its route that precedes the run (slower than
        # CONFLICT_MIN_SPEED: queued, or standing at the line) and more than hard_zone + 3 m from the run is not a
        # virtual leader; the stop orders the two once it is through. Else a car at or inside the junction that waited
        # for one queued at another approach, which waits for the junction to clear, would wait for ever.
        stops, c_front = t.stops[c.r], (c.s + 0.5 * c.L)[:, None]
        next_line = np.minimum.reduce(np.where(stops > c_front, stops, np.inf), axis=1)[jj]  # per candidate, then per pair
        near &= ~((next_line <= b0 + 1.0) & (vj < CONFLICT_MIN_SPEED) & (b0 - (sj + hj) > cfg.hard_zone + 3.0))
        ok = (sj - hj <= b1) & (ahead > 1e-6) & (ahead < cfg.lookahead)
        # A virtual leader's gap is relaxed by a share of its distance to the run beyond MERGE_RELAX_FREE m, so
        # the follower drops back over the whole approach (gently) rather than at the run, and is in order
        # before the two lines come close.
        relaxed = ahead + MERGE_RELAX * np.maximum(b0 - sj - MERGE_RELAX_FREE, 0.0)
        d_runs = np.where(ok & (on_run | near), np.where(on_run, ahead, relaxed), np.inf)
        d_all = np.minimum.reduce(d_runs, axis=0, initial=np.inf)
        # The hard limit: leaders on the run, and virtual ones once the follower is at the run.
        real = on_run | (near & (si + hi >= a0 - cfg.hard_zone))
        d_hard = np.minimum.reduce(np.where(ok & real, ahead - hi - hj, np.inf), axis=0, initial=np.inf)
        if frame is not None:
            close = np.flatnonzero(d_hard < BESIDE_RANGE)
            if len(close):
                fi_, cj_ = ii[close], jj[close]
                dx, dy = frame["x"][cj_] - frame["x"][fi_], frame["y"][cj_] - frame["y"][fi_]
                side = np.abs(-np.sin(frame["psi"][fi_]) * dx + np.cos(frame["psi"][fi_]) * dy)
                clear = side - 0.5 * (frame["width"][fi_] + frame["width"][cj_]) > BESIDE_CLEARANCE
                d_hard[close[clear]] = np.inf
        # Yielding: wait before the run while a priority vehicle will reach it within
        # accept_gap or is entering it; one that can no longer stop before the run with
        # max_decel goes on.
        eta = (b0 - sj) / np.maximum(vj, 1.0)
        wait_gap = a0 - si - hi - 1.0
        conflict = (prio < 0) & (si + hi < a0 + 0.5) & (sj - hj < b0 + 1.0) & (eta < cfg.accept_gap)
        conflict &= (b0 - sj < cfg.lookahead) & (wait_gap >= vi**2 / (2.0 * cfg.max_decel))
        d_wait = np.minimum.reduce(np.where(conflict, wait_gap, np.inf), axis=0, initial=np.inf)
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
        lead_of[fi] = cj
        # How far the follower's front is from the run that places its leader (0: the leader is on it, or stopping
        # before the run does not keep the two apart: RouteTables.run_unsheltered).
        k_best = np.argmin(d_runs[:, sel], axis=0)
        flat = t.run_unsheltered.reshape(len(t.run_unsheltered), -1)
        sheltered = ~(on_run[k_best, sel] | flat[k_best, rr[sel]])
        to_run = a0[k_best, sel] - si[sel] - hi[sel]
        merge_dist[fi] = np.where(sheltered, np.maximum(to_run, 0.0), 0.0)
    use_wait = wait < gap
    return (np.where(use_wait, np.maximum(wait, 0.0), gap), np.where(use_wait, 0.0, v_l), hard, use_wait,
            np.where(use_wait, -1, lead_of), np.where(use_wait, 0.0, merge_dist))


def leader_cycle_breakers(lead: np.ndarray, vid: np.ndarray) -> np.ndarray:
    """Per vehicle: whether it is the oldest (smallest ``vid``) of a cycle of the follower -> leader map ``lead``
    (index of each vehicle's leader, -1: none); one per cycle. Pointer doubling: after ``2^k >= n`` steps every
    chain that never ends sits on its cycle, so the image of that map is exactly the set of cycle members."""
    n = len(lead)
    out = np.zeros(n, dtype=bool)
    if n < 2 or not (lead >= 0).any():
        return out
    rounds = int(np.ceil(np.log2(n))) + 1
    far = lead.copy()
    for _ in range(rounds):
        far = np.where(far >= 0, far[np.maximum(far, 0)], -1)
    on_cycle = np.zeros(n, dtype=bool)
    on_cycle[far[far >= 0]] = True
    if not on_cycle.any():
        return out
    # The smallest vid over each cycle (the successor of a cycle member is a member), by doubling too.
    low, step = np.where(on_cycle, vid, np.iinfo(np.int64).max), np.where(on_cycle, lead, np.arange(n))
    for _ in range(rounds):
        low = np.minimum(low, low[step])
        step = step[step]
    return on_cycle & (vid == low)


class LeaderChains:
    """The chains of leaders of a follower -> leader map ``lead`` without cycles (-1: no leader;
    :func:`leader_cycle_breakers` removes them), built once per step for the grant and the footprint watch. Binary
    lifting: the 2^k-th leaders and the chain depths by pointer doubling."""

    def __init__(self, lead: np.ndarray) -> None:
        n = len(lead)
        up = np.where(lead >= 0, lead, np.arange(n))
        depth = (lead >= 0).astype(np.int64)
        self.ups = [up]
        for _ in range(int(np.ceil(np.log2(max(n, 2))))):
            depth = depth + depth[up]
            up = up[up]
            self.ups.append(up)
        self.depth = depth + depth[up]  # every chain is shorter than n <= 2^len(ups) links

    def contains(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Per pair k: whether vehicle ``a[k]`` is on the chain of leaders of vehicle ``b[k]`` (``b[k]`` is queued
        behind it, directly or through other cars): ``b``'s leader at ``a``'s depth is ``a``."""
        d = self.depth[b] - self.depth[a]
        x = b.copy()
        on = d > 0
        # the levels that some pair's depth difference needs (the higher bits of every d are 0)
        for k in range(int(d.max()).bit_length() if on.any() else 0):
            x = np.where(on & ((d >> k) & 1).astype(bool), self.ups[k][x], x)
        return on & (x == a)


def footprint_watch(snap: dict[str, np.ndarray], vid: np.ndarray, n_worlds: int, ignored: np.ndarray | None = None,
                    pairs: tuple[np.ndarray, np.ndarray] | None = None, chains: LeaderChains | None = None,
                    freed: np.ndarray | None = None, ignoring: np.ndarray | None = None,
                    granted: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The last line of defence: per vehicle of ``snap`` (:meth:`TrafficSim.snapshot` of the active vehicles,
    world ascending), the bumper gap (m, +inf: none) and speed along its heading (m/s) of a car of its world whose
    footprint, grown by :data:`WATCH_MARGIN`, would touch its own within :data:`WATCH_HORIZON` s at constant
    velocities, where it is the one behind: the other lies further ahead along its heading than it lies along the
    other's (ties: the younger vehicle, larger id). The route tables order vehicles everywhere they know of; this
    catches the places they miss (two lines that touch without a shared lanelet or a conflict zone). Cars flagged in
    ``ignored`` are no obstacle here to the cars flagged in ``ignoring`` (default: every car) whose route has a
    conflict zone with theirs (``granted``: an [R, R] table over ``snap["route"]``; default: every pair), nor is a car to the
    cars on its chain of leaders (``chains``: the vehicles' :class:`LeaderChains`): the route tables put it behind
    them, and yielding
    to it would close a cycle (two lines that converge before a shared exit, the follower's footprint projected
    ahead of its leader's). Cars flagged in ``freed`` (the oldest car of a leader cycle, which drives on without its
    leader: :func:`leader_cycle_breakers`) watch every car, their old leader included. ``pairs``: the vehicles'
    :func:`_same_world_pairs`, when the caller has them."""
    n = len(vid)
    gap, v_seen = np.full(n, np.inf), np.zeros(n)
    if n < 2:
        return gap, v_seen
    ii, jj = pairs if pairs is not None else _same_world_pairs(snap["world"], snap["world"], n_worlds)
    x, y = snap["x"], snap["y"]
    near = (ii != jj) & (np.maximum(np.abs(x[ii] - x[jj]), np.abs(y[ii] - y[jj])) < WATCH_RANGE)
    if ignored is not None:
        skip = ignored[jj] & (True if ignoring is None else ignoring[ii])
        if granted is not None:  # the grant orders only cars of routes with a conflict zone between them
            skip &= granted[snap["route"][ii], snap["route"][jj]]
        near &= ~skip
    ii, jj = ii[near], jj[near]
    if chains is not None:
        mine = ~chains.contains(ii, jj)  # j queued behind i is i's follower, not its obstacle
        if freed is not None:
            mine |= freed[ii]
        ii, jj = ii[mine], jj[mine]
    if not len(ii):
        return gap, v_seen
    p = np.column_stack([x, y])
    vel = np.column_stack([snap["vx"], snap["vy"]])
    h = np.column_stack([np.cos(snap["psi"]), np.sin(snap["psi"])])
    d = p[jj] - p[ii]
    ahead_i = (h[ii] * d).sum(axis=1)  # how far j lies ahead of i along i's heading (m)
    ahead_j = -(h[jj] * d).sum(axis=1)
    behind = (ahead_i > ahead_j) | ((ahead_i == ahead_j) & (vid[ii] > vid[jj]))
    ii, jj, d, ahead_i = ii[behind], jj[behind], d[behind], ahead_i[behind]
    half = np.column_stack([0.5 * snap["length"] + WATCH_MARGIN[0], 0.5 * snap["width"] + WATCH_MARGIN[1]])
    # Cheap first: the circles round the two footprints must meet within the horizon (closest approach of
    # the relative motion d + tau dv, tau in [0, horizon]).
    dv = vel[jj] - vel[ii]
    tau = np.clip(-(d * dv).sum(axis=1) / np.maximum((dv * dv).sum(axis=1), 1e-9), 0.0, WATCH_HORIZON[-1])
    radius = np.hypot(half[:, 0], half[:, 1])
    meet = np.hypot(*(d + tau[:, None] * dv).T) < radius[ii] + radius[jj]
    ii, jj, ahead_i = ii[meet], jj[meet], ahead_i[meet]
    if not len(ii):
        return gap, v_seen
    # One separating-axis test for every pair at every time of the horizon.
    taus = np.repeat(np.asarray(WATCH_HORIZON), len(ii))[:, None]
    i4, j4 = np.tile(ii, len(WATCH_HORIZON)), np.tile(jj, len(WATCH_HORIZON))
    hit = boxes_overlap(p[i4] + taus * vel[i4], snap["psi"][i4], half[i4], p[j4] + taus * vel[j4], snap["psi"][j4], half[j4])
    touch = hit.reshape(len(WATCH_HORIZON), len(ii)).any(axis=0)
    ii, jj, ahead_i = ii[touch], jj[touch], ahead_i[touch]
    g = ahead_i - 0.5 * (snap["length"][ii] + snap["length"][jj])
    vj = np.maximum((h[ii] * vel[jj]).sum(axis=1), 0.0)
    np.minimum.at(gap, ii, g)
    first = g == gap[ii]
    v_seen[ii[first]] = vj[first]
    return gap, v_seen


def cluster_spans(tab: RouteTables, route: np.ndarray, c: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The span of conflict clusters that cars entering cluster ``c`` of their ``route`` enter as one, given the
    room each needs to stand (``length``, m: its length and jam gap): successive clusters closer than that plus a
    :data:`CONFLICT_MARGIN` on each side are joined, so a car never stops between them, partly inside one. Returns
    per car the index of the span's last cluster, and whether cluster ``c`` is joined to the one before it (the car
    is inside a span it was granted)."""
    need = length + 2.0 * CONFLICT_MARGIN
    gaps = tab.cluster_gap[route]  # [n, C], +inf after each route's last cluster
    k = np.arange(gaps.shape[1])
    # the span ends at the first cluster from c with room after it (there is one: the last column is +inf)
    last = np.argmax((gaps >= need[:, None]) & (k[None, :] >= c[:, None]), axis=1)
    prev = np.where(c > 0, gaps[np.arange(len(c)), np.maximum(c - 1, 0)], np.inf)
    return last, prev < need


def conflict_grant(tab: RouteTables, cfg: SimConfig, veh: Vehicles, n_worlds: int, idx: np.ndarray, g: VehicleGroup,
                   gap: np.ndarray, v_l: np.ndarray, pairs: tuple[np.ndarray, np.ndarray] | None = None,
                   chains: LeaderChains | None = None) -> np.ndarray:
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
      to go (not queued behind a slow leader, not standing at its own wait point) would reach the
      zone within ``accept_gap`` s, and
      (4) no claimant of a conflicting zone that precedes it is granted. Precedence among
      claimants is first to arrive (latched by :meth:`_latch_arrivals`), ties to the smaller
      vehicle id: a strict total order, so the greedy grant in that order is well defined and
      the first claimant of every conflict group whose exit has room always goes;
    * clusters that a car cannot stand between (:func:`cluster_spans`) are one span for it: it claims the zones
      of the whole span at once, needs room beyond its last cluster, and once inside holds the rest of it;
    * a claimant that is not granted holds nothing: it neither blocks others nor keeps a place;
    * a holder queued behind the claimant (the claimant is on its chain of leaders:
      ``chains``, the vehicles' :class:`LeaderChains`, and the holder is queued or slower than
      :data:`CONFLICT_MIN_SPEED`) cannot clear the zone before the claimant moves, so it does not hold the claimant
      back: waiting for it would close a cycle (on a long zone of two converged lines, a queue that leaves one
      cluster and backs up to the next). The footprint watch still keeps the two apart. A holder on that chain
      that moves on by itself clears the zone, and holds it.

    A queued car (exit blocked) waits before the cluster, never inside it, so queues never
    reach into an intersection and cannot close a cycle through it. ``pairs``: the group's
    :func:`_same_world_pairs`, when the caller has them.
    """
    t, cfg = tab, cfg
    n = len(g.s)
    wait = np.full(n, np.inf)
    if not n or not t.zone:
        return wait
    c = veh.arrive_c[idx]
    has = c >= 0
    front, rear = g.s + 0.5 * g.L, g.s - 0.5 * g.L
    c0 = np.maximum(c, 0)
    last, inside_span = cluster_spans(t, g.r, c0, g.L + veh.s0[idx])
    entry = np.where(has, t.cluster_start[g.r, c0], np.inf)
    #: entry (m) of the span's last cluster: the zones whose cluster entry lies in entry .. span are the car's
    span = np.where(has, t.cluster_start[g.r, last], -np.inf)
    exit_ = np.where(has, t.cluster_end[g.r, last], 0.0)
    to_stop = entry - CONFLICT_MARGIN - front
    # A car inside a span (past the stop point of an earlier cluster of it) was granted the whole span.
    committed = has & ((to_stop < g.v**2 / (2.0 * COMMIT_DECEL)) | inside_span)
    claimant = has & ~committed & (to_stop < APPROACH_DIST)
    queued = (gap < veh.s0[idx] + QUEUE_GAP) & (v_l < BOX_LEADER_SPEED)
    # Standing at the stop point of its own cluster (last step's wait): not about to reach anything.
    stalled = np.isfinite(g.zone_stop) & (g.v < CONFLICT_MIN_SPEED)
    room = np.where(has, gap - (exit_ + CONFLICT_MARGIN - front) - g.L - 1.0, np.inf)
    ring = has & t.cluster_ring[g.r, c0]
    box_ok = ring | (v_l >= BOX_LEADER_SPEED) | (room >= 0.0)
    ii, jj = pairs if pairs is not None else _same_world_pairs(g.w, g.w, n_worlds)
    rr = t.pair_index(g.r[ii], g.r[jj])
    keep = np.flatnonzero(t.by_pair(t.has_zone, rr) & (ii != jj) & claimant[ii])
    ii, jj, rr = ii[keep], jj[keep], rr[keep]
    entry_i, entry_j, span_i, span_j = entry[ii], entry[jj], span[ii], span[jj]
    behind = chains.contains(ii, jj) if chains is not None else None
    fj, rj, vj = front[jj], rear[jj], g.v[jj]
    blocked = np.zeros(len(ii), dtype=bool)  # by a holder or a priority vehicle
    contend = np.zeros(len(ii), dtype=bool)  # both claim conflicting zones of their next clusters
    for z in t.zone:
        ea = t.by_pair(z["ea"], rr)
        mine = np.isfinite(ea) & (ea >= entry_i) & (ea <= span_i)
        if not mine.any():
            continue
        b0, b1, eb, prio = (t.by_pair(z[k], rr) for k in ("b0", "b1", "eb", "prio"))
        theirs = (eb >= entry_j) & (eb <= span_j)  # the zone is in j's next span
        holds = mine & (((fj >= eb - CONFLICT_MARGIN) & (rj <= b1 + CONFLICT_MARGIN)) | (committed[jj] & theirs))
        if behind is not None:
            holds &= ~(behind & (queued[jj] | (vj < CONFLICT_MIN_SPEED)))
        eta_j = (b0 - fj) / np.maximum(vj, CONFLICT_MIN_SPEED)
        priority = mine & (prio < 0) & (fj < b0) & (eta_j < cfg.accept_gap) & ~queued[jj] & ~stalled[jj]
        blocked |= holds | priority
        contend |= mine & (prio == 0) & claimant[jj] & theirs
    free = claimant & box_ok
    np.logical_and.at(free, ii, ~blocked)
    # Greedy grant in precedence order, in parallel rounds: a free claimant is granted once every
    # contender that precedes it is decided and none of those is granted.
    sel = np.flatnonzero(contend & free[jj])
    ci, cj = ii[sel], jj[sel]
    ti, tj = veh.arrive_t[idx[ci]], veh.arrive_t[idx[cj]]
    first = (tj < ti) | ((tj == ti) & (veh.vid[idx[cj]] < veh.vid[idx[ci]]))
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
        tables: RouteTables | None = None,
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
        # Route choice per (world, entry): a shuffled deck of the entry's routes, dealt in turn and shuffled anew
        # once dealt out, so that every route of an entry is driven as often as the others, not only on average.
        self.deck = np.zeros((self.n_worlds, len(entries), self.entry_routes.shape[1]), dtype=np.int64)
        self.deck_pos = np.zeros((self.n_worlds, len(entries)), dtype=np.int64)
        self.veh = Vehicles.empty(self.n_worlds * self.cap)
        self.n_spawned = 0  # vehicle ids are unique over all worlds, increasing with spawn time
        #: :meth:`snapshot` of every active vehicle in the current state, once taken (None: not yet, or stale); the
        #: next step's footprint watch reuses the frame that the output took
        self._snapshot: dict[str, np.ndarray] | None = None

    def _active_group(self) -> tuple[np.ndarray, VehicleGroup]:
        idx = np.flatnonzero(self.veh.active)
        veh = self.veh
        return idx, VehicleGroup(idx // self.cap, veh.s[idx], veh.route[idx], veh.length[idx], veh.v[idx], veh.waiting[idx],
                                 veh.zone_stop[idx])

    def _latch_arrivals(self, idx: np.ndarray) -> None:
        """Update each active vehicle's next conflict cluster and its latched arrival time there.

        The next cluster is the first one on the route whose stop point (``CONFLICT_MARGIN`` m
        before its entry) is still ahead of the vehicle's front bumper. Once the front is within
        :data:`APPROACH_DIST` of it, the vehicle's arrival time is fixed at ``now + distance /
        max(v, CONFLICT_MIN_SPEED)`` (s) and kept until the vehicle passes the stop point: the
        first-to-arrive order at a cluster never changes afterwards.
        """
        t = self.tab
        r, s, v, L = self.veh.route[idx], self.veh.s[idx], self.veh.v[idx], self.veh.length[idx]
        start = t.cluster_start[r]
        ahead = np.isfinite(start) & (start - CONFLICT_MARGIN > (s + 0.5 * L)[:, None])
        c = np.where(ahead.any(axis=1), np.argmax(ahead, axis=1), -1)
        changed = c != self.veh.arrive_c[idx]
        self.veh.arrive_c[idx] = c
        self.veh.arrive_t[idx] = np.where(changed, np.inf, self.veh.arrive_t[idx])
        dist = np.where(c >= 0, start[np.arange(len(c)), np.maximum(c, 0)], np.inf) - CONFLICT_MARGIN - (s + 0.5 * L)
        latch = ~np.isfinite(self.veh.arrive_t[idx]) & (dist < APPROACH_DIST)
        eta = self.time + np.maximum(dist, 0.0) / np.maximum(v, CONFLICT_MIN_SPEED)
        self.veh.arrive_t[idx] = np.where(latch, eta, self.veh.arrive_t[idx])

    def step(self) -> None:
        """Advance all vehicles by ``DT``, remove those past their exit, admit arrivals."""
        cfg, t = self.cfg, self.tab
        idx, grp = self._active_group()
        snap = self.snapshot() if len(idx) else None
        self._snapshot = None  # the state changes below
        if len(idx):
            r, s, v, L = grp.r, grp.s, grp.v, grp.L
            pairs = _same_world_pairs(grp.w, grp.w, self.n_worlds)  # all three rules below look at them
            gap, v_l, hard_gap, waiting, lead, merge_dist = leaders(self.tab, self.cfg, self.n_worlds, grp, grp, pairs, snap)
            # A closed chain of leaders (each projected just ahead of the next at merges) would stand for ever:
            # its oldest car drives on without its leader (the footprint watch below still stops it short of a car).
            free = leader_cycle_breakers(lead, self.veh.vid[idx])
            gap, v_l, lead = np.where(free, np.inf, gap), np.where(free, 0.0, v_l), np.where(free, -1, lead)
            hard_gap = np.where(free, np.inf, hard_gap)  # the projected leader's 0.3 m would hold it as firmly
            a_l = np.where(lead >= 0, self.veh.acc[idx[np.maximum(lead, 0)]], 0.0)
            self._latch_arrivals(idx)
            chains = LeaderChains(lead)
            zone_wait = conflict_grant(self.tab, self.cfg, self.veh, self.n_worlds, idx, grp, gap, v_l, pairs, chains)
            yielding = zone_wait < gap
            gap, v_l = np.where(yielding, zone_wait, gap), np.where(yielding, 0.0, v_l)
            a_l = np.where(yielding, 0.0, a_l)
            hard_gap = np.minimum(hard_gap, zone_wait + 0.3)
            # What the driver sees: a car about to touch its footprint (a situation the route tables miss).
            # A car standing at a wait point is left to the grant that stops it there (yielding to it from inside a
            # cluster could hold both for ever).
            # Only a car inside a conflict cluster ignores them, and only those of routes it has a conflict zone with:
            # one outside (a car drifting sideways into a narrowing where another waits), or one passing a car that
            # waits for a third (EP0: beside a car standing at its cluster, lines 2 m apart), has no grant to order
            # the two.
            parked = (v < WATCH_MIN_SPEED) & (np.isfinite(self.veh.zone_stop[idx]) | self.veh.waiting[idx])
            seen_gap, seen_v = footprint_watch(snap, self.veh.vid[idx], self.n_worlds, parked, pairs, chains, free,
                                               t.in_cluster(r, s, L), t.has_zone)
            seen = seen_gap < gap
            gap, v_l, a_l = np.where(seen, seen_gap, gap), np.where(seen, seen_v, v_l), np.where(seen, 0.0, a_l)
            yielding = yielding | seen
            stop_s = t.stops[r, self.veh.next_stop[idx]]
            stop_gap = stop_s - (s + 0.5 * L)
            a, T, s0 = self.veh.a[idx], self.veh.T[idx], self.veh.s0[idx]
            fi, fw = t.index(r, s)
            env = t.lerp(t.env, fi, fw)
            v0 = np.maximum(np.minimum(self.veh.v0f[idx] * t.lerp(t.limit, fi, fw), env), 0.5)
            # The leader (or the wait point) through the enhanced IDM; the stop line is a standing obstacle
            # approached to within STOP_LINE_GAP.
            acc_lead = idm_acceleration(v, v0, a, T, cfg.comfortable_decel, cfg.max_decel, [(gap, v_l, s0)])
            # The heuristic's calm is for a vehicle leader at a safe distance (closer than s0 / 2 the plain IDM
            # brakes) and for a wait point (a yield or a conflict cluster: a standing obstacle).
            calm = ((lead >= 0) & (gap > 0.5 * s0)) | yielding | waiting
            acc_lead = np.where(calm, enhanced_idm(acc_lead, v, a, gap, v_l, a_l, cfg.comfortable_decel), acc_lead)
            # Closer than that to a virtual leader while still more than MERGE_BRAKE_ROOM m before the hard zone of
            # the shared run, the driver brakes no harder than it takes to match the leader's speed before the gap
            # is gone, or to stop hard_zone m before the run, and at least comfortably: a car that merges just ahead
            # and drives away is no reason for full braking metres before the merge (the hard limit and the
            # footprint watch still stop the follower short of a car).
            room = merge_dist - cfg.hard_zone
            closing = np.maximum(v - (v_l + np.minimum(a_l, 0.0)), 0.0)
            need_gap = np.where(gap > 0.0, closing**2 / (2.0 * np.maximum(gap, 0.1)), np.inf)
            need = np.maximum(cfg.comfortable_decel, np.minimum(need_gap, v**2 / (2.0 * np.maximum(room, 0.1))))
            early = (lead >= 0) & ~calm & (room > MERGE_BRAKE_ROOM)
            acc_lead = np.where(early, np.maximum(acc_lead, -need), acc_lead)
            acc_stop = idm_acceleration(v, v0, a, T, cfg.comfortable_decel, cfg.max_decel,
                                        [(stop_gap, np.zeros_like(v), STOP_LINE_GAP)])
            acc = np.clip(np.minimum(acc_lead, acc_stop), -cfg.max_decel, a)
            v_new = np.clip(v + acc * DT, 0.0, env)
            ds = 0.5 * (v + v_new) * DT
            # Hard limit (a safety net; rare): never closer than 0.3 m behind a vehicle already on
            # the shared lanelets, never past the stop line; but no car brakes harder than EMERGENCY_DECEL (a
            # limit that appears at once, a leader that was beside the car and is now ahead, is approached at that).
            hard = np.minimum(np.maximum(hard_gap - 0.3, 0.0), np.where(np.isfinite(stop_gap), np.maximum(stop_gap, 0.0), np.inf))
            v_min = np.maximum(v - EMERGENCY_DECEL * DT, 0.0)
            ds_min = np.where(v_min > 0.0, 0.5 * (v + v_min) * DT, v**2 / (2.0 * EMERGENCY_DECEL))
            clamp = ds > hard
            ds = np.where(clamp, np.minimum(np.maximum(hard, ds_min), ds), ds)
            v_new = np.where(clamp, np.clip(2.0 * ds / DT - v, v_min, v_new), v_new)
            # All-way stops: standing still close to the line for stop_dwell releases it.
            at_line = np.isfinite(stop_gap) & (stop_gap < STOP_LINE_GAP + 1.0) & (v_new < 0.2)
            timer = np.where(at_line, self.veh.stop_timer[idx] + DT, self.veh.stop_timer[idx])
            done = timer >= cfg.stop_dwell
            self.veh.next_stop[idx] += done
            self.veh.stop_timer[idx] = np.where(done, 0.0, timer)
            self.veh.s[idx] = s + ds
            self.veh.v[idx] = v_new
            self.veh.acc[idx] = (v_new - v) / DT
            self.veh.waiting[idx] = waiting
            self.veh.zone_stop[idx] = np.where(yielding, s + 0.5 * L + zone_wait, np.inf)
            self.veh.active[idx] = self.veh.s[idx] < t.length[r]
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
            decks, pos = self.deck.reshape(-1, self.deck.shape[2]), self.deck_pos.reshape(-1)
            fresh = need[pos[need] == 0]
            if len(fresh):
                keys = rng.random((len(fresh), decks.shape[1]))
                keys[np.arange(decks.shape[1])[None, :] >= self.entry_nroutes[fresh % due.shape[1]][:, None]] = np.inf
                decks[fresh] = np.argsort(keys, axis=1, kind="stable")
            pick = decks[need, pos[need]]
            pos[need] = (pos[need] + 1) % self.entry_nroutes[e]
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
        new = VehicleGroup(wd, np.full(n, -0.01), route, length, v)
        gap, v_l, _, waiting, *_ = leaders(self.tab, self.cfg, self.n_worlds, new, act)
        # Short: closer than the IDM's desired gap (its closing term with the smallest a), so that no newcomer
        # brakes harder than comfortably at once.
        closing = v * np.maximum(v - v_l, 0.0) / (2.0 * np.sqrt(cfg.max_accel[0] * cfg.comfortable_decel))
        short = gap < s0 + v * T + closing
        v = np.where(short, np.minimum(np.minimum(v, v_l), np.sqrt(2.0 * cfg.comfortable_decel * np.maximum(gap - s0, 0.0))), v)
        ok = ~((gap < s0 + v * T) | (gap < s0))
        # The newcomer as a leader: it must not appear closer than s0 + v T ahead of anyone
        # (e.g. as a virtual leader projected onto a route it merges into).
        arriving = np.zeros(self.n_worlds, dtype=bool)
        arriving[wd] = True
        sub = np.flatnonzero(arriving[act.w])
        if len(sub):
            fol = idx[sub]
            g_back, *_ = leaders(self.tab, self.cfg, self.n_worlds, 
                VehicleGroup(act.w[sub], act.s[sub], act.r[sub], act.L[sub], act.v[sub]),
                VehicleGroup(wd, np.zeros(n), route, length, v, waiting),
            )
            bad = g_back < self.veh.s0[fol] + self.veh.v[fol] * self.veh.T[fol]
            ok[np.isin(wd, fol[bad] // self.cap)] = False
        ok &= ~self._spawn_blocked(wd, route, length, v)
        blocks = self.veh.active.reshape(self.n_worlds, self.cap)[wd]
        ok &= ~blocks.all(axis=1)
        slot = wd * self.cap + blocks.argmin(axis=1)
        self.next_arrival[wd[~ok], ed[~ok]] = self.time + SPAWN_RETRY_S  # blocked: try again later
        if not ok.any():
            return
        slot, m = slot[ok], int(ok.sum())
        self.pending_route[wd[ok], ed[ok]] = -1
        self.next_arrival[wd[ok], ed[ok]] = self.time + rng.exponential(1.0 / cfg.arrival_rate, m)
        self.veh.active[slot], self.veh.waiting[slot], self.veh.zone_stop[slot] = True, waiting[ok], np.inf
        self.veh.vid[slot] = self.n_spawned + np.arange(m)
        self.n_spawned += m
        self.veh.route[slot], self.veh.s[slot], self.veh.v[slot], self.veh.acc[slot] = route[ok], 0.0, v[ok], 0.0
        self.veh.next_stop[slot], self.veh.stop_timer[slot] = 0, 0.0
        self.veh.arrive_c[slot], self.veh.arrive_t[slot] = -1, np.inf
        self.veh.v0f[slot], self.veh.a[slot], self.veh.T[slot], self.veh.s0[slot] = v0f[ok], rng.uniform(*cfg.max_accel, m), T[ok], s0[ok]
        self.veh.length[slot], self.veh.width[slot] = length[ok], rng.uniform(*cfg.width, m)
        self.veh.lat_amp[slot] = rng.uniform(0.3, 1.0, (m, 2)) * cfg.lateral_amplitude
        self.veh.lat_k[slot] = 2.0 * np.pi / rng.uniform(40.0, 160.0, (m, 2))
        self.veh.lat_ph[slot] = rng.uniform(0.0, 2.0 * np.pi, (m, 2))
        self.veh.cut_share[slot] = rng.uniform(0.0, 1.0, m)
        self.veh.lane_pref[slot] = rng.uniform(-1.0, 1.0, m)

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
        rr, sj = t.pair_index(route[ii], act.r[jj]), act.s[jj]
        near = (sj >= t.by_pair(t.spawn_lo, rr)) & (sj <= t.by_pair(t.spawn_hi, rr))
        first = t.cluster_start[route, 0]
        inside = first - CONFLICT_MARGIN - 0.5 * length < v**2 / (2.0 * COMMIT_DECEL)
        fj, rj = sj + 0.5 * act.L[jj], sj - 0.5 * act.L[jj]
        for z in t.zone:
            ea, eb, b1 = (t.by_pair(z[k], rr) for k in ("ea", "eb", "b1"))
            near |= inside[ii] & (ea == first[ii]) & (fj >= eb - CONFLICT_MARGIN - APPROACH_DIST) & (rj <= b1 + CONFLICT_MARGIN)
        blocked = np.zeros(len(wd), dtype=bool)
        np.logical_or.at(blocked, ii, near)
        return blocked

    # ---------------------------------------------------------------- output
    def snapshot(self, idx: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Active vehicles now (or the slots ``idx``, ascending): world, id, route (index into the network's
        routes), x, y (m), vx, vy (m/s), psi (rad), length, width (m). Every active vehicle's is computed once per
        state (read-only: the next step reads it too)."""
        if idx is None:
            if self._snapshot is None:
                self._snapshot = self._frame(np.flatnonzero(self.veh.active))
            return self._snapshot
        return self._frame(idx)

    def _frame(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        t = self.tab
        r, s, v = self.veh.route[idx], self.veh.s[idx], self.veh.v[idx]
        fi, fw = t.index(r, s)
        px, py = t.lerp(t.x, fi, fw), t.lerp(t.y, fi, fw)
        th = t.lerp(t.heading, fi, fw)
        # the offset's normal: that of the smoothed heading (its cos / sin interpolated: no wrap at +-pi)
        ns, nc = t.lerp(t.offset_sin, fi, fw), t.lerp(t.offset_cos, fi, fw)
        norm = np.hypot(ns, nc)
        ns, nc, kappa = ns / norm, nc / norm, t.lerp(t.offset_curv, fi, fw)
        amp, k, ph = self.veh.lat_amp[idx], self.veh.lat_k[idx], self.veh.lat_ph[idx]
        arg = k * s[:, None] + ph
        # The driver's own line: a share u of the room to one side (the car's side LATERAL_CLEARANCE m inside the
        # bound, the sinusoids included), blended with the curve-cutting line by 1 - |u|.
        u = self.veh.lane_pref[idx]
        margin = 0.5 * self.veh.width[idx] + LATERAL_CLEARANCE + amp.sum(axis=1)
        left = u >= 0.0
        # The room's positive part, rounded off over ROOM_SOFTNESS m so that the line's slope stays continuous.
        excess = np.where(left, t.lerp(t.room_left, fi, fw), t.lerp(t.room_right, fi, fw)) - margin
        root = np.sqrt(excess**2 + ROOM_SOFTNESS**2)
        room = 0.5 * (excess + root)
        room_slope = 0.5 * (1.0 + excess / root) * np.where(left, t.lerp(t.room_left_slope, fi, fw),
                                                            t.lerp(t.room_right_slope, fi, fw))
        f = self.veh.cut_share[idx] * (1.0 - np.abs(u))
        d = (amp * np.sin(arg)).sum(axis=1) + f * t.lerp(t.cut, fi, fw) + u * room
        dd = (amp * k * np.cos(arg)).sum(axis=1) + f * t.lerp(t.cut_slope, fi, fw) + u * room_slope
        # Direction of motion of the offset path p + d n (n the smoothed normal, turning at kappa):
        # t + d' n - kappa d t_smoothed.
        ux = np.cos(th) - dd * ns - kappa * d * nc
        uy = np.sin(th) + dd * nc - kappa * d * ns
        return {
            "world": idx // self.cap,
            "vid": self.veh.vid[idx],
            "route": r,
            "x": px - d * ns,
            "y": py + d * nc,
            "vx": v * ux,
            "vy": v * uy,
            "psi": np.arctan2(uy, ux),
            "length": self.veh.length[idx],
            "width": self.veh.width[idx],
        }
