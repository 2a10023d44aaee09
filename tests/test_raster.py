"""Tests of the map rasteriser (pipeline/data/raster.py) on synthetic lanelet2 maps and on MA."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from lanelet2.core import AttributeMap, Lanelet, LaneletMap, LineString3d, Point3d, getId

from pipeline.data.frames import local_to_world
from pipeline.data.maps import load_map
from pipeline.data.raster import (
    BOUNDARY_DASHED,
    N_ANGLE_BINS,
    N_MAG_LEVELS,
    BOUNDARY_SOLID,
    CHANNEL_NAMES,
    DRIVABLE,
    LANE_DIR_COS,
    LANE_DIR_SIN,
    N_CHANNELS,
    WorldRaster,
    crop_patches,
    patch_shape,
    pixel_centres,
    rasterise_map,
)

MA_MAP = Path(__file__).resolve().parents[1] / "data" / "maps" / "DR_USA_Intersection_MA.osm"


def straight_lane_map(start: tuple[float, float], heading: float, length: float = 150.0,
                      width: float = 3.5) -> LaneletMap:
    """One straight lanelet from ``start`` (m) along world ``heading`` (rad), ``width`` m wide.

    Left bound (counter-clockwise side): solid line; right bound: dashed line.
    """
    u = np.array([np.cos(heading), np.sin(heading)])
    left_normal = np.array([-u[1], u[0]])
    centre = np.asarray(start) + np.linspace(0.0, length, 16)[:, None] * u

    def bound(offset: float, subtype: str) -> LineString3d:
        pts = [Point3d(getId(), x, y, 0.0) for x, y in centre + offset * left_normal]
        return LineString3d(getId(), pts, AttributeMap({"type": "line_thin", "subtype": subtype}))

    lmap = LaneletMap()
    lmap.add(Lanelet(getId(), bound(width / 2, "solid"), bound(-width / 2, "dashed")))
    return lmap


def crop_one(world: WorldRaster, xy: tuple[float, float], psi: float, res: float = 1.0) -> np.ndarray:
    return crop_patches(world, np.array([xy], dtype=np.float64), np.array([psi]), res)[0]


@pytest.fixture(scope="module")
def north_lane() -> WorldRaster:
    """Lane along +y (north), centred on x = 0, from y = -40 to y = 110."""
    return rasterise_map(straight_lane_map((0.0, -40.0), np.pi / 2), 1.0)


@pytest.fixture(scope="module")
def east_lane() -> WorldRaster:
    """Lane along +x (east), centred on y = 0, from x = -60 to x = 90."""
    return rasterise_map(straight_lane_map((-60.0, 0.0), 0.0), 1.0)


@pytest.fixture(scope="module")
def ma_map():
    return load_map(MA_MAP)


@pytest.fixture(scope="module")
def ma_world(ma_map) -> WorldRaster:
    return rasterise_map(ma_map, 1.0)


def test_channel_table() -> None:
    assert len(CHANNEL_NAMES) == N_CHANNELS <= 8
    assert CHANNEL_NAMES[DRIVABLE] == "drivable"
    assert CHANNEL_NAMES[LANE_DIR_COS] == "lane_dir_cos" and CHANNEL_NAMES[LANE_DIR_SIN] == "lane_dir_sin"


def test_aligned_lane_is_a_band_at_x0(north_lane: WorldRaster) -> None:
    patch = crop_one(north_lane, (0.1, 0.2), np.pi / 2)
    _, xs = pixel_centres(1.0)
    drivable = patch[DRIVABLE]
    assert set(np.unique(drivable)) == {0, 255}
    assert (drivable[:, np.abs(xs) <= 1.0] == 255).all()
    assert (drivable[:, np.abs(xs) >= 3.0] == 0).all()


def test_rotated_target_sees_rotated_band(east_lane: WorldRaster, north_lane: WorldRaster) -> None:
    ys, xs = pixel_centres(1.0)
    # Origins off the 0.5 m world cell borders, so that float rounding cannot pick a neighbour cell.
    along = crop_one(east_lane, (0.2, -0.1), 0.0)  # heading along the lane: vertical band
    across = crop_one(east_lane, (0.2, -0.1), np.pi / 2)  # heading north across it: horizontal band
    assert (along[DRIVABLE][:, np.abs(xs) <= 1.0] == 255).all()
    assert (along[DRIVABLE][:, np.abs(xs) >= 3.0] == 0).all()
    assert (across[DRIVABLE][np.abs(ys) <= 1.0, :] == 255).all()
    assert (across[DRIVABLE][np.abs(ys) >= 3.0, :] == 0).all()
    # Heading along the lane, the east-lane patch equals the north-lane one (rotation invariance).
    np.testing.assert_array_equal(along, crop_one(north_lane, (0.1, 0.2), np.pi / 2))


def test_boundaries_left_solid_right_dashed(north_lane: WorldRaster) -> None:
    """Left bound (world x = -1.75) is solid, right bound (x = +1.75) dashed; +x is the right."""
    patch = crop_one(north_lane, (0.1, 0.2), np.pi / 2)
    _, xs = pixel_centres(1.0)
    solid_cols = np.nonzero(patch[BOUNDARY_SOLID].any(axis=0))[0]
    dashed_cols = np.nonzero(patch[BOUNDARY_DASHED].any(axis=0))[0]
    assert solid_cols.size and (np.abs(xs[solid_cols] + 1.75) <= 1.0).all()
    assert dashed_cols.size and (np.abs(xs[dashed_cols] - 1.75) <= 1.0).all()
    # The line is continuous: every row has a boundary pixel.
    assert patch[BOUNDARY_SOLID].any(axis=1).all() and patch[BOUNDARY_DASHED].any(axis=1).all()


def test_lane_direction_relative_to_target(north_lane: WorldRaster, east_lane: WorldRaster) -> None:
    aligned = crop_one(north_lane, (0.1, 0.2), np.pi / 2)
    opposite = crop_one(north_lane, (0.1, 0.2), -np.pi / 2)
    inside = aligned[DRIVABLE] == 255
    assert (aligned[LANE_DIR_COS][inside] >= 254).all()
    assert (np.abs(aligned[LANE_DIR_SIN][inside].astype(int) - 128) <= 1).all()
    assert (opposite[LANE_DIR_COS][opposite[DRIVABLE] == 255] <= 2).all()
    assert (aligned[LANE_DIR_COS][~inside] == 0).all() and (aligned[LANE_DIR_SIN][~inside] == 0).all()
    # East lane seen by a target heading north: lane direction - heading = -pi/2 -> sin = -1.
    across = crop_one(east_lane, (0.2, -0.1), np.pi / 2)
    inside = across[DRIVABLE] == 255
    assert (np.abs(across[LANE_DIR_COS][inside].astype(int) - 128) <= 1).all()
    assert (across[LANE_DIR_SIN][inside] <= 2).all()


def test_ma_centrelines_are_drivable(ma_map, ma_world: WorldRaster) -> None:
    pts = np.array([(p.x, p.y) for ll in ma_map.laneletLayer for p in ll.centerline])
    assert ma_world.contains_drivable(pts).mean() >= 0.99
    assert not ma_world.contains_drivable(np.array([[0.0, 0.0], [ma_world.x0 - 5, ma_world.y0]])).any()


@pytest.mark.parametrize("res", [1.0, 0.5])
def test_shapes_and_dtypes(ma_map, res: float) -> None:
    world = rasterise_map(ma_map, res)
    assert world.world_resolution <= min(res, 0.5)
    assert patch_shape(res) == (N_CHANNELS, round(87 / res), round(46 / res))
    rng = np.random.default_rng(0)
    xy = np.array([world.x0, world.y0]) + rng.uniform(0, 100, (5, 2))
    patches = crop_patches(world, xy, rng.uniform(-np.pi, np.pi, 5), res)
    assert patches.dtype == np.uint8 and patches.shape == (5, *patch_shape(res))
    assert patches[:, DRIVABLE].any()
    assert crop_patches(world, np.zeros((0, 2)), np.zeros(0), res).shape == (0, *patch_shape(res))


def test_far_away_target_sees_nothing(north_lane: WorldRaster) -> None:
    assert not crop_one(north_lane, (1e4, 1e4), 0.3).any()


def test_bad_inputs_raise(north_lane: WorldRaster) -> None:
    with pytest.raises(ValueError, match="origin_psi"):
        crop_patches(north_lane, np.zeros((3, 2)), np.zeros(2), 1.0)
    with pytest.raises(ValueError, match="origin_xy"):
        crop_patches(north_lane, np.zeros((3, 3)), np.zeros(3), 1.0)
    with pytest.raises(ValueError, match="resolution"):
        crop_patches(north_lane, np.zeros((3, 2)), np.zeros(3), 0.5)
    with pytest.raises(ValueError, match="finite"):
        crop_patches(north_lane, np.full((1, 2), np.nan), np.zeros(1), 1.0)
    with pytest.raises(ValueError, match="resolution"):
        rasterise_map(straight_lane_map((0.0, 0.0), 0.0), 0.0)


@settings(max_examples=15, deadline=None)
@given(u=st.floats(0.0, 1.0), v=st.floats(0.0, 1.0), psi=st.floats(-np.pi, np.pi))
def test_crop_matches_pointwise_reference(ma_world: WorldRaster, u: float, v: float, psi: float) -> None:
    """Vectorised crop == per-pixel lookup through pipeline.data.frames.local_to_world (frame contract)."""
    rows, cols = ma_world.shape
    origin = np.array([ma_world.x0 + u * cols * ma_world.world_resolution,
                       ma_world.y0 + v * rows * ma_world.world_resolution])
    patch = crop_one(ma_world, tuple(origin), psi)
    ys, xs = pixel_centres(1.0)
    local = np.stack(np.meshgrid(xs, ys), axis=-1)  # [H, W, 2]: (x, y) of pixel (i, j)
    world_xy = local_to_world(local, origin, np.asarray(psi))
    drivable = ma_world.contains_drivable(world_xy)
    # Pixels whose centre lies (within float32 rounding) on a world cell border may pick either cell.
    grid = (world_xy - [ma_world.x0, ma_world.y0]) / ma_world.world_resolution
    clear = (np.abs(grid - np.rint(grid)) > 1e-3).all(axis=-1)
    assert ((patch[DRIVABLE] == 255) == drivable)[clear].all()
    idx = ma_world.cell_index(world_xy)
    same = clear & drivable
    d = ma_world.direction.reshape(-1, 2)[idx[same]].astype(np.float64)
    ref_cos = 128 + 127 * (d[:, 0] * np.cos(psi) + d[:, 1] * np.sin(psi))
    ref_sin = 128 + 127 * (d[:, 1] * np.cos(psi) - d[:, 0] * np.sin(psi))
    # Quantised direction: half a magnitude level, half a world angle bin and half a heading bin, then the uint8
    # rounding (127/28 + 127 * 2 pi/1024 + 0.5 = 5.8 steps).
    bound = 127 * (0.5 / (N_MAG_LEVELS - 1) + 2 * np.pi / N_ANGLE_BINS) + 0.5
    assert np.abs(patch[LANE_DIR_COS][same] - ref_cos).max(initial=0) <= bound
    assert np.abs(patch[LANE_DIR_SIN][same] - ref_sin).max(initial=0) <= bound
