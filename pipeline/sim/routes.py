"""Routes through a lanelet2 map for the traffic simulator.

Everything here is derived from the map with lanelet2 (German vehicle traffic rules):

* **entries** are lanelets without a predecessor in the ``RoutingGraph`` (``graph.previous``
  empty), **exits** are lanelets without a successor (``graph.following`` empty);
* a **route** is ``graph.shortestPath(entry, exit)`` for every connected (entry, exit)
  pair; it may contain lane changes (consecutive lanelets related ``Left``/``Right``);
* the route's driving line is the concatenation of the lanelet centrelines (lanelet2's
  ``centerline``), resampled every ``DS`` metres; a lane change is a smooth (smoothstep)
  blend between the centreline of the lane left and that of the lane joined, over a
  window of ``LANE_CHANGE_LENGTH`` metres centred on the lateral transition; the line is then a
  cubic smoothing spline (curvature-continuous, :func:`smooth_line`) so that the vertices of
  centrelines built from few points do not show as heading kinks;
* **speed limits** come from ``traffic_rules.speedLimit(lanelet)`` (the maps'
  ``speed_limit`` regulatory elements; km/h in lanelet2, m/s here);
* **stop lines** are the ref lines of ``all_way_stop`` regulatory elements (MA, EP0),
  located on each route where the line crosses the route's driving line.

Frames and units: the map frame of :func:`pipeline.data.maps.load_map` (x east, y north, metres);
arc length ``s`` in metres along a route's driving line; headings in radians, counter-clockwise
from +x; speeds in m/s; curvature in 1/m.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import lanelet2
import numpy as np
from lanelet2.routing import RelationType
from matplotlib.path import Path as MplPath
from scipy.spatial import cKDTree
from scipy.interpolate import BSpline
from scipy.ndimage import maximum_filter1d, minimum_filter1d
from scipy.linalg import solve_banded
from lanelet2.traffic_rules import Locations, Participants

#: Spacing of the resampled driving lines (m).
DS = 0.25
#: Shortest wavelength (m) of the curve-cutting line (:func:`cut_offset`): longer than the curves.
CUT_WAVELENGTH = 45.0
#: Largest lateral offset of the curve-cutting line from the driving line (m).
CUT_MAX = 1.5
#: Clearance kept between a car's side (half width ``VEHICLE_HALF_WIDTH``) and the lanelet bound (m).
CUT_CLEARANCE = 0.9
VEHICLE_HALF_WIDTH = 1.05  #: half of the widest simulated car (m)
#: Length of the blend window of a lane change (m).
LANE_CHANGE_LENGTH = 24.0
#: Shortest wavelength (m) that the smoothing spline of a driving line keeps (shorter wiggles,
#: such as the vertices of centrelines built from a few points, are smoothed away).
SMOOTH_WAVELENGTH = 12.0
#: Spacing of the points the smoothing splines are fitted to (m).
SMOOTH_FIT_STEP = 0.5
#: Half-width of the moving average applied to the curvature before speed capping (m).
CURVATURE_SMOOTH_HALF_WIDTH = 3.0
#: Window of the peak curvature used for speed capping (m); see :func:`peak_curvature`.
PEAK_CURVATURE_WINDOW = 1.0

#: Scenarios that share one map and are split by travel direction: scenario -> (cos sign of
#: the route's mean heading). ZS0's targets drive west on the northern carriageway
#: (psi ~ pi), ZS2's east on the southern one (psi ~ 0).
DIRECTION_SPLIT: dict[str, int] = {"DR_CHN_Merging_ZS0": -1, "DR_CHN_Merging_ZS2": +1}


@dataclass(frozen=True)
class Route:
    """One entry-to-exit route with its resampled driving line.

    Arrays are sampled at ``s = i * DS`` for ``i = 0 .. len(xy) - 1``.
    """

    entry: int  #: lanelet id of the entry lanelet
    exit: int  #: lanelet id of the exit lanelet
    lanelets: tuple[int, ...]  #: lanelet ids in path order (lane changes included)
    xy: np.ndarray  #: [P, 2] float64, driving line in the map frame (m)
    heading: np.ndarray  #: [P] float64, tangent direction (rad, unwrapped)
    curvature: np.ndarray  #: [P] float64, signed curvature (1/m), smoothed
    speed_limit: np.ndarray  #: [P] float64, legal limit (m/s)
    lanelet_ranges: tuple[tuple[int, float, float], ...]  #: (lanelet id, s_start, s_end) in m
    stop_s: np.ndarray  #: [K] float64, sorted arc lengths of all-way-stop lines on the route (m)
    #: [P] float64, lateral offset (m, + left of the driving line) of the curve-cutting line that a
    #: driver who uses the whole width of the lanelets takes; see :func:`cut_offset`
    cut: np.ndarray = field(default_factory=lambda: np.zeros(0))
    #: [P] float64 each, distance (m) from the driving line to the nearest left / right bound of the path's
    #: lanelets, smoothed (:func:`lateral_room`): the room a driver's own lateral line has on either side
    room_left: np.ndarray = field(default_factory=lambda: np.zeros(0))
    room_right: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def length(self) -> float:
        """Arc length of the driving line (m)."""
        return float((len(self.xy) - 1) * DS)

    @property
    def mean_heading(self) -> float:
        """Direction of the mean unit tangent (rad, in (-pi, pi])."""
        return float(np.arctan2(np.sin(self.heading).mean(), np.cos(self.heading).mean()))


@dataclass
class RoadNetwork:
    """Entries, exits and routes of one map (after any direction split)."""

    entries: tuple[int, ...]  #: entry lanelet ids (all of the map's, sorted)
    exits: tuple[int, ...]  #: exit lanelet ids (all of the map's, sorted)
    routes: list[Route] = field(default_factory=list)
    #: (yielding lanelet id, right-of-way lanelet id) pairs of the map's ``right_of_way`` elements
    yields: frozenset[tuple[int, int]] = frozenset()
    #: (lanelet id, lanelet id) pairs, both orders, that the routing graph reports as conflicting
    #: (``RoutingGraph.conflicting``: their areas overlap, e.g. crossing paths in an intersection)
    conflicts: frozenset[tuple[int, int]] = frozenset()
    #: ids of lanelets on a cycle of the successor graph (roundabout rings): circulating traffic
    ring: frozenset[int] = frozenset()


def ring_lanelets(lmap: lanelet2.core.LaneletMap, graph: lanelet2.routing.RoutingGraph) -> frozenset[int]:
    """Ids of the lanelets that lie on a cycle of successors (no lane changes): roundabout rings."""
    out = set()
    for ll in lmap.laneletLayer:
        reach = {x.id for f in graph.following(ll) for x in graph.reachableSet(f, 1e9, 0, False)}
        if ll.id in reach:
            out.add(ll.id)
    return frozenset(out)


def conflicting_pairs(lmap: lanelet2.core.LaneletMap, graph: lanelet2.routing.RoutingGraph) -> frozenset[tuple[int, int]]:
    """Lanelet id pairs (both orders) that ``graph.conflicting`` reports for the map's lanelets."""
    out = set()
    for ll in lmap.laneletLayer:
        for other in graph.conflicting(ll):
            out |= {(ll.id, other.id), (other.id, ll.id)}
    return frozenset(out)


