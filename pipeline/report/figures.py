"""The paper's figures (matplotlib, PNG) from :class:`pipeline.report.results.Results`.

* Fig. 5 ``fig5_R_matrices.png``: Group I result matrices R_FDE (m) and R_MR (%) of every continual
  method at the main buffer size, mean over seeds (row c: after training on tasks 1..c).
* Fig. 6 ``fig6_case_study.png``: one test case on the real map (target-frame axes, metres): lanes,
  target history and future, surrounding vehicles, the predicted heatmap (relative to its peak,
  cells under 2 % of it blank), the six endpoints and the ground truth, after learning 1, 4 and 8
  tasks, one row per method.
* Fig. 7 ``fig7_per_task.png``: per-task FDE and MR after all tasks, mean with a ±1 std band.
* Fig. 8 ``fig8_bwt_by_buffer.png``: Group IV MR-BWT and FDE-BWT by buffer size, mean lines and
  per-seed points.
* ``buffer_composition.png``: memory slots per task after each task, per replay method (seed-mean).
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import polars as pl  # noqa: E402

from pipeline.io import atomic_path  # noqa: E402
from pipeline.report.results import LABELS, Results, RunKey  # noqa: E402
from pipeline.tasks import GROUPS, TASKS  # noqa: E402

SHORTS = [t.short for t in TASKS]
DPI = 110


def _save(fig: plt.Figure, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)


def r_matrices(results: Results, path: Path) -> None:
    sweep = results.sweep
    methods = [m for m in sweep.table_methods if m != "joint"]
    n = GROUPS["I"]
    fig, axes = plt.subplots(2, len(methods), figsize=(2.4 * len(methods), 5.2), squeeze=False)
    for i, (name, scale, unit) in enumerate((("R_FDE", 1.0, "m"), ("R_MR", 100.0, "%"))):
        mats = [results.stack(m, sweep.buffer_of(m), name).mean(axis=0)[:n, :n] * scale for m in methods]
        vmax = float(np.nanmax(np.stack(mats)))  # one colour scale per metric, shared by the methods
        for j, (method, R) in enumerate(zip(methods, mats)):
            ax = axes[i, j]
            ax.imshow(np.ma.masked_invalid(R), cmap="magma_r", vmin=0, vmax=vmax)
            for (r, c), v in np.ndenumerate(R):
                if np.isfinite(v):
                    ax.text(c, r, f"{v:.1f}", ha="center", va="center", fontsize=6.5,
                            color="white" if v > 0.55 * vmax else "black")
            ax.set_xticks(range(n), SHORTS[:n], fontsize=7)
            ax.set_yticks(range(n), [f"after {s}" for s in SHORTS[:n]] if j == 0 else [], fontsize=7)
            ax.set_title(f"{LABELS[method]}: {name.replace('R_', '')} ({unit})", fontsize=9)
    fig.suptitle(f"Fig. 5: Group I result matrices (buffer {sweep.main_buffer}, mean over seeds)", fontsize=10)
    _save(fig, path)


def per_task(results: Results, path: Path) -> None:
    sweep = results.sweep
    last = len(TASKS) - 1
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    x = np.arange(len(TASKS))
    for ax, (name, scale, unit) in zip(axes, (("R_FDE", 1.0, "FDE (m)"), ("R_MR", 100.0, "MR (%)"))):
        for method in sweep.table_methods:
            rows = results.stack(method, sweep.buffer_of(method), name)[:, last] * scale
            mean, std = rows.mean(axis=0), rows.std(axis=0, ddof=1) if len(rows) > 1 else np.zeros(len(TASKS))
            ax.plot(x, mean, marker="o", label=LABELS[method], linestyle="--" if method == "joint" else "-")
            ax.fill_between(x, mean - std, mean + std, alpha=0.15)
        if results.reference.get("cv"):
            key = "fde" if name == "R_FDE" else "mr"
            ax.plot(x, [results.reference["cv"][s][key] * scale for s in SHORTS], color="grey", linestyle=":",
                    label=LABELS["cv"])
        ax.set_xticks(x, SHORTS)
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=2)
    fig.suptitle(f"Fig. 7: per-task error after all {len(TASKS)} tasks (mean ± std over seeds, buffer {sweep.main_buffer})",
                 fontsize=10)
    _save(fig, path)


def bwt_by_buffer(results: Results, path: Path) -> None:
    sweep = results.sweep
    v = results.values.filter(pl.col("group") == "IV")
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    sizes = list(sweep.buffer_sizes)
    for ax, (metric, unit) in zip(axes, (("mr_bwt", "MR-BWT (%)"), ("fde_bwt", "FDE-BWT (m)"))):
        for k, method in enumerate(sweep.methods):
            sel = v.filter((pl.col("method") == method) & (pl.col("metric") == metric))
            means = [sel.filter(pl.col("buffer") == b)["value"].mean() for b in sizes]
            line, = ax.plot(sizes, means, marker="o", label=LABELS[method])
            jitter = (k - (len(sweep.methods) - 1) / 2) * 0.03
            ax.scatter(sel["buffer"].to_numpy() * (1 + jitter), sel["value"].to_numpy(), s=12, alpha=0.5,
                       color=line.get_color())
        van = v.filter((pl.col("method") == "vanilla") & (pl.col("metric") == metric))["value"].mean()
        if van is not None:
            ax.axhline(van, color="grey", linestyle=":", label="Vanilla")
        ax.set_xscale("log", base=2)
        ax.set_xticks(sizes, [str(b) for b in sizes])
        ax.set_xlabel("buffer size (samples)")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Fig. 8: Group IV backward transfer by buffer size (lines: mean; points: seeds)", fontsize=10)
    _save(fig, path)


def buffer_composition(results: Results, path: Path) -> None:
    sweep = results.sweep
    comp = results.composition
    methods = [*sweep.methods, *sweep.extra_methods]
    fig, axes = plt.subplots(1, len(methods), figsize=(2.8 * len(methods), 3.4), squeeze=False, sharey=True)
    colors = plt.get_cmap("tab10")(np.arange(len(TASKS)))
    for ax, method in zip(axes[0], methods):
        sel = comp.filter((pl.col("method") == method) & (pl.col("buffer") == sweep.main_buffer))
        mean = sel.group_by("after", "task").agg(pl.col("slots").mean())
        grid = np.zeros((len(TASKS), len(TASKS)))
        for after, task, slots in mean.iter_rows():
            grid[SHORTS.index(after), SHORTS.index(task)] = slots
        bottom = np.zeros(len(TASKS))
        for t in range(len(TASKS)):
            ax.bar(np.arange(len(TASKS)), grid[:, t], bottom=bottom, color=colors[t], label=SHORTS[t], width=0.8)
            bottom += grid[:, t]
        ax.set_xticks(np.arange(len(TASKS)), SHORTS, fontsize=7, rotation=45)
        ax.set_title(LABELS[method], fontsize=9)
        ax.set_xlabel("after task", fontsize=8)
    axes[0, 0].set_ylabel(f"memory slots (of {sweep.main_buffer})")
    axes[0, -1].legend(fontsize=7, title="samples of", loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.suptitle("Memory composition by task over the stream (mean over seeds)", fontsize=10)
    _save(fig, path)


def case_study(panels: Sequence[Sequence[dict]], methods: Sequence[str], after: Sequence[int], lanes: list[np.ndarray],
               title: str, path: Path) -> None:
    """Draw the case-study grid: ``panels[i][j]`` is method i after ``after[j]`` tasks, a dict with
    ``heatmap`` [174, 92] probabilities, ``endpoints`` [6, 2], ``fde`` (m), and the shared case data
    ``agents`` [A, T, F], ``valid`` [A, T], ``future`` [30, 2] (all target frame, m); ``lanes`` are
    polylines [P, 2] of the lane boundaries in the same frame."""
    from pipeline.train.model import X_MAX, X_MIN, Y_MAX, Y_MIN

    fig, axes = plt.subplots(len(methods), len(after), figsize=(3.0 * len(after), 4.9 * len(methods)), squeeze=False)
    for i, method in enumerate(methods):
        for j, k in enumerate(after):
            ax, p = axes[i, j], panels[i][j]
            for line in lanes:
                ax.plot(line[:, 0], line[:, 1], color="0.75", linewidth=0.7)
            heat = p["heatmap"] / max(float(p["heatmap"].max()), 1e-12)  # relative to the panel's peak
            ax.imshow(np.ma.masked_less(heat, 0.02), origin="lower", extent=(X_MIN, X_MAX, Y_MIN, Y_MAX), cmap="Reds",
                      alpha=0.85, vmin=0, vmax=1)
            agents, valid = p["agents"], p["valid"]
            for a in range(1, agents.shape[0]):
                if valid[a].any():
                    xy = agents[a][valid[a], :2]
                    ax.plot(xy[:, 0], xy[:, 1], color="tab:blue", linewidth=1)
                    ax.scatter(xy[-1, 0], xy[-1, 1], s=10, color="tab:blue")
            ax.plot(agents[0][valid[0], 0], agents[0][valid[0], 1], color="black", linewidth=1.5, label="target history")
            ax.plot(p["future"][:, 0], p["future"][:, 1], color="tab:green", linewidth=1.2, label="ground truth")
            ax.scatter(*p["future"][-1], marker="*", s=90, color="tab:green", zorder=5)
            ax.scatter(p["endpoints"][:, 0], p["endpoints"][:, 1], marker="x", s=30, color="tab:purple", zorder=6,
                       label="6 endpoints")
            ax.set_xlim(X_MIN, X_MAX)
            ax.set_ylim(Y_MIN, Y_MAX)
            ax.set_aspect("equal")
            ax.set_title(f"{LABELS[method]}, after {k} task{'s' if k > 1 else ''}\nFDE {p['fde']:.2f} m", fontsize=9)
            ax.tick_params(labelsize=7)
    axes[0, 0].legend(fontsize=7, loc="lower left")
    fig.suptitle(title, fontsize=10)
    _save(fig, path)


def run_label(key: RunKey) -> str:
    return f"{LABELS.get(key.method, key.method)} (seed {key.seed}, buffer {key.buffer})"
