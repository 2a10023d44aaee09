"""Loading INTERACTION lanelet2 maps.

Maps are loaded with ``UtmProjector(Origin(0, 0))``, which yields the local metric
frame of the INTERACTION track files (x east, y north, metres).
"""
from __future__ import annotations

from pathlib import Path

import lanelet2
from lanelet2.io import Origin
from lanelet2.projection import UtmProjector

from pipeline.errors import cut


class MapError(ValueError):
    """A missing, unreadable or empty lanelet2 map."""


def map_path(maps_dir: str | Path, scenario: str) -> Path:
    return Path(maps_dir) / f"{scenario}.osm"


def load_map(path: str | Path) -> lanelet2.core.LaneletMap:
    """Load one ``.osm`` map; :class:`MapError` names the file and what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise MapError(f"{path}: map file not found (expected a lanelet2 .osm file)")
    try:
        lmap, errors = lanelet2.io.loadRobust(str(path), UtmProjector(Origin(0.0, 0.0)))
    except (RuntimeError, ValueError) as exc:
        raise MapError(f"{path}: not a readable lanelet2 map: {_one_line(str(exc))}") from None
    # lanelet2 lists heading lines ("Errors ocurred while parsing Lanelet Map:") before the errors proper
    real = [_one_line(str(e)).lstrip("- ").strip() for e in errors]
    real = [e for e in real if e and not e.endswith(":")] or [e for e in real if e]
    if real:
        raise MapError(f"{path}: lanelet2 reported {len(real)} error(s), first: {real[0]}")
    if len(lmap.laneletLayer) == 0:
        raise MapError(f"{path}: map contains no lanelets")
    return lmap


def _one_line(text: str) -> str:
    return cut(" ".join(text.split()), 200)


def load_scenario_map(maps_dir: str | Path, scenario: str) -> lanelet2.core.LaneletMap:
    return load_map(map_path(maps_dir, scenario))
