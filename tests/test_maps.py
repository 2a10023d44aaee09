"""Map loading: the eight task maps load, and bad files give errors naming the file."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.data.frames import heading_to_local, local_to_world, world_to_local
from pipeline.data.maps import MapError, load_map, load_scenario_map
from pipeline.tasks import PAPER_STREAM

MAPS = Path(__file__).resolve().parents[1] / "data" / "maps"


@pytest.mark.parametrize("scenario", PAPER_STREAM.scenarios)
def test_task_maps_load(scenario: str) -> None:
    assert len(load_scenario_map(MAPS, scenario).laneletLayer) > 0


def test_missing_map_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(MapError, match=r"DR_X\.osm: map file not found"):
        load_scenario_map(tmp_path, "DR_X")


def test_malformed_map_names_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.osm"
    bad.write_text("<osm><node id=")
    with pytest.raises(MapError, match=r"bad\.osm: not a readable lanelet2 map"):
        load_map(bad)


def test_map_without_lanelets(tmp_path: Path) -> None:
    empty = tmp_path / "empty.osm"
    empty.write_text('<?xml version="1.0"?><osm version="0.6"></osm>')
    with pytest.raises(MapError, match=r"empty\.osm: map contains no lanelets"):
        load_map(empty)


def test_target_frame_round_trip_and_axes() -> None:
    rng = np.random.default_rng(0)
    origin, psi = rng.normal(size=(50, 2)) * 100, rng.uniform(-np.pi, np.pi, 50)
    pts = rng.normal(size=(50, 2)) * 30
    np.testing.assert_allclose(local_to_world(world_to_local(pts, origin, psi), origin, psi), pts, atol=1e-9)
    # A point ahead of the target lands on +y, one to its right on +x; its own heading is +pi/2.
    ahead = origin + 5 * np.stack([np.cos(psi), np.sin(psi)], axis=1)
    right = origin + 2 * np.stack([np.sin(psi), -np.cos(psi)], axis=1)
    np.testing.assert_allclose(world_to_local(ahead, origin, psi), np.tile([0.0, 5.0], (50, 1)), atol=1e-9)
    np.testing.assert_allclose(world_to_local(right, origin, psi), np.tile([2.0, 0.0], (50, 1)), atol=1e-9)
    np.testing.assert_allclose(heading_to_local(psi, psi), np.full(50, np.pi / 2))
