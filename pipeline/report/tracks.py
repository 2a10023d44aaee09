"""Fig. 5 of the paper, the scenarios: one figure per scenario of its tracks over the lanelet2 map.

One PNG per scenario: the lanelets' polygons in grey, every track's positions as small dots
coloured by speed (m/s), in the map frame (x east, y north, metres), with the frame's footprint
overlap share, yaw-rate-change p99 and lanelet coverage (:mod:`pipeline.sim.quality`) in the title,
for a person to judge the traffic at a glance. The axes hold the whole map (lanelets and tracks);
the figure takes the map's aspect and the colour bar the axes' length, so a long, thin map such
as ZS0/ZS2 is drawn wide, with its colour bar beneath it.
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
from mpl_toolkits.axes_grid1 import make_axes_locatable  # noqa: E402

from pipeline.io import atomic_path  # noqa: E402
from pipeline.sim.quality import lanelet_coverage, overlap_share, yaw_rate_stats  # noqa: E402
from pipeline.tasks import Stream  # noqa: E402

DPI = 110
MAX_POINTS = 200_000  #: positions drawn per figure at most (every k-th row beyond that)
FIG_NUMBER = 5  #: the paper's figure of the scenarios
WIDTH = 8.0  #: figure width (inches) of the map axes; the height follows the map's aspect
MARGIN = 5.0  #: metres around the map's extent


def figure_title(scenario: str, stream: Stream) -> str:
    """``Fig. 5 (T8 ZS0): DR_CHN_Merging_ZS0`` for a scenario of ``stream``, else ``Fig. 5: <scenario>``."""
    task = next((t for t in stream.tasks if t.scenario == scenario), None)
    where = f" (T{task.index + 1} {task.short})" if task else ""
    return f"Fig. {FIG_NUMBER}{where}: {scenario}"


def tracks_figure(df: pl.DataFrame, lmap: lanelet2.core.LaneletMap, scenario: str, path: Path,
                  title: str | None = None) -> dict[str, float]:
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
    corners = np.concatenate([*polys, xy])
    lo, hi = corners.min(0) - MARGIN, corners.max(0) + MARGIN
    aspect = (hi[1] - lo[1]) / (hi[0] - lo[0])
    wide = aspect < 0.6  # colour bar beneath a wide map, beside a compact one
    fig, ax = plt.subplots(figsize=(WIDTH, float(np.clip(WIDTH * aspect, 2.0, 9.0)) + (1.6 if wide else 0.9)))
    ax.add_collection(PolyCollection(polys, facecolor="0.92", edgecolor="0.6", linewidth=0.4))
    sc = ax.scatter(xy[:, 0], xy[:, 1], c=speed, s=0.6, cmap="viridis", vmin=0.0,
                    vmax=max(float(np.percentile(speed, 99)), 1.0), linewidths=0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(
        f"{title or f'Fig. {FIG_NUMBER}: {scenario}'}: {d['case_id'].n_unique()} cases; lanelets used "
        f"{100 * stats['lanelet_coverage']:.0f} %\n"
        f"car footprints overlap in {100 * stats['overlap_share']:.2f} % of frames; "
        f"yaw-rate change p99 {stats['yaw_change_p99']:.1f} deg/s per frame",
        fontsize=9,
    )
    cax = make_axes_locatable(ax).append_axes("bottom" if wide else "right", size="4%" if wide else "3%",
                                              pad=0.55 if wide else 0.1)
    fig.colorbar(sc, cax=cax, orientation="horizontal" if wide else "vertical", label="speed (m/s)")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    return stats
