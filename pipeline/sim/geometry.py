"""Plane geometry of car footprints shared by the traffic step and the quality measures (map frame, metres,
radians)."""
from __future__ import annotations

import numpy as np


def boxes_overlap(
    c1: np.ndarray, psi1: np.ndarray, half1: np.ndarray, c2: np.ndarray, psi2: np.ndarray, half2: np.ndarray
) -> np.ndarray:
    """Separating-axis test of oriented boxes, vectorised over pairs.

    ``c*`` [N, 2] centres (m), ``psi*`` [N] headings (rad), ``half*`` [N, 2] half length and half
    width (m). Returns [N] bool: the boxes' interiors intersect.
    """
    cos1, sin1, cos2, sin2 = np.cos(psi1), np.sin(psi1), np.cos(psi2), np.sin(psi2)
    # each box's axes, along (cos, sin) and across (-sin, cos) its heading; the test projects both boxes and the
    # centres' offset on each of the four (per component: no [N, 2, 2] stacks, 3-5x faster than through them)
    axes = ((cos1, sin1), (-sin1, cos1), (cos2, sin2), (-sin2, cos2))
    (u1x, u1y), (v1x, v1y), (u2x, u2y), (v2x, v2y) = axes
    dx, dy = c2[:, 0] - c1[:, 0], c2[:, 1] - c1[:, 1]
    separated = np.zeros(len(dx), dtype=bool)
    for ax, ay in axes:
        r1 = half1[:, 0] * np.abs(u1x * ax + u1y * ay) + half1[:, 1] * np.abs(v1x * ax + v1y * ay)
        r2 = half2[:, 0] * np.abs(u2x * ax + u2y * ay) + half2[:, 1] * np.abs(v2x * ax + v2y * ay)
        separated |= np.abs(dx * ax + dy * ay) >= r1 + r2
    return ~separated
