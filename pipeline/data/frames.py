"""The target frame (UQnet convention) and its inverse.

World frame: the map's local metric frame, x east, y north, headings counter-clockwise from +x.
Target frame at t_c: origin at the target's position, +y along its heading ``origin_psi``
(longitudinal), +x lateral to the right. The map is a rotation (det +1), so a world heading
``psi`` becomes the ordinary angle ``psi - origin_psi + pi/2`` in local (x, y): the target
itself points along +y, i.e. local heading pi/2.
All functions broadcast over leading dimensions (numpy arrays).
"""
from __future__ import annotations

import numpy as np


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angle wrapped to (-pi, pi]."""
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


def world_to_local(xy: np.ndarray, origin_xy: np.ndarray, origin_psi: np.ndarray) -> np.ndarray:
    """World points ``xy[..., 2]`` (m) to the target frame of ``origin_xy[..., 2]``, ``origin_psi[...]`` (rad)."""
    d = np.asarray(xy, dtype=np.float64) - origin_xy
    s, c = np.sin(origin_psi)[..., None], np.cos(origin_psi)[..., None]
    dx, dy = d[..., 0:1], d[..., 1:2]
    return np.concatenate([dx * s - dy * c, dx * c + dy * s], axis=-1)


def local_to_world(xy: np.ndarray, origin_xy: np.ndarray, origin_psi: np.ndarray) -> np.ndarray:
    """Inverse of :func:`world_to_local`."""
    xy = np.asarray(xy, dtype=np.float64)
    s, c = np.sin(origin_psi)[..., None], np.cos(origin_psi)[..., None]
    x, y = xy[..., 0:1], xy[..., 1:2]
    return np.concatenate([x * s + y * c, -x * c + y * s], axis=-1) + origin_xy


def heading_to_local(psi: np.ndarray, origin_psi: np.ndarray) -> np.ndarray:
    """World heading (rad) to the local math angle in (x, y), wrapped to (-pi, pi]."""
    return wrap_angle(np.asarray(psi) - origin_psi + np.pi / 2)


def vector_to_local(v: np.ndarray, origin_psi: np.ndarray) -> np.ndarray:
    """World vectors (e.g. velocities, m/s) to the target frame: rotation only."""
    zero = np.zeros(np.shape(origin_psi) + (2,))
    return world_to_local(v, zero, origin_psi)