def right_of_way_pairs(lmap: lanelet2.core.LaneletMap) -> frozenset[tuple[int, int]]:
    """(yield lanelet, right-of-way lanelet) id pairs of all ``right_of_way`` regulatory elements."""
    out = set()
    for reg in lmap.regulatoryElementLayer:
        if reg.attributes["subtype"] == "right_of_way":
            for y in reg.yieldLanelets():
                for r in reg.rightOfWayLanelets():
                    out.add((y.id, r.id))
    return frozenset(out)


def vehicle_rules() -> lanelet2.traffic_rules.TrafficRules:
    """German traffic rules for vehicles (the rules DESIGN's route counts were found with)."""
    return lanelet2.traffic_rules.create(Locations.Germany, Participants.Vehicle)


def entries_and_exits(
    lmap: lanelet2.core.LaneletMap, graph: lanelet2.routing.RoutingGraph
) -> tuple[list[lanelet2.core.ConstLanelet], list[lanelet2.core.ConstLanelet]]:
    """Lanelets without predecessor (entries) and without successor (exits), sorted by id."""
    lls = sorted(lmap.laneletLayer, key=lambda ll: ll.id)
    entries = [ll for ll in lls if len(graph.previous(ll)) == 0]
    exits = [ll for ll in lls if len(graph.following(ll)) == 0]
    return entries, exits


