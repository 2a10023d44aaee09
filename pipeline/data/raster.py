"""Map rasteriser: each lanelet2 map is rasterised once into a world-frame grid, then rotated
patches are cropped around every sample's target, vectorised over samples.

Channel table (the one place it is defined; ``CHANNEL_NAMES`` lists the same names in order).
All channels are uint8, 0 = nothing / outside the map grid.

==  =====================  ===================================================================
ch  name                   content
==  =====================  ===================================================================
0   drivable               255 inside the union of all (closed) lanelet polygons
1   boundary_solid         255 on lane boundaries of type ``line_thin``/``line_thick`` whose
                           ``subtype`` has no "dashed" (``solid``, ``solid_solid``, none)
2   boundary_dashed        255 on ``line_thin``/``line_thick`` boundaries whose ``subtype``
                           contains "dashed" (``dashed``, ``solid_dashed``, ``dashed_solid``)
3   boundary_road_edge     255 on ``curbstone``, ``road_border``, ``guard_rail``, ``fence``,
                           ``wall`` boundaries
4   boundary_virtual       255 on every other lane boundary (``virtual`` whatever its subtype,
                           ``pedestrian_marking``, untyped)
5   lane_dir_cos           128 + 127 * cos(lane direction - target heading), rounded, inside
                           lanelets; 0 outside
6   lane_dir_sin           128 + 127 * sin(lane direction - target heading), rounded, inside
                           lanelets; 0 outside
==  =====================  ===================================================================

Lane boundaries are the left/right bounds of the lanelets (each line string drawn once); other
line strings of the map (stop lines, traffic signs, ...) are not drawn. A boundary pixel is one
whose centre lies within ``resolution / 2 + world_resolution / 2`` metres of the polyline, i.e.
a line about one crop pixel wide.

Drivable area: a world cell belongs to a lanelet when its centre lies inside the lanelet polygon
(matplotlib ``Path.contains_points``) or the polygon's outline passes through the cell, so points
on a lanelet's edge (e.g. centreline end points at the map border) count as drivable.

Lane direction: at a world pixel inside a lanelet, the direction of the nearest segment of that
lanelet's centreline. Where lanelets overlap (intersections, merges) the stored world field is the
MEAN of the overlapping lanelets' unit direction vectors (not renormalised), so where lanes cross
the encoded vector shrinks towards (0, 0) -> (128, 128). At crop time the world vector is rotated
by ``-origin_psi``: a lane aligned with the target gives (255, 128), an opposite lane (1, 128), a
lane pointing to the target's left (counter-clockwise, world psi + pi/2) gives (128, 255).
For speed the world field is quantised (``WorldRaster.dir_code``: N_ANGLE_BINS = 1024 angle bins,
N_MAG_LEVELS = 15 magnitude levels) and so is the target heading (1024 bins); cropping is then
integer arithmetic plus a lookup table (angle error <= 0.36 degrees, below the uint8 step).

Frames (see ``pipeline.data.frames``): world x east, y north, metres, headings counter-clockwise from
+x. A patch is [C, H, W] with H = round(87 / res) rows along the target's longitudinal axis y and
W = round(46 / res) columns along its lateral axis x (+x to the right of the heading); row i has
centre y = -12 + (i + 0.5) * res (row 0 is behind the target), column j centre x = -23 + (j + 0.5) * res.

Sampling: nearest neighbour. The world grid is built at ``world_resolution = resolution / 2``
(0.5 m for the default 1 m crop), so a crop pixel takes the value of the world cell containing its
centre (position error <= world_resolution / sqrt(2)). The world grid covers the bounding box of all
lanelet points plus a 2 m margin; crop pixels outside it are 0.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import lanelet2
import numpy as np
from matplotlib.path import Path as MplPath

CHANNEL_NAMES: tuple[str, ...] = (
    "drivable",
    "boundary_solid",
    "boundary_dashed",
    "boundary_road_edge",
    "boundary_virtual",
    "lane_dir_cos",
    "lane_dir_sin",
)
N_CHANNELS: int = len(CHANNEL_NAMES)

#: Channels stored as bits of ``WorldRaster.bits``: bit k is channel k.
N_BIT_CHANNELS: int = 5
DRIVABLE, BOUNDARY_SOLID, BOUNDARY_DASHED, BOUNDARY_ROAD_EDGE, BOUNDARY_VIRTUAL = range(N_BIT_CHANNELS)
LANE_DIR_COS, LANE_DIR_SIN = N_BIT_CHANNELS, N_BIT_CHANNELS + 1

#: Patch extent in the target frame, metres: lateral x in [X_MIN, X_MAX], longitudinal y in [Y_MIN, Y_MAX].
X_MIN, X_MAX = -23.0, 23.0
Y_MIN, Y_MAX = -12.0, 75.0

_ROAD_EDGE_TYPES = frozenset({"curbstone", "road_border", "guard_rail", "fence", "wall"})
_PAINTED_TYPES = frozenset({"line_thin", "line_thick"})
_MARGIN_M = 2.0
#: Lane-direction quantisation of ``WorldRaster.dir_code``: angle bins per turn, magnitude levels.
N_ANGLE_BINS: int = 1024
N_MAG_LEVELS: int = 15
_CHUNK = 64  # samples per vectorised block in crop_patches: bounds temporaries, stays cache-friendly


@dataclass(frozen=True)
class WorldRaster:
    """World-frame grids of one map, built once by :func:`rasterise_map`.

    Cell (r, c) covers world x in [x0 + c * world_resolution, x0 + (c + 1) * world_resolution) and
    y in [y0 + r * world_resolution, y0 + (r + 1) * world_resolution) (row index grows northwards).

    Attributes:
        x0, y0: world coordinates (m) of the grid's south-west corner.
        world_resolution: cell size of the world grid (m).
        crop_resolution: the patch resolution (m/pixel) the grid was built for (sets line widths).
        bits: uint8 [Hw, Ww]; bit k set = channel k (k < N_BIT_CHANNELS) on at that cell.
        direction: float32 [Hw, Ww, 2]; mean world unit lane direction (cos, sin); 0 outside lanelets.
        dir_code: uint16 [Hw, Ww]; ``direction`` quantised for cropping: 0 outside lanelets, else
            ``level * 2 * N_ANGLE_BINS + angle_bin`` with ``level`` in 1..N_MAG_LEVELS (magnitude) and
            ``angle_bin`` in 0..N_ANGLE_BINS - 1 (world angle, counter-clockwise from +x).
    """

    x0: float
    y0: float
    world_resolution: float
    crop_resolution: float
    bits: np.ndarray
    direction: np.ndarray
    dir_code: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of the world grid."""
        return self.bits.shape  # type: ignore[return-value]

    def channel(self, k: int) -> np.ndarray:
        """World grid of bit channel ``k`` as bool [Hw, Ww] (for plots and checks)."""
        if not 0 <= k < N_BIT_CHANNELS:
            raise ValueError(f"channel {k} is not a bit channel (0..{N_BIT_CHANNELS - 1})")
        return (self.bits >> k) & 1 == 1

    def cell_index(self, xy_world: np.ndarray) -> np.ndarray:
        """Flat cell index (int64, [...]) of world points ``xy_world[..., 2]`` (m); -1 outside the grid."""
        xy = np.asarray(xy_world, dtype=np.float64)
        if xy.shape[-1:] != (2,):
            raise ValueError(f"xy_world must have shape [..., 2], got {xy.shape}")
        col = np.floor((xy[..., 0] - self.x0) / self.world_resolution)
        row = np.floor((xy[..., 1] - self.y0) / self.world_resolution)
        rows, cols = self.shape
        inside = (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
        return np.where(inside, row * cols + col, -1).astype(np.int64)

    def contains_drivable(self, xy_world: np.ndarray) -> np.ndarray:
        """Bool [...]: whether world points ``xy_world[..., 2]`` (m) lie in the drivable area (channel 0)."""
        idx = self.cell_index(xy_world)
        flat = self.bits.reshape(-1)
        return (idx >= 0) & ((flat[np.maximum(idx, 0)] >> DRIVABLE) & 1 == 1)


def patch_shape(resolution: float) -> tuple[int, int, int]:
    """(C, H, W) of a patch at ``resolution`` m/pixel: (N_CHANNELS, round(87/res), round(46/res))."""
    _check_resolution(resolution)
    return N_CHANNELS, round((Y_MAX - Y_MIN) / resolution), round((X_MAX - X_MIN) / resolution)


def pixel_centres(resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """Local pixel centres (m): ``y`` [H] of the rows and ``x`` [W] of the columns (float64)."""
    _, h, w = patch_shape(resolution)
    return Y_MIN + (np.arange(h) + 0.5) * resolution, X_MIN + (np.arange(w) + 0.5) * resolution


def boundary_channel(attributes: lanelet2.core.AttributeMap) -> int:
    """Channel (1..4) of a lane boundary line string from its lanelet2 ``type`` / ``subtype``."""
    kind = attributes["type"] if "type" in attributes else ""
    subtype = attributes["subtype"] if "subtype" in attributes else ""
    if kind in _ROAD_EDGE_TYPES:
        return BOUNDARY_ROAD_EDGE
    if kind in _PAINTED_TYPES:
        return BOUNDARY_DASHED if "dashed" in subtype else BOUNDARY_SOLID
    return BOUNDARY_VIRTUAL


def rasterise_map(lmap: lanelet2.core.LaneletMap, resolution: float) -> WorldRaster:
    """Rasterise a lanelet2 map (world frame, metres) for patches of ``resolution`` m/pixel.

    The world grid has cell size ``resolution / 2``; see the module docstring for channels.
    """
    _check_resolution(resolution)
    wres = resolution / 2.0
    lanelets = list(lmap.laneletLayer)
    if not lanelets:
        raise ValueError("map contains no lanelets")
    polygons = [np.array([(p.x, p.y) for p in ll.polygon2d()], dtype=np.float64) for ll in lanelets]
    all_pts = np.concatenate(polygons)
    x0 = float(np.floor(all_pts[:, 0].min() - _MARGIN_M))
    y0 = float(np.floor(all_pts[:, 1].min() - _MARGIN_M))
    cols = int(np.ceil((all_pts[:, 0].max() + _MARGIN_M - x0) / wres))
    rows = int(np.ceil((all_pts[:, 1].max() + _MARGIN_M - y0) / wres))
    grid = (x0, y0, wres, (rows, cols))

    bits = np.zeros((rows, cols), dtype=np.uint8)
    dir_sum = np.zeros((rows * cols, 2), dtype=np.float64)
    count = np.zeros(rows * cols, dtype=np.int32)
    for ll, poly in zip(lanelets, polygons):
        # Closed polygon: cells whose centre is inside, plus the cells its outline passes through.
        r_in, c_in = _fill_polygon(poly, *grid)
        r_edge, c_edge = _draw_polyline(np.vstack([poly, poly[:1]]), wres * np.sqrt(0.5), *grid)
        cells = np.unique(np.concatenate([r_in * cols + c_in, r_edge * cols + c_edge]))
        r, c = np.divmod(cells, cols)
        centres = np.stack([x0 + (c + 0.5) * wres, y0 + (r + 0.5) * wres], axis=1)
        centreline = np.array([(p.x, p.y) for p in ll.centerline], dtype=np.float64)
        dir_sum[cells] += _nearest_segment_direction(centres, centreline)
        count[cells] += 1
        bits[r, c] |= np.uint8(1 << DRIVABLE)

    seen: set[int] = set()
    halfwidth = resolution / 2.0 + wres / 2.0
    for ll in lanelets:
        for bound in (ll.leftBound, ll.rightBound):
            if bound.id in seen:
                continue
            seen.add(bound.id)
            line = np.array([(p.x, p.y) for p in bound], dtype=np.float64)
            r, c = _draw_polyline(line, halfwidth, *grid)
            bits[r, c] |= np.uint8(1 << boundary_channel(bound.attributes))

    direction = (dir_sum / np.maximum(count, 1)[:, None]).reshape(rows, cols, 2)
    return WorldRaster(x0=x0, y0=y0, world_resolution=wres, crop_resolution=float(resolution),
                       bits=bits, direction=direction.astype(np.float32),
                       dir_code=_encode_direction(direction, count.reshape(rows, cols) > 0))


def crop_patches(world: WorldRaster, origin_xy: np.ndarray, origin_psi: np.ndarray,
                 resolution: float) -> np.ndarray:
    """Rotated patches around N targets: uint8 [N, C, H, W] (see the module docstring).

    Args:
        world: the map's :class:`WorldRaster`, built for this ``resolution``.
        origin_xy: float [N, 2], the targets' world positions (m).
        origin_psi: float [N], the targets' world headings (rad, counter-clockwise from +x).
        resolution: patch resolution (m/pixel); must equal ``world.crop_resolution``.
    """
    origin_xy = np.asarray(origin_xy, dtype=np.float64)
    origin_psi = np.asarray(origin_psi, dtype=np.float64)
    if origin_xy.ndim != 2 or origin_xy.shape[1] != 2:
        raise ValueError(f"origin_xy must have shape [N, 2], got {origin_xy.shape}")
    if origin_psi.shape != (origin_xy.shape[0],):
        raise ValueError(f"origin_psi must have shape [{origin_xy.shape[0]}] to match origin_xy, "
                         f"got {origin_psi.shape}")
    if resolution != world.crop_resolution:
        raise ValueError(f"resolution {resolution} m differs from the {world.crop_resolution} m "
                         "the world raster was built for; rasterise the map again")
    if not (np.isfinite(origin_xy).all() and np.isfinite(origin_psi).all()):
        raise ValueError("origin_xy and origin_psi must be finite")
    c, h, w = patch_shape(resolution)
    n = origin_xy.shape[0]
    out = np.empty((n, c, h, w), dtype=np.uint8)
    ys, xs = pixel_centres(resolution)
    # Grids padded by one zero cell on every side: out-of-grid pixels are clipped onto the padding.
    bits = np.pad(world.bits, 1).reshape(-1)
    dir_code = np.pad(world.dir_code, 1).reshape(-1)
    lut_cos, lut_sin = _direction_luts()
    for start in range(0, n, _CHUNK):
        sl = slice(start, min(start + _CHUNK, n))
        flat = _gather_index(world, origin_xy[sl], origin_psi[sl], xs, ys)
        b = bits[flat]
        for k in range(N_BIT_CHANNELS):
            np.multiply((b >> k) & 1, 255, out=out[sl, k], casting="unsafe")
        # Relative angle bin: world bin - heading bin (+ N_ANGLE_BINS so it stays in 0..2*N_ANGLE_BINS-1).
        psi_bin = np.rint(origin_psi[sl] * (N_ANGLE_BINS / (2 * np.pi))).astype(np.int64) % N_ANGLE_BINS
        code = dir_code[flat].astype(np.int32)
        code += (N_ANGLE_BINS - psi_bin).astype(np.int32)[:, None, None]
        np.take(lut_cos, code, out=out[sl, LANE_DIR_COS])
        np.take(lut_sin, code, out=out[sl, LANE_DIR_SIN])
    return out


def _gather_index(world: WorldRaster, oxy: np.ndarray, psi: np.ndarray, xs: np.ndarray,
                  ys: np.ndarray) -> np.ndarray:
    """Flat index int32 [n, H, W] into the padded world grids of every patch pixel's centre."""
    rows, cols = world.shape
    s, c = np.sin(psi)[:, None, None], np.cos(psi)[:, None, None]
    inv = 1.0 / world.world_resolution
    # World position of local (x, y) = o + x * (sin, -cos) + y * (cos, sin); in padded grid units.
    x = xs[None, None, :]
    col_x = ((oxy[:, 0, None, None] - world.x0) * inv + 1.0 + x * (s * inv)).astype(np.float32)
    row_x = ((oxy[:, 1, None, None] - world.y0) * inv + 1.0 - x * (c * inv)).astype(np.float32)
    col_y = (ys[None, :, None] * (c * inv)).astype(np.float32)
    row_y = (ys[None, :, None] * (s * inv)).astype(np.float32)
    colf = col_x + col_y
    rowf = row_x + row_y
    np.clip(colf, 0.0, cols + 1.0, out=colf)
    np.clip(rowf, 0.0, rows + 1.0, out=rowf)
    flat = rowf.astype(np.int32)  # truncation == floor: values are >= 0
    flat *= cols + 2
    flat += colf.astype(np.int32)
    return flat


def _encode_direction(direction: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """``WorldRaster.dir_code`` (uint16 [Hw, Ww]) from mean unit directions [Hw, Ww, 2] and lanelet cells."""
    angle = np.arctan2(direction[..., 1], direction[..., 0])
    angle_bin = np.rint(angle * (N_ANGLE_BINS / (2 * np.pi))).astype(np.int64) % N_ANGLE_BINS
    magnitude = np.clip(np.linalg.norm(direction, axis=-1), 0.0, 1.0)
    level = 1 + np.rint(magnitude * (N_MAG_LEVELS - 1)).astype(np.int64)
    return np.where(inside, level * 2 * N_ANGLE_BINS + angle_bin, 0).astype(np.uint16)


@functools.cache
def _direction_luts() -> tuple[np.ndarray, np.ndarray]:
    """uint8 lookup tables (cos, sin channel values) indexed by ``dir_code + N_ANGLE_BINS - psi_bin``.

    Index ``level * 2 * N_ANGLE_BINS + a`` (a in 0..2 * N_ANGLE_BINS - 1) holds the channel value of
    magnitude ``(level - 1) / (N_MAG_LEVELS - 1)`` at relative angle ``(a - N_ANGLE_BINS)`` bins;
    level 0 (outside lanelets) holds 0.
    """
    a = np.arange(2 * N_ANGLE_BINS) - N_ANGLE_BINS
    angle = a * (2 * np.pi / N_ANGLE_BINS)
    magnitude = np.arange(N_MAG_LEVELS) / (N_MAG_LEVELS - 1)
    cos = np.rint(128.0 + 127.0 * magnitude[:, None] * np.cos(angle)[None])
    sin = np.rint(128.0 + 127.0 * magnitude[:, None] * np.sin(angle)[None])
    zero = np.zeros((1, 2 * N_ANGLE_BINS))
    return (np.concatenate([zero, cos]).astype(np.uint8).reshape(-1),
            np.concatenate([zero, sin]).astype(np.uint8).reshape(-1))


def _check_resolution(resolution: float) -> None:
    if not (np.isfinite(resolution) and resolution > 0):
        raise ValueError(f"raster resolution must be a positive number of metres, got {resolution}")


def _fill_polygon(poly: np.ndarray, x0: float, y0: float, wres: float,
                  shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the world cells whose centres lie inside polygon ``poly`` [P, 2] (m)."""
    rows, cols = shape
    c_lo = max(int(np.floor((poly[:, 0].min() - x0) / wres)), 0)
    c_hi = min(int(np.ceil((poly[:, 0].max() - x0) / wres)) + 1, cols)
    r_lo = max(int(np.floor((poly[:, 1].min() - y0) / wres)), 0)
    r_hi = min(int(np.ceil((poly[:, 1].max() - y0) / wres)) + 1, rows)
    rr, cc = np.mgrid[r_lo:r_hi, c_lo:c_hi]
    rr, cc = rr.ravel(), cc.ravel()
    centres = np.stack([x0 + (cc + 0.5) * wres, y0 + (rr + 0.5) * wres], axis=1)
    inside = MplPath(poly).contains_points(centres)
    return rr[inside], cc[inside]


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (m) from points ``p`` [..., 2] to segments ``a``-``b`` [..., 2] (broadcast)."""
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def _nearest_segment_direction(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Unit direction [P, 2] of the segment of polyline ``line`` [L, 2] nearest to each point [P, 2]."""
    seg = np.diff(line, axis=0)
    length = np.linalg.norm(seg, axis=1)
    keep = length > 1e-9
    a, seg, length = line[:-1][keep], seg[keep], length[keep]
    if len(seg) == 0:
        return np.zeros_like(points)
    dist = _segment_distance(points[:, None, :], a[None], a[None] + seg[None])
    return (seg / length[:, None])[np.argmin(dist, axis=1)]


def _draw_polyline(line: np.ndarray, halfwidth: float, x0: float, y0: float, wres: float,
                   shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of world cells whose centres lie within ``halfwidth`` m of polyline ``line`` [L, 2].

    Samples every segment at steps of ``wres / 2``, takes the cells within ``reach`` cells of each
    sample and keeps those whose centre is close enough to the sample's segment.
    """
    rows, cols = shape
    if len(line) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    a, b = line[:-1], line[1:]
    n_steps = np.maximum(np.ceil(np.linalg.norm(b - a, axis=1) / (wres / 2)).astype(np.int64), 1)
    seg = np.repeat(np.arange(len(a)), n_steps + 1)
    t = np.concatenate([np.linspace(0.0, 1.0, k + 1) for k in n_steps])
    samples = a[seg] + t[:, None] * (b - a)[seg]
    reach = int(np.ceil(halfwidth / wres + 0.25))
    off = np.arange(-reach, reach + 1)
    dr, dc = np.meshgrid(off, off, indexing="ij")
    r = np.floor((samples[:, 1] - y0) / wres).astype(np.int64)[:, None] + dr.ravel()[None]
    c = np.floor((samples[:, 0] - x0) / wres).astype(np.int64)[:, None] + dc.ravel()[None]
    centres = np.stack([x0 + (c + 0.5) * wres, y0 + (r + 0.5) * wres], axis=-1)
    near = _segment_distance(centres, a[seg][:, None], b[seg][:, None]) <= halfwidth
    near &= (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
    return r[near], c[near]
