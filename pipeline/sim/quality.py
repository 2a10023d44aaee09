"""Quality measures of INTERACTION-format tracks (simulated or real), shared by tests and benchmarks.

* :func:`overlap_share`: share of frames (case, frame) in which two cars' oriented footprints
  overlap (separating-axis test on boxes shrunk to ``shrink`` of length and width);
* :func:`yaw_rate_stats`: percentiles of the yaw rate and of its frame-to-frame change;
* :func:`stopped_share_by_quarter`: share of standing cars per quarter of the cases (a growing jam);
* :func:`flow_by_quarter`: the cars' summed speed per frame, per quarter of the cases (gridlock: it falls to 0);
* :func:`lanelet_coverage`: which lanelets on an entry-exit route of the routing graph carry traffic;
* :func:`lateral_spread`: how far the cars spread over the width of the wide lanelets;
* :func:`braking_shares`: share of steps that brake at 4 or 5.5 m/s^2 or more.

Input frames have the INTERACTION columns (``case_id, track_id, frame_id, x, y, vx, vy, psi_rad,
length, width``; map frame, metres, m/s, radians, frames 0.1 s apart).
"""
from __future__ import annotations

import lanelet2
import numpy as np
import polars as pl
from matplotlib.path import Path as MplPath
from scipy.spatial import cKDTree

from pipeline.sim.geometry import boxes_overlap
from pipeline.sim.routes import DIRECTION_SPLIT, vehicle_rules

FRAME_DT = 0.1  #: INTERACTION frame interval (s)


def _frame_groups(df: pl.DataFrame) -> tuple[pl.DataFrame, np.ndarray, np.ndarray]:
    """Rows sorted by (case, frame, track) and the index pairs (i < j) of rows in the same frame."""
    d = df.sort("case_id", "frame_id", "track_id")
    key = d.select(pl.struct("case_id", "frame_id").rank("dense")).to_series().to_numpy().astype(np.int64)
    start = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
    size = np.diff(np.append(start, len(key)))
    # For each row: the rows after it in its frame.
    row_size = np.repeat(size, size)
    row_pos = np.arange(len(key)) - np.repeat(start, size)
    after = row_size - row_pos - 1
    ii = np.repeat(np.arange(len(key)), after)
    jj = ii + 1 + (np.arange(len(ii)) - np.repeat(np.cumsum(after) - after, after))
    return d, ii, jj


def overlapping_frames(df: pl.DataFrame, shrink: float = 0.9) -> pl.DataFrame:
    """(case_id, frame_id) of every frame with two overlapping car footprints (shrunk by ``shrink``)."""
    d, ii, jj = _frame_groups(df)
    xy = d.select("x", "y").to_numpy()
    psi = d["psi_rad"].to_numpy()
    half = 0.5 * shrink * d.select("length", "width").to_numpy()
    hit = boxes_overlap(xy[ii], psi[ii], half[ii], xy[jj], psi[jj], half[jj]) if len(ii) else np.zeros(0, bool)
    rows = d[ii[hit]].select("case_id", "frame_id").unique(maintain_order=True)
    return rows


def overlap_share(df: pl.DataFrame, shrink: float = 0.9) -> float:
    """Share of frames (case, frame) holding two cars whose footprints overlap (0..1)."""
    n_frames = df.select("case_id", "frame_id").n_unique()
    return len(overlapping_frames(df, shrink)) / max(n_frames, 1)