def lanelet_paths(lmap: lanelet2.core.LaneletMap) -> list[list[lanelet2.core.ConstLanelet]]:
    """Shortest lanelet path (lane changes allowed) of every connected (entry, exit) pair."""
    rules = vehicle_rules()
    graph = lanelet2.routing.RoutingGraph(lmap, rules)
    entries, exits = entries_and_exits(lmap, graph)
    paths = []
    for a in entries:
        for b in exits:
            path = graph.shortestPath(a, b)
            if path is not None:
                paths.append(list(path))
    return paths


def _polyline(ls: lanelet2.core.ConstLineString3d) -> np.ndarray:
    return np.array([(p.x, p.y) for p in ls], dtype=np.float64)


def _resample(xy: np.ndarray, step: float) -> tuple[np.ndarray, float]:
    """Points every ``step`` m along a polyline (last point kept exactly); returns (points, length)."""
    seg = np.hypot(*np.diff(xy, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-9])
    xy = xy[keep]
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    length = float(cum[-1])
    u = np.append(np.arange(0.0, length, step), length) if length > 0 else np.array([0.0])
    return np.column_stack([np.interp(u, cum, xy[:, 0]), np.interp(u, cum, xy[:, 1])]), length


class BoundSamples:
    """Lanelet bounds resampled every ``DS`` m (:func:`_resample`), each once per road network: its routes share
    their lanelets' bounds (a line string is its id and direction within one map)."""

    def __init__(self) -> None:
        self._samples: dict[tuple[int, bool], np.ndarray] = {}

    def __call__(self, bound: lanelet2.core.ConstLineString3d) -> np.ndarray:
        key = (bound.id, bound.inverted())
        if key not in self._samples:
            self._samples[key] = _resample(_polyline(bound), DS)[0]
        return self._samples[key]


def _moving_average(a: np.ndarray, half: int) -> np.ndarray:
    """Centred moving average along axis 0 with edge padding (keeps the ends in place)."""
    if half <= 0 or len(a) < 3:
        return a.copy()
    k = 2 * half + 1
    pad = [(half, half)] + [(0, 0)] * (a.ndim - 1)
    ap = np.pad(a, pad, mode="edge")
    c = np.cumsum(ap, axis=0)
    c = np.concatenate([np.zeros((1,) + a.shape[1:]), c], axis=0)
    return (c[k:] - c[:-k]) / k


#: half window (m) of the heading average that lateral offsets are taken normal to
OFFSET_SMOOTHING = 3.0


def smooth_heading(heading: np.ndarray) -> np.ndarray:
    """``heading`` (rad, one per ``DS`` m) averaged as unit vectors over +-:data:`OFFSET_SMOOTHING` m: a car's
    lateral offset is taken along its normal."""
    u = _moving_average(np.column_stack([np.cos(heading), np.sin(heading)]), int(round(OFFSET_SMOOTHING / DS)))
    return np.arctan2(u[:, 1], u[:, 0])


class _Track:
    """A lane-change-free run of successive lanelets, placed at parameter ``start`` (m)."""

    def __init__(self, lanelets: list[lanelet2.core.ConstLanelet], start: float) -> None:
        pts = np.concatenate([_polyline(ll.centerline) for ll in lanelets])
        self.xy, self.length = _resample(pts, DS / 4)
        self.start = start
        self.cum = np.arange(len(self.xy)) * (DS / 4)
        self.cum[-1] = self.length
        lens = [lanelet2.geometry.length2d(ll) for ll in lanelets]
        edges = np.concatenate([[0.0], np.cumsum(lens)]) * (self.length / max(sum(lens), 1e-9))
        self.ranges = [(ll.id, start + edges[i], start + edges[i + 1]) for i, ll in enumerate(lanelets)]

    def arc_length_beside(self, point: np.ndarray) -> float:
        """Arc length (m, from the track's own start) of its line's sample nearest to ``point`` ([2], m)."""
        return float(self.cum[np.argmin(np.hypot(*(self.xy - point).T))])

    def at(self, s: np.ndarray) -> np.ndarray:
        """Points at parameters ``s`` (m); linear extrapolation along the end tangents."""
        u = s - self.start
        out = np.column_stack([np.interp(u, self.cum, self.xy[:, 0]), np.interp(u, self.cum, self.xy[:, 1])])
        if len(self.xy) >= 2:
            t0 = self.xy[1] - self.xy[0]
            t1 = self.xy[-1] - self.xy[-2]
            t0 = t0 / max(np.hypot(*t0), 1e-9)
            t1 = t1 / max(np.hypot(*t1), 1e-9)
            lo, hi = u < 0, u > self.length
            out[lo] = self.xy[0] + u[lo, None] * t0
            out[hi] = self.xy[-1] + (u[hi, None] - self.length) * t1
        return out


