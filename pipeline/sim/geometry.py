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
    axes1 = np.stack([np.stack([np.cos(psi1), np.sin(psi1)], -1), np.stack([-np.sin(psi1), np.cos(psi1)], -1)], 1)
    axes2 = np.stack([np.stack([np.cos(psi2), np.sin(psi2)], -1), np.stack([-np.sin(psi2), np.cos(psi2)], -1)], 1)
    d = c2 - c1
    separated = np.zeros(len(d), dtype=bool)
    for axes in (axes1, axes2):
        for k in range(2):
            ax = axes[:, k]
            r1 = half1[:, 0] * np.abs((axes1[:, 0] * ax).sum(-1)) + half1[:, 1] * np.abs((axes1[:, 1] * ax).sum(-1))
            r2 = half2[:, 0] * np.abs((axes2[:, 0] * ax).sum(-1)) + half2[:, 1] * np.abs((axes2[:, 1] * ax).sum(-1))
            separated |= np.abs((d * ax).sum(-1)) >= r1 + r2
    return ~separated