def _quarter_means(per_case: np.ndarray) -> list[float]:
    """Mean of ``per_case`` (one value per case, in case-id order) over each quarter of the cases (0.0 for a quarter
    without cases)."""
    k = len(per_case)
    return [float(per_case[i * k // 4 : (i + 1) * k // 4].mean()) if (i + 1) * k // 4 > i * k // 4 else 0.0 for i in range(4)]


def stopped_share_by_quarter(df: pl.DataFrame, max_speed: float = 0.3) -> list[float]:
    """Share (0..1) of car rows slower than ``max_speed`` (m/s) in each quarter of the cases, in
    case-id order (a split's cases follow simulated time): a jam that grows over a run (gridlock)
    shows as rising quarters. Cases are weighted equally within a quarter."""
    per_case = (
        df.with_columns(slow=(pl.col("vx") ** 2 + pl.col("vy") ** 2) < max_speed**2)
        .group_by("case_id")
        .agg(pl.col("slow").mean())
        .sort("case_id")["slow"]
        .to_numpy()
    )
    return _quarter_means(per_case)


def flow_by_quarter(df: pl.DataFrame) -> list[float]:
    """Summed speed of all cars per frame (vehicle-m/s: the distance the traffic covers per second) averaged over
    each quarter of the cases, in case-id order. Where arrivals exceed what a junction serves, queues grow and
    :func:`stopped_share_by_quarter` rises, but the flow holds at the junction's capacity; in a gridlock it falls
    towards 0. Cases are weighted equally within a quarter."""
    per_case = (
        df.with_columns(speed=(pl.col("vx") ** 2 + pl.col("vy") ** 2).sqrt())
        .group_by("case_id")
        .agg(pl.col("speed").sum() / pl.col("frame_id").n_unique())
        .sort("case_id")["speed"]
        .to_numpy()
    )
    return _quarter_means(per_case)


def yaw_rates(df: pl.DataFrame, min_speed: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Yaw rates (rad/s) between consecutive frames of each track, and their frame-to-frame change
    (rad/s per frame), over frames where the car moves faster than ``min_speed`` (m/s)."""
    d = df.sort("case_id", "track_id", "frame_id")
    track = d.select(pl.struct("case_id", "track_id").rank("dense")).to_series().to_numpy()
    psi = d["psi_rad"].to_numpy()
    speed = np.hypot(d["vx"].to_numpy(), d["vy"].to_numpy())
    same = (track[1:] == track[:-1]) & (speed[1:] > min_speed) & (speed[:-1] > min_speed)
    rate = np.angle(np.exp(1j * np.diff(psi))) / FRAME_DT
    same2 = same[1:] & same[:-1]
    change = np.abs(np.diff(rate))[same2]
    return np.abs(rate[same]), change


def yaw_rate_stats(df: pl.DataFrame) -> dict[str, float]:
    """p50/p99/max of |yaw rate| (deg/s) and p99/max of its frame-to-frame change (deg/s per frame)."""
    rate, change = yaw_rates(df)
    deg = np.degrees
    return {
        "yaw_rate_p50": float(deg(np.percentile(rate, 50))),
        "yaw_rate_p99": float(deg(np.percentile(rate, 99))),
        "yaw_rate_max": float(deg(rate.max())),
        "yaw_change_p99": float(deg(np.percentile(change, 99))),
        "yaw_change_max": float(deg(change.max())),
    }


def route_lanelets(lmap: lanelet2.core.LaneletMap, scenario: str) -> list[lanelet2.core.ConstLanelet]:
    """Lanelets on some entry-to-exit path of the routing graph (lane changes allowed), sorted by
    id; on the shared ZS map only those of the scenario's travel direction (:data:`DIRECTION_SPLIT`)."""
    graph = lanelet2.routing.RoutingGraph(lmap, vehicle_rules())
    lls = sorted(lmap.laneletLayer, key=lambda ll: ll.id)
    entries = [ll for ll in lls if len(graph.previous(ll)) == 0]
    exits = [ll for ll in lls if len(graph.following(ll)) == 0]
    fwd = {ll.id for e in entries for ll in graph.reachableSet(e, 1e9, 0, True)}
    bwd = {ll.id for x in exits for ll in graph.reachableSetTowards(x, 1e9, 0, True)}
    keep = [ll for ll in lls if ll.id in fwd and ll.id in bwd]
    sign = DIRECTION_SPLIT.get(scenario)
    if sign is not None:
        keep = [ll for ll in keep if np.sign(np.cos(_mean_heading(ll))) == sign]
    return keep


def _mean_heading(ll: lanelet2.core.ConstLanelet) -> float:
    c = np.array([(p.x, p.y) for p in ll.centerline])
    d = np.diff(c, axis=0)
    return float(np.arctan2(d[:, 1].sum(), d[:, 0].sum()))


def _lanelet_candidates(
    xy: np.ndarray, psi: np.ndarray, lanelets: list[lanelet2.core.ConstLanelet], max_heading_diff: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every (position, lanelet) pair where the lanelet's polygon holds the position (``xy`` [N, 2] m) and the heading
    (``psi`` rad) is within ``max_heading_diff`` of the local centreline direction: the position's index, the
    lanelet's index in ``lanelets``, the distance to its centreline (m) and the signed lateral offset from it (m, +
    left of the driving direction), sorted by position, then lanelet."""
    frame, lane, dist, offset = [], [], [], []
    for k, ll in enumerate(lanelets):
        poly = np.array([(p.x, p.y) for p in ll.polygon2d()])
        lo, hi = poly.min(0), poly.max(0)
        box = np.flatnonzero(((xy >= lo) & (xy <= hi)).all(1))
        inside = box[MplPath(poly).contains_points(xy[box])]
        if not len(inside):
            continue
        c = np.array([(p.x, p.y) for p in ll.centerline])
        seg = np.diff(c, axis=0)
        seg_len2 = np.maximum((seg**2).sum(1), 1e-12)
        rel = xy[inside, None, :] - c[None, :-1]
        t = np.clip((rel * seg[None]).sum(-1) / seg_len2, 0.0, 1.0)
        d = np.hypot(*(rel - t[..., None] * seg[None]).transpose(2, 0, 1))
        near = np.argmin(d, axis=1)
        seg_dir = np.arctan2(seg[:, 1], seg[:, 0])[near]
        ok = np.abs(np.angle(np.exp(1j * (psi[inside] - seg_dir)))) < max_heading_diff
        rows = np.arange(len(inside))
        side = np.sign(seg[near, 0] * rel[rows, near, 1] - seg[near, 1] * rel[rows, near, 0])
        frame.append(inside[ok])
        lane.append(np.full(int(ok.sum()), k))
        dist.append(d[rows, near][ok])
        offset.append((side * d[rows, near])[ok])
    if not frame:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
    frame, lane, dist, offset = (np.concatenate(a) for a in (frame, lane, dist, offset))
    order = np.lexsort((lane, frame))
    return frame[order], lane[order].astype(np.int64), dist[order], offset[order]


def _first_per_frame(n: int, frame: np.ndarray, order: np.ndarray, lane: np.ndarray,
                     offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per position 0..n-1, the lane and offset of its first candidate in ``order`` (-1 and nan: none)."""
    best_ll, best_off = np.full(n, -1, dtype=np.int64), np.full(n, np.nan)
    f = frame[order]
    first = order[np.concatenate([[True], f[1:] != f[:-1]])] if len(f) else order
    best_ll[frame[first]], best_off[frame[first]] = lane[first], offset[first]
    return best_ll, best_off


def _assign_lanelets(
    xy: np.ndarray, psi: np.ndarray, lanelets: list[lanelet2.core.ConstLanelet], max_heading_diff: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per position (``xy`` [N, 2] m, heading ``psi`` rad): the index in ``lanelets`` of the lanelet it drives on
    (-1: none) and its signed lateral offset from that lanelet's centreline (m, + left of the driving direction).

    Among the lanelets whose polygon holds the position with the heading within ``max_heading_diff`` of the
    local centreline direction (:func:`_lanelet_candidates`), the one whose centreline is nearest (overlapping
    intersection lanelets go to the one driven; ties: the first in ``lanelets``)."""
    frame, lane, dist, offset = _lanelet_candidates(xy, psi, lanelets, max_heading_diff)
    return _first_per_frame(len(xy), frame, np.lexsort((lane, dist, frame)), lane, offset)


def _assign_on_track_paths(
    df: pl.DataFrame, lmap: lanelet2.core.LaneletMap, lanelets: list[lanelet2.core.ConstLanelet],
    max_heading_diff: float = np.pi / 4,
) -> tuple[np.ndarray, np.ndarray]:
    """Like :func:`_assign_lanelets` for the frames of ``df``, but a frame that lies in several overlapping lanelets
    goes to one on its track's path, if any. The path: lanelet2's shortest route (lane changes allowed) from a
    lanelet that holds the track's first frame to one that holds its last, the shortest such route among every
    pair of them (a car drives one path; a lanelet it merely overlaps at either end leads it there by a detour or
    not at all). The nearest centreline alone cuts a lanelet's side that faces an overlapping neighbour (a
    diverging lane, a ring's entry): a car there is nearer the neighbour's centreline, though it drives on its own
    lanelet."""
    xy, psi = df.select("x", "y").to_numpy(), df["psi_rad"].to_numpy()
    frame, lane, dist, offset = _lanelet_candidates(xy, psi, lanelets, max_heading_diff)
    track = df.select(pl.struct("case_id", "track_id").rank("dense")).to_series().to_numpy() - 1
    n_tracks = int(track.max()) + 1 if len(track) else 0
    # each track's first and last frame that some lanelet holds
    has = np.zeros(len(xy), dtype=bool)
    has[frame] = True
    by_time = np.lexsort((df["frame_id"].to_numpy(), track))
    seen = by_time[has[by_time]]
    on = track[seen]
    first_frame, last_frame = np.full(n_tracks, -1, dtype=np.int64), np.full(n_tracks, -1, dtype=np.int64)
    first, last = np.unique(on, return_index=True)[1], len(on) - 1 - np.unique(on[::-1], return_index=True)[1]
    first_frame[on[first]], last_frame[on[last]] = seen[first], seen[last]
    starts, counts = np.unique(frame, return_index=True)[1], np.bincount(frame, minlength=len(xy))
    slot = np.full(len(xy), -1, dtype=np.int64)
    slot[frame[starts]] = starts

    def lanes_at(f: int) -> tuple[int, ...]:
        return tuple(lane[slot[f]: slot[f] + counts[f]]) if f >= 0 else ()

    graph = lanelet2.routing.RoutingGraph(lmap, vehicle_rules())
    index = {ll.id: k for k, ll in enumerate(lanelets)}
    length = [lanelet2.geometry.length2d(ll) for ll in lanelets]
    routes: dict[tuple[int, int], tuple[float, list[int]]] = {}

    def route(a: int, b: int) -> tuple[float, list[int]]:
        if (a, b) not in routes:
            path = [lanelets[a]] if a == b else graph.shortestPath(lanelets[a], lanelets[b], 0, True)
            ids = [index[ll.id] for ll in path if ll.id in index] if path is not None else []
            routes[a, b] = (sum(length[k] for k in ids) if ids else np.inf, ids)
        return routes[a, b]

    ends: dict[tuple[tuple[int, ...], tuple[int, ...]], int] = {}
    path_of_track = np.zeros(n_tracks, dtype=np.int64)
    paths: list[list[int]] = []
    for t in range(n_tracks):
        key = (lanes_at(int(first_frame[t])), lanes_at(int(last_frame[t])))
        if key not in ends:
            best = min((route(a, b) for a in key[0] for b in key[1]), key=lambda r: r[0], default=(np.inf, []))
            ends[key] = len(paths)
            paths.append(best[1])
        path_of_track[t] = ends[key]
    on_path = np.zeros((len(paths), len(lanelets)), dtype=bool)
    for p, ids in enumerate(paths):
        on_path[p, ids] = True
    off_path = ~on_path[path_of_track[track[frame]], lane]
    return _first_per_frame(len(xy), frame, np.lexsort((lane, dist, off_path, frame)), lane, offset)


def lanelet_track_counts(
    df: pl.DataFrame,
    lanelets: list[lanelet2.core.ConstLanelet],
    max_heading_diff: float = np.pi / 4,
    every: int = 1,
    min_samples: int = 3,
) -> dict[int, int]:
    """Number of distinct tracks per lanelet id that drive on it.

    Every ``every``-th frame of a track is assigned to the lanelet it drives on (:func:`_assign_lanelets`).
    A track counts for a lanelet with at least ``min_samples`` assigned frames."""
    d = df.filter(pl.col("frame_id") % every == 0)
    track = d.select(pl.struct("case_id", "track_id").rank("dense")).to_series().to_numpy()
    best_ll, _ = _assign_lanelets(d.select("x", "y").to_numpy(), d["psi_rad"].to_numpy(), lanelets, max_heading_diff)
    out = {}
    for k, ll in enumerate(lanelets):
        tr, n = np.unique(track[best_ll == k], return_counts=True)
        out[ll.id] = int((n >= min_samples).sum())
    return out


def lanelet_width(ll: lanelet2.core.ConstLanelet, step: float = 0.5) -> float:
    """Median drivable width of a lanelet (m): left-bound to right-bound distance through its centreline points."""
    def dense(ls: lanelet2.core.ConstLineString3d) -> np.ndarray:
        pts = np.array([(p.x, p.y) for p in ls])
        cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
        u = np.append(np.arange(0.0, cum[-1], step), cum[-1])
        return np.column_stack([np.interp(u, cum, pts[:, 0]), np.interp(u, cum, pts[:, 1])])

    centre = dense(ll.centerline)
    left, _ = cKDTree(dense(ll.leftBound)).query(centre)
    right, _ = cKDTree(dense(ll.rightBound)).query(centre)
    return float(np.median(left + right))


#: Lanelets wider than this (m) are ones a driver may use the width of: :func:`lateral_spread` measures them.
WIDE_LANELET = 5.0
#: The width (m) of a car, taken off a lanelet's width in :func:`lateral_spread`'s target.
CAR_WIDTH = 2.0


def lateral_spread(df: pl.DataFrame, lmap: lanelet2.core.LaneletMap, scenario: str, min_width: float = WIDE_LANELET,
                   min_frames: int = 200) -> dict[int, dict[str, float]]:
    """How the cars spread over the width of each route lanelet wider than ``min_width`` m (:func:`route_lanelets`,
    :func:`lanelet_width`) that holds at least ``min_frames`` frames: its width, the 5th-95th percentile range
    ``spread`` of the cars' lateral offsets from its centreline (m; a frame in overlapping lanelets counts for the
    one on its track's path, :func:`_assign_on_track_paths`) and ``share`` = spread / (width -
    :data:`CAR_WIDTH`), the part of the room a car's centre has that the traffic uses (real drivers in a
    two-lane-wide ring: well over half)."""
    lanelets = route_lanelets(lmap, scenario)
    widths = {ll.id: lanelet_width(ll) for ll in lanelets}
    if not any(width > min_width for width in widths.values()):
        return {}
    best_ll, offset = _assign_on_track_paths(df, lmap, lanelets)
    out = {}
    for k, ll in enumerate(lanelets):
        if widths[ll.id] <= min_width:
            continue
        mine = offset[best_ll == k]
        if len(mine) < min_frames:
            continue
        width = widths[ll.id]
        p5, p95 = np.percentile(mine, [5, 95])
        out[ll.id] = {"width": width, "spread": float(p95 - p5), "share": float((p95 - p5) / (width - CAR_WIDTH)),
                      "frames": int(len(mine))}
    return out


def braking_shares(df: pl.DataFrame, thresholds: tuple[float, ...] = (4.0, 5.5)) -> dict[float, float]:
    """Share (0..1) of the steps between consecutive frames of a track that decelerate at ``threshold`` m/s^2 or
    more, per threshold (speed: the norm of (vx, vy))."""
    d = df.sort("case_id", "track_id", "frame_id")
    track = d.select(pl.struct("case_id", "track_id").rank("dense")).to_series().to_numpy()
    frame = d["frame_id"].to_numpy()
    speed = np.hypot(d["vx"].to_numpy(), d["vy"].to_numpy())
    same = (track[1:] == track[:-1]) & (np.diff(frame) == 1)
    decel = -np.diff(speed)[same] / FRAME_DT
    return {t: float((decel >= t).mean()) if len(decel) else 0.0 for t in thresholds}


#: Lanelets shorter than this (m) are connector stubs (lane-change and split joints, 0.1-1.4 m on
#: these maps) that a car crosses between two frames; :func:`lanelet_coverage` leaves them out.
MIN_COVERAGE_LENGTH = 2.0


def lanelet_coverage(df: pl.DataFrame, lmap: lanelet2.core.LaneletMap, scenario: str, min_tracks: int = 1) -> dict[str, object]:
    """Share of :func:`route_lanelets` (at least :data:`MIN_COVERAGE_LENGTH` m long) with at least
    ``min_tracks`` tracks on them, and the ids without."""
    lls = [ll for ll in route_lanelets(lmap, scenario) if lanelet2.geometry.length2d(ll) >= MIN_COVERAGE_LENGTH]
    counts = lanelet_track_counts(df, lls)
    empty = sorted(lid for lid, n in counts.items() if n < min_tracks)
    return {"share": 1.0 - len(empty) / max(len(lls), 1), "n_lanelets": len(lls), "empty": empty, "counts": counts}