def _divided_difference_coefficients(windows: np.ndarray) -> np.ndarray:
    """[m, p] coefficients of the divided difference over each row of ``windows`` ([m, p], distinct abscissas):
    ``1 / prod_{k != i} (x_i - x_k)``, the product taken in order of k (scipy's ``_coeff_of_divided_diff``, per row)."""
    out = np.empty(windows.shape)
    for i in range(windows.shape[1]):
        pp = np.ones(len(windows))
        for k in range(windows.shape[1]):
            if k != i:
                pp *= windows[:, i] - windows[:, k]
        out[:, i] = 1.0 / pp
    return out


def smoothing_spline(x: np.ndarray, y: np.ndarray, lam: float) -> BSpline:
    """The cubic smoothing spline of ``y`` ([n, ...], n >= 5) over ascending knots ``x`` ([n]) with unit weights and
    penalty ``lam``: scipy's ``make_smoothing_spline(x, y, lam=lam)`` (scipy 1.17), the same floating-point
    operations in the same order, with its penalty matrix built for all knots at once instead of in a Python loop
    per knot (scipy's loop was half the time of a road network's build) and the design matrix read densely.
    ``tests/test_routes.py`` checks equality bit for bit."""
    x = np.ascontiguousarray(x, dtype=float)
    y = np.ascontiguousarray(y, dtype=float)
    n = len(x)
    t = np.r_[[x[0]] * 3, x, [x[-1]] * 3]
    shape1 = y.shape[1:]
    y = y.reshape((n, -1))
    # design matrix in the natural-spline basis (scipy's equations (2.1.7))
    xb = BSpline.design_matrix(x, t, 3).toarray()  # its stored values, indexed without scipy.sparse's overhead
    X = np.zeros((5, n))
    k = np.arange(n - 4)
    for i in range(1, 4):
        X[i, 2:-2] = xb[i + k, 3 + k]
    X[1, 1] = xb[0, 0]
    X[2, :2] = ((x[2] + x[1] - 2 * x[0]) * xb[0, 0], xb[1, 1] + xb[1, 2])
    X[3, :2] = ((x[2] - x[0]) * xb[1, 1], xb[2, 2])
    X[1, -2:] = (xb[-3, -3], (x[-1] - x[-3]) * xb[-2, -2])
    X[2, -2:] = (xb[-2, -3] + xb[-2, -2], (2 * x[-1] - x[-2] - x[-3]) * xb[-1, -1])
    X[3, -2] = xb[-1, -1]
    # penalty matrix (unit weights)
    wE = np.zeros((5, n))
    wE[2:, 0] = _divided_difference_coefficients(x[None, :3])[0]
    wE[1:, 1] = _divided_difference_coefficients(x[None, :4])[0]
    wE[:, 2:n - 2] = ((x[4:] - x[:-4])[:, None] * _divided_difference_coefficients(
        np.lib.stride_tricks.sliding_window_view(x, 5))).T
    wE[:-1, -2] = -_divided_difference_coefficients(x[None, -4:])[0]
    wE[:-2, -1] = _divided_difference_coefficients(x[None, -3:])[0]
    wE *= 6
    c = solve_banded((2, 2), X + lam * wE, y)
    c = c.reshape((n, *shape1))
    c0, c1, cm0, cm1 = c[0:1], c[1:2], c[-1:-2:-1], c[-2:-3:-1]
    # back to the B-spline basis (scipy's equations (2.2.10))
    coef = np.r_[c0 * (t[5] + t[4] - 2 * t[3]) + c1, c0 * (t[5] - t[3]) + c1, c[1:-1],
                 cm0 * (t[-4] - t[-6]) + cm1, cm0 * (2 * t[-4] - t[-5] - t[-6]) + cm1]
    return BSpline.construct_fast(t, coef, 3, axis=0)


