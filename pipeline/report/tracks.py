"""Per-scenario figure of simulated (or real) tracks over the lanelet2 map, coloured by speed.

One PNG per scenario: the lanelets' polygons in grey, every track's positions as small dots
coloured by speed (m/s), in the map frame (x east, y north, metres), with the frame's footprint
overlap share, yaw-rate-change p99 and lanelet coverage (:mod:`pipeline.sim.quality`) in the title,
for a person to judge the traffic at a glance.
"""
from __future__ import annotations

from pathlib import Path

import lanelet2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import polars as pl  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402

from pipeline.io import atomic_path  # noqa: E402
from pipeline.sim.quality import lanelet_coverage, overlap_share, yaw_rate_stats  # noqa: E402

DPI = 110
MAX_POINTS = 200_000  #: positions drawn per figure at most (every k-th row beyond that)


def tracks_figure(df: pl.DataFrame, lmap: lanelet2.core.LaneletMap, scenario: str, path: Path) -> dict[str, float]:
    """Draw ``df``'s tracks (INTERACTION columns) over ``lmap`` into the PNG ``path``; returns the
    quality numbers shown in the title (overlap share, yaw-change p99 in deg/s per frame, coverage)."""
    if df.height == 0:
        raise ValueError(f"{scenario}: no tracks to draw")
    stats = {
        "overlap_share": overlap_share(df),
        "yaw_change_p99": yaw_rate_stats(df)["yaw_change_p99"],
        "lanelet_coverage": float(lanelet_coverage(df, lmap, scenario)["share"]),
    }
    polys = [np.array([(p.x, p.y) for p in ll.polygon2d()]) for ll in sorted(lmap.laneletLayer, key=lambda ll: ll.id)]
    step = max(1, df.height // MAX_POINTS)
    d = df[::step]
    xy = d.select("x", "y").to_numpy()
    speed = np.hypot(d["vx"].to_numpy(), d["vy"].to_numpy())
    fig, ax = plt.subplots(figsize=(8, 7))
    ax.add_collection(PolyCollection(polys, facecolor="0.92", edgecolor="0.6", linewidth=0.4))
    sc = ax.scatter(xy[:, 0], xy[:, 1], c=speed, s=0.6, cmap="viridis", vmin=0.0, vmax=max(float(np.percentile(speed, 99)), 1.0), linewidths=0)
    lo, hi = xy.min(0) - 10.0, xy.max(0) + 10.0
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(
        f"{scenario}: {d['case_id'].n_unique()} cases; lanelets used {100 * stats['lanelet_coverage']:.0f} %\n"
        f"car footprints overlap in {100 * stats['overlap_share']:.2f} % of frames; "
        f"yaw-rate change p99 {stats['yaw_change_p99']:.1f} deg/s per frame",
        fontsize=9,
    )
    fig.colorbar(sc, ax=ax, shrink=0.8, label="speed (m/s)")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    return stats
