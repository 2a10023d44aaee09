"""Loading INTERACTION lanelet2 maps.

Maps are loaded with ``UtmProjector(Origin(0, 0))``, which yields the local metric
frame of the INTERACTION track files (x east, y north, metres).
"""
from __future__ import annotations

import re
from pathlib import Path

import lanelet2
import numpy as np
from lanelet2.io import Origin
from lanelet2.projection import UtmProjector

from pipeline.errors import cut


class MapError(ValueError):
    """A missing, unreadable or empty lanelet2 map."""


#: Widest extent (m, x or y) of a map's lanelets: INTERACTION's maps span at most about 300 m; a node moved by a
#: degree (111 km) would make the rasteriser allocate gigabytes.
MAX_MAP_EXTENT_M = 5_000.0
_NODE = re.compile(rb"<node\b[^>]*>")
_COORD = {name: re.compile(rb'\b' + name + rb'\s*=\s*["\']([^"\']*)["\']') for name in (b"lat", b"lon", b"id")}


def _check_node_coordinates(path: Path) -> None:
    """Every ``<node>``'s ``lat``/``lon`` is a number in range (lanelet2 reads ``lat='north'`` as 0 silently).
    A text scan, not an XML parse: nothing in the file is expanded."""
    data = path.read_bytes()
    for m in _NODE.finditer(data):
        tag = m.group(0)
        ident = _COORD[b"id"].search(tag)
        for name, limit in ((b"lat", 90.0), (b"lon", 180.0)):
            found = _COORD[name].search(tag)
            if found is None:
                continue
            text = found.group(1).decode(errors="replace")
            try:
                value = float(text)
            except ValueError:
                value = float("nan")
            if not np.isfinite(value) or abs(value) > limit:
                line = data.count(b"\n", 0, m.start()) + 1
                raise MapError(f"{path}: line {line}: node {ident.group(1).decode(errors='replace') if ident else '?'} "
                               f"has {name.decode()}={cut(text, 40)!r}; expected a number in [-{limit:g}, {limit:g}]")


def _check_extent(path: Path, lmap: lanelet2.core.LaneletMap) -> None:
    """The lanelets' points lie within :data:`MAX_MAP_EXTENT_M`; else the farthest point is named."""
    points = {p.id: (p.x, p.y) for ll in lmap.laneletLayer for bound in (ll.leftBound, ll.rightBound) for p in bound}
    ids = np.fromiter(points, dtype=np.int64)
    xy = np.array(list(points.values()))
    span = xy.max(0) - xy.min(0)
    if (span > MAX_MAP_EXTENT_M).any():
        far = int(np.argmax(np.abs(xy - np.median(xy, axis=0)).max(1)))
        raise MapError(f"{path}: the lanelets span {span[0]:,.0f} x {span[1]:,.0f} m; expected at most "
                       f"{MAX_MAP_EXTENT_M:,.0f} m (node {ids[far]} lies {np.abs(xy[far] - np.median(xy, axis=0)).max():,.0f} m "
                       "from the others: a moved node?)")


def map_path(maps_dir: str | Path, scenario: str) -> Path:
    return Path(maps_dir) / f"{scenario}.osm"


def load_map(path: str | Path) -> lanelet2.core.LaneletMap:
    """Load one ``.osm`` map; :class:`MapError` names the file and what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise MapError(f"{path}: map file not found (expected a lanelet2 .osm file)")
    _check_node_coordinates(path)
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
    _check_extent(path, lmap)
    return lmap


def _one_line(text: str) -> str:
    return cut(" ".join(text.split()), 200)


def load_scenario_map(maps_dir: str | Path, scenario: str) -> lanelet2.core.LaneletMap:
    return load_map(map_path(maps_dir, scenario))