def smooth_line(xy: np.ndarray, wavelength: float) -> np.ndarray:
    """Cubic smoothing spline (curvature-continuous) through a densely sampled polyline, evaluated
    at its samples; wiggles shorter than ``wavelength`` (m) are damped.

    The spline is fitted to points every ``SMOOTH_FIT_STEP`` m of arc length (the polyline's
    samples in between add nothing but cost); its penalty weight follows from the transfer
    function ``1 / (1 + lam h w^4)`` being 1/2 at ``w = 2 pi / wavelength`` (``h`` the fit step).
    """
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    regular = np.arange(0.0, cum[-1] - 0.5 * SMOOTH_FIT_STEP, SMOOTH_FIT_STEP)
    knots = np.append(regular, cum[-1])  # no two knots closer than half a step
    if len(knots) < 5:
        return xy.copy()
    fit = np.column_stack([np.interp(knots, cum, xy[:, k]) for k in range(2)])
    lam = (wavelength / (2.0 * np.pi)) ** 4 / SMOOTH_FIT_STEP
    return smoothing_spline(knots, fit, lam)(cum)  # x and y in one fit (one banded solve, two columns)


def cut_offset(line: np.ndarray, heading: np.ndarray, path: list[lanelet2.core.ConstLanelet],
               bounds: BoundSamples | None = None) -> np.ndarray:
    """Lateral offset (m, + left) from ``line`` (sampled every ``DS`` m, headings in rad) to the
    line a driver takes who cuts the curves within the lanelets' width.

    The cutting line is a smoothing spline of wavelength :data:`CUT_WAVELENGTH` through ``line``;
    its offset is clipped to the room left between the car's side and the nearest bound of the
    path's lanelets (less :data:`CUT_CLEARANCE`) and to :data:`CUT_MAX`, then smoothed so that
    its slope stays continuous. On ordinary lanes the room is a few decimetres; on wide lanelets
    (roundabout rings, wide turns) it is up to ``CUT_MAX``. ``bounds``: the network's resampled bounds, if shared.
    """
    if len(line) < 5:
        return np.zeros(len(line))
    normal = np.column_stack([-np.sin(heading), np.cos(heading)])
    wide = smooth_line(line, CUT_WAVELENGTH)
    offset = ((wide - line) * normal).sum(axis=1)
    bounds = BoundSamples() if bounds is None else bounds
    room_to_bound, _ = cKDTree(np.concatenate([bounds(b) for ll in path for b in (ll.leftBound, ll.rightBound)])).query(line)
    room = np.clip(np.minimum(room_to_bound - VEHICLE_HALF_WIDTH - CUT_CLEARANCE, CUT_MAX), 0.0, None)
    # The room shrinks smoothly (a minimum filter, then averaging) so the clipped offset stays smooth.
    room = _shrink_smoothly(room)
    return _moving_average(np.clip(offset, -room, room), int(round(4.0 / DS)))


def _shrink_smoothly(room: np.ndarray, half_width: float = 4.0) -> np.ndarray:
    """``room`` (per ``DS`` sample) shrunk smoothly: a minimum filter over +-``half_width`` m, then a moving average
    over as much, so that an offset bounded by it changes smoothly and never exceeds the raw room nearby."""
    half = int(round(half_width / DS))
    return _moving_average(minimum_filter1d(room, 2 * half + 1, mode="nearest"), half)


def lateral_room(line: np.ndarray, heading: np.ndarray, path: list[lanelet2.core.ConstLanelet],
                 graph: lanelet2.routing.RoutingGraph, bounds: BoundSamples | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Distance (m) from each sample of ``line`` (every ``DS`` m, headings in rad) to the nearest point on its left
    and on its right of the bounds of the path's lanelets and of the lanelets that merge into or diverge from the
    path (their traffic drives alongside; their bound points inside the path's own lanelets are no limit), made
    smooth and never above itself (:func:`_slope_limited_smooth`). On a lane change the line
    crosses a bound, so the room there falls to about zero and drivers return to the line. ``bounds``: the
    network's resampled bounds, if shared."""
    if len(line) < 5:
        return np.zeros(len(line)), np.zeros(len(line))
    ids = {ll.id for ll in path}
    beside = {p.id: p for nxt in path[1:] for p in graph.previous(nxt) if p.id not in ids}
    beside |= {f.id: f for ll in path[:-1] for f in graph.following(ll) if f.id not in ids}
    # The side of a bound point: along the normal that lateral offsets take (:func:`smooth_heading`), so that one
    # sharp kink of the driving line does not swap the sides of the points beside it.
    smooth = smooth_heading(heading)
    normal = np.column_stack([-np.sin(smooth), np.cos(smooth)])
    bounds = BoundSamples() if bounds is None else bounds
    if beside:
        # A neighbour's bound points that lie inside the path's own lanelets (an entry's bounds reaching into a
        # ring, a merging lane's across the lanelet it joins) are no limit: that area is the path's own road.
        pts = np.concatenate([bounds(b) for ll in beside.values() for b in (ll.leftBound, ll.rightBound)])
        inside = np.zeros(len(pts), dtype=bool)
        for ll in path:
            outline = np.concatenate([bounds(ll.leftBound), bounds(ll.rightBound)[::-1]])
            inside |= MplPath(outline).contains_points(pts)
        pts = pts[~inside]
    out = []
    for side, sign in (("leftBound", 1.0), ("rightBound", -1.0)):
        own = np.concatenate([bounds(getattr(ll, side)) for ll in path])
        dist, _ = cKDTree(own).query(line)
        if beside and len(pts):
            d, j = cKDTree(pts).query(line)
            on_side = sign * ((pts[j] - line) * normal).sum(axis=1) > 0.0
            dist = np.where(on_side, np.minimum(dist, d), dist)
        out.append(_slope_limited_smooth(dist))
    return out[0], out[1]


#: The fastest a driver's room to one side grows or shrinks along its route (m per m of travel), and the
#: half-width (m) of each of the three moving averages after: together they bound the lateral speed and
#: acceleration of a driver who keeps to a share of its room.
ROOM_SLOPE = 0.25
ROOM_SMOOTHING = 4.0


def _slope_limited(room: np.ndarray) -> np.ndarray:
    """The largest function below ``room`` (per ``DS`` sample, m) whose slope stays within +-:data:`ROOM_SLOPE`."""
    s = np.arange(len(room)) * DS * ROOM_SLOPE
    forward = np.minimum.accumulate(room - s) + s
    backward = (np.minimum.accumulate((room + s)[::-1]) - s[::-1])[::-1]
    return np.minimum(forward, backward)


def _smooth_thrice(a: np.ndarray, half: int) -> np.ndarray:
    for _ in range(3):
        a = _moving_average(a, half)
    return a


def _slope_limited_smooth(room: np.ndarray) -> np.ndarray:
    """``room`` (per ``DS`` sample, m) made smooth and never above itself: a function whose slope stays within
    +-:data:`ROOM_SLOPE`, averaged three times over +-:data:`ROOM_SMOOTHING` m.

    Averaging lifts a slope-limited function only where it bends down (a narrow spot), by at most what it bends
    there. So the slope-limited function is lowered, before the averaging, by that lift's largest value within the
    averages' reach (their average covers the lift at every sample), then slope-limited again: the result is below
    the raw room, and a room that stays wide keeps its whole width."""
    low = _slope_limited(room)
    half = int(round(ROOM_SMOOTHING / DS))
    lift = np.maximum(_smooth_thrice(low, half) - low, 0.0)
    cover = maximum_filter1d(lift, 2 * 3 * half + 1, mode="nearest")  # over the three averages' combined support
    return np.maximum(_smooth_thrice(_slope_limited(low - cover), half), 0.0)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _stop_positions(xy: np.ndarray, lines: list[np.ndarray]) -> list[float]:
    """Arc lengths (m) where a driving line sampled at ``DS`` crosses any of ``lines``."""
    out = []
    for line in lines:
        for a, b in zip(line[:-1], line[1:]):
            # Signed side of each driving-line point w.r.t. the stop-line segment a-b.
            d = b - a
            side = d[0] * (xy[:, 1] - a[1]) - d[1] * (xy[:, 0] - a[0])
            idx = np.nonzero(np.sign(side[:-1]) * np.sign(side[1:]) < 0)[0]
            for i in idx:
                p = xy[i] + (xy[i + 1] - xy[i]) * side[i] / (side[i] - side[i + 1])
                t = float(np.dot(p - a, d) / np.dot(d, d))
                if -0.5 / np.hypot(*d) <= t <= 1.0 + 0.5 / np.hypot(*d):
                    out.append(i * DS + DS * float(side[i] / (side[i] - side[i + 1])))
    return out


def all_way_stop_lines(lmap: lanelet2.core.LaneletMap) -> dict[int, list[np.ndarray]]:
    """Stop lines (ref lines of ``all_way_stop`` elements) per lanelet id, as [n, 2] arrays (m)."""
    out: dict[int, list[np.ndarray]] = {}
    for reg in lmap.regulatoryElementLayer:
        if reg.attributes["subtype"] != "all_way_stop":
            continue
        for ll, line in zip(reg.lanelets(), reg.stopLines()):
            out.setdefault(ll.id, []).append(_polyline(line))
    return out


def build_route(
    path: list[lanelet2.core.ConstLanelet],
    graph: lanelet2.routing.RoutingGraph,
    rules: lanelet2.traffic_rules.TrafficRules,
    stop_lines: dict[int, list[np.ndarray]],
    bounds: BoundSamples | None = None,
) -> Route:
    """Driving line, speed limit and stop lines of one lanelet path (see the module docstring); ``bounds``: the
    network's resampled lanelet bounds, shared by its routes."""
    bounds = BoundSamples() if bounds is None else bounds
    # Split the path into lane-change-free tracks.
    groups: list[list[lanelet2.core.ConstLanelet]] = [[path[0]]]
    for a, b in zip(path[:-1], path[1:]):
        rel = graph.routingRelation(a, b)
        if rel == RelationType.Successor:
            groups[-1].append(b)
        else:
            groups.append([b])
    tracks: list[_Track] = []
    centres: list[float] = []
    for g in groups:
        if not tracks:
            tracks.append(_Track(g, 0.0))
            continue
        prev = tracks[-1]
        # The first lanelet of the new track runs alongside the last lanelet of the previous one: its point beside
        # that lanelet's start lies at p0 (where it began before, as a lane does beside a pocket that opens from it).
        _, p0, p1 = prev.ranges[-1]
        tracks.append(_Track(g, p0 - _Track(g, 0.0).arc_length_beside(prev.at(np.array([p0]))[0])))
        centres.append(0.5 * (p0 + p1))
    total = tracks[-1].start + tracks[-1].length
    n = max(int(np.ceil(total / (DS / 4))), 1)
    s_par = np.linspace(0.0, total, n + 1)
    xy = tracks[0].at(s_par)
    half = LANE_CHANGE_LENGTH / 2
    for k, c in enumerate(centres, start=1):
        lo, hi = max(c - half, 0.0), min(c + half, total)
        w = _smoothstep((s_par - lo) / max(hi - lo, 1e-9))
        xy = xy + w[:, None] * (tracks[k].at(s_par) - tracks[k - 1].at(s_par))
    xy = smooth_line(xy, SMOOTH_WAVELENGTH)
    # Map parameter -> arc length of the final line, then resample at DS.
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    s_of_par = lambda p: float(np.interp(p, s_par, cum))  # noqa: E731
    line, length = _resample(xy, DS)
    # Uniform spacing: drop the final, shorter step.
    npts = int(np.floor(length / DS)) + 1
    line = line[:npts]
    tangent = np.gradient(line, axis=0)
    heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    heading = _moving_average(heading, 2)
    curv = np.gradient(heading) / DS
    curv = _moving_average(curv, int(round(CURVATURE_SMOOTH_HALF_WIDTH / DS)))
    ranges = tuple(
        (lid, s_of_par(a), s_of_par(b)) for t in tracks for (lid, a, b) in t.ranges
    )
    s_grid = np.arange(npts) * DS
    limit = np.full(npts, np.inf)
    for ll in path:
        lim = rules.speedLimit(ll).speedLimit / 3.6
        for lid, a, b in ranges:
            if lid == ll.id:
                m = (s_grid >= a - 1e-6) & (s_grid <= b + 1e-6)
                limit[m] = np.minimum(limit[m], lim)
    limit[~np.isfinite(limit)] = np.nanmin(limit[np.isfinite(limit)])
    lines = [ln for ll in path for ln in stop_lines.get(ll.id, [])]
    stops = np.unique(np.round(np.array(_stop_positions(line, lines), dtype=np.float64), 2))
    room_left, room_right = lateral_room(line, heading, path, graph, bounds)
    return Route(
        entry=path[0].id,
        exit=path[-1].id,
        lanelets=tuple(ll.id for ll in path),
        xy=line,
        heading=heading,
        curvature=curv,
        speed_limit=limit,
        lanelet_ranges=ranges,
        stop_s=stops,
        cut=cut_offset(line, heading, path, bounds),
        room_left=room_left,
        room_right=room_right,
    )


#: An entry lanelet that begins this far (m) or more along the lane beside it is a pocket of that lane (a turn lane
#: that opens beside it): no driver appears in it only to change back at once (:func:`_leaves_a_pocket_at_once`).
POCKET_START = 5.0


def _leaves_a_pocket_at_once(path: list[lanelet2.core.ConstLanelet], graph: lanelet2.routing.RoutingGraph) -> bool:
    """Whether ``path`` begins with a lane change out of its entry lanelet into a lane that runs beside the entry's
    start at least :data:`POCKET_START` m after its own start. Such a car would have driven that lane from its start;
    appearing in the pocket, it cuts across that lane's traffic within metres (the map's entries: lanelets without a
    predecessor)."""
    if len(path) < 2 or graph.routingRelation(path[0], path[1]) == RelationType.Successor:
        return False
    return _Track([path[1]], 0.0).arc_length_beside(_polyline(path[0].centerline)[0]) >= POCKET_START


def build_network(lmap: lanelet2.core.LaneletMap, scenario: str) -> RoadNetwork:
    """All routes of ``lmap``; on the shared ZS map only those of ``scenario``'s direction.

    See :data:`DIRECTION_SPLIT`: a route belongs to ZS0 when the cosine of its mean heading
    is negative (westbound), to ZS2 when positive (eastbound).
    """
    rules = vehicle_rules()
    graph = lanelet2.routing.RoutingGraph(lmap, rules)
    entries, exits = entries_and_exits(lmap, graph)
    stop_lines = all_way_stop_lines(lmap)
    routes = []
    bounds = BoundSamples()
    for a in entries:
        for b in exits:
            path = graph.shortestPath(a, b)
            if path is not None and not _leaves_a_pocket_at_once(list(path), graph):
                routes.append(build_route(list(path), graph, rules, stop_lines, bounds))
    sign = DIRECTION_SPLIT.get(scenario)
    if sign is not None:
        routes = [r for r in routes if np.sign(np.cos(r.mean_heading)) == sign]
    return RoadNetwork(
        entries=tuple(ll.id for ll in entries),
        exits=tuple(ll.id for ll in exits),
        routes=routes,
        yields=right_of_way_pairs(lmap),
        conflicts=conflicting_pairs(lmap, graph),
        ring=ring_lanelets(lmap, graph),
    )


def speed_cap(route: Route, max_lateral_accel: float, comfortable_decel: float) -> np.ndarray:
    """Braking-feasible speed envelope along ``route`` (m/s per sample).

    The local cap is ``min(speed limit, sqrt(a_lat / kappa))`` with ``kappa`` from
    :func:`peak_curvature` (at least ``|curvature|``); the envelope is the
    largest speed from which every later cap is reachable braking at ``comfortable_decel``
    (m/s^2): ``v(s) = min_{s' >= s} sqrt(cap(s')^2 + 2 b (s' - s))``.
    """
    cap = np.minimum(route.speed_limit, np.sqrt(max_lateral_accel / np.maximum(peak_curvature(route), 1e-6)))
    env = cap.copy()
    two_b_ds = 2.0 * comfortable_decel * DS
    for i in range(len(env) - 2, -1, -1):
        env[i] = min(env[i], np.sqrt(env[i + 1] ** 2 + two_b_ds))
    return env


def peak_curvature(route: Route) -> np.ndarray:
    """Curvature magnitude for speed capping (1/m per sample): the larger of the smoothed
    ``|curvature|`` and the heading change over ``PEAK_CURVATURE_WINDOW`` m, maximised over
    +-``PEAK_CURVATURE_WINDOW`` m, so that short kinks where centrelines meet (which the
    smoothed curvature averages away) also limit the speed."""
    h = route.heading
    half = max(int(round(PEAK_CURVATURE_WINDOW / (2 * DS))), 1)
    hp = np.pad(h, half, mode="edge")
    k = np.abs(hp[2 * half :] - hp[: -2 * half]) / (2 * half * DS)
    k = np.maximum(k, np.abs(route.curvature))
    kp = np.pad(k, 2 * half, mode="edge")
    return np.max(np.stack([kp[i : i + len(k)] for i in range(4 * half + 1)]), axis=0)
