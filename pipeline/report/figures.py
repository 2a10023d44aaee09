"""The paper's figures (matplotlib, PNG) from :class:`pipeline.report.results.Results`, by the paper's numbers.

* Fig. 5, the scenarios: one PNG per scenario under ``reports/tracks/`` (:mod:`pipeline.report.tracks`).
* Fig. 6 ``fig6_R_matrices.png``: Group I result matrices R_FDE (m) and R_MR (%) of every continual
  method at the main buffer size, mean over seeds (row c: after training on tasks 1..c).
* Fig. 7 ``fig7_case_study.png``: test cases (one of T1, one of T2) on the real map (target frame:
  lateral x, longitudinal y, metres): lanes, target history and future, surrounding agents, the
  predicted heatmap (each panel relative to its own peak, cells under 2 % of it blank), the six
  endpoints and the ground truth, after successive tasks, one row per case and method.
* Fig. 8 ``fig8_per_task.png``: per-task FDE and MR after all tasks, mean with a ±1 sample-std band.
* Fig. 9 ``fig9_bwt_by_buffer.png``: Group IV MR-BWT and FDE-BWT by buffer size, mean ± sample std
  error bars and per-seed points.
* ``buffer_composition.png``: memory slots per task after each task, per replay method (seed-mean).

Every "std" is the sample standard deviation over seeds (ddof = 1).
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
from pipeline.metric import Metric  # noqa: E402
from pipeline.report.results import Results, Sweep  # noqa: E402

DPI = 110
#: This project's figure files -> the paper's figure numbers (Fig. 5, the scenarios, is reports/tracks/).
FIGURES: dict[str, int] = {"R_matrices": 6, "case_study": 7, "per_task": 8, "bwt_by_buffer": 9}
STD = "sample std, ddof = 1"


def figure_file(name: str) -> str:
    """``fig<paper number>_<name>.png`` of a figure of :data:`FIGURES`."""
    return f"fig{FIGURES[name]}_{name}.png"


def figure_title(name: str, text: str) -> str:
    return f"Fig. {FIGURES[name]}: {text}"


def _save(fig: plt.Figure, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)


def paper_metrics(sweep: Sweep) -> list[Metric]:
    """The declared metrics the paper's figures show: those it has a table of (FDE, MR)."""
    return [m for m in sweep.metrics if m.table]


def r_matrices(results: Results, path: Path) -> None:
    sweep = results.sweep
    methods = [m for m in sweep.table_methods if m != "joint"]
    metrics = paper_metrics(sweep)
    first, n = next(iter(sweep.stream.groups.items()))  # the first group (the paper: Group I, T1-T5)
    shorts = list(sweep.stream.shorts)
    fig, axes = plt.subplots(len(metrics), len(methods), figsize=(2.4 * len(methods), 2.6 * len(metrics)), squeeze=False)
    for i, metric in enumerate(metrics):
        mats = [results.stack(m, sweep.buffer_of(m), metric.matrix).mean(axis=0)[:n, :n] * metric.scale for m in methods]
        vmax = float(np.nanmax(np.stack(mats)))  # one colour scale per metric, shared by the methods
        for j, (method, R) in enumerate(zip(methods, mats)):
            ax = axes[i, j]
            ax.imshow(np.ma.masked_invalid(R), cmap="magma_r", vmin=0, vmax=vmax)
            for (r, c), v in np.ndenumerate(R):
                if np.isfinite(v):
                    ax.text(c, r, f"{v:.1f}", ha="center", va="center", fontsize=6.5,
                            color="white" if v > 0.55 * vmax else "black")
            ax.set_xticks(range(n), shorts[:n], fontsize=7)
            ax.set_yticks(range(n), [f"after {s}" for s in shorts[:n]] if j == 0 else [], fontsize=7)
            ax.set_title(f"{results.sweep.label(method)}: {metric.label} ({metric.unit})", fontsize=9)
    fig.suptitle(figure_title("R_matrices", f"Group {first} result matrices (buffer {sweep.main_buffer}, mean over "
                                            f"{len(sweep.seeds)} seeds)"), fontsize=10)
    _save(fig, path)


def per_task(results: Results, path: Path) -> None:
    sweep = results.sweep
    shorts = list(sweep.stream.shorts)
    last = len(shorts) - 1
    metrics = paper_metrics(sweep)
    fig, axes = plt.subplots(1, len(metrics), figsize=(6 * len(metrics), 4.0), layout="constrained", squeeze=False)
    x = np.arange(len(shorts))
    for ax, metric in zip(axes[0], metrics):
        for method in sweep.table_methods:
            rows = results.stack(method, sweep.buffer_of(method), metric.matrix)[:, last] * metric.scale
            mean, std = rows.mean(axis=0), rows.std(axis=0, ddof=1) if len(rows) > 1 else np.zeros(len(shorts))
            ax.plot(x, mean, marker="o", label=results.sweep.label(method), linestyle="--" if method == "joint" else "-")
            ax.fill_between(x, mean - std, mean + std, alpha=0.15)
        if results.reference.get("cv"):
            ax.plot(x, [results.reference["cv"][s][metric.key] * metric.scale for s in shorts], color="grey", linestyle=":",
                    label=results.sweep.label("cv"))
        ax.set_xticks(x, [f"T{i + 1} {s}" for i, s in enumerate(shorts)], fontsize=8)
        ax.set_xlabel("task (stream order)")
        ax.set_ylabel(f"{metric.label} ({metric.unit})")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8, ncol=2)
    fig.suptitle(figure_title("per_task", f"per-task error after all {len(shorts)} tasks (mean ± {STD}, over "
                                          f"{len(sweep.seeds)} seeds; buffer {sweep.main_buffer})"), fontsize=10)
    _save(fig, path)


def bwt_by_buffer(results: Results, path: Path) -> None:
    sweep = results.sweep
    v = results.values.filter(pl.col("group") == sweep.stream.last_group)
    metrics = paper_metrics(sweep)
    fig, axes = plt.subplots(1, len(metrics), figsize=(5.5 * len(metrics), 4.0), layout="constrained", squeeze=False)
    sizes = list(sweep.buffer_sizes)
    for ax, m in zip(axes[0], metrics):
        metric, unit = m.summaries[1], f"{m.label}-BWT ({m.unit})"
        for k, method in enumerate(sweep.methods):
            sel = v.filter((pl.col("method") == method) & (pl.col("metric") == metric))
            per_size = [sel.filter(pl.col("buffer") == b)["value"].to_numpy() for b in sizes]
            means = np.array([p.mean() if p.size else np.nan for p in per_size])
            stds = np.array([p.std(ddof=1) if p.size > 1 else 0.0 for p in per_size])
            shift = 1 + (k - (len(sweep.methods) - 1) / 2) * 0.035  # side by side on the log axis
            bars = ax.errorbar(np.array(sizes) * shift, means, yerr=stds, marker="o", capsize=3, label=results.sweep.label(method))
            ax.scatter(sel["buffer"].to_numpy() * shift, sel["value"].to_numpy(), s=10, alpha=0.35,
                       color=bars.lines[0].get_color(), linewidths=0)
        van = v.filter((pl.col("method") == "vanilla") & (pl.col("metric") == metric))["value"].mean()
        if van is not None:
            ax.axhline(van, color="grey", linestyle=":", label="Vanilla (no memory)")
        ax.set_xscale("log", base=2)
        ax.set_xticks(sizes, [str(b) for b in sizes])
        ax.minorticks_off()
        ax.set_xlabel("buffer size (samples)")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(figure_title("bwt_by_buffer", f"Group IV backward transfer by buffer size (mean ± {STD}, over "
                                               f"{len(sweep.seeds)} seeds; points: seeds)"), fontsize=10)
    _save(fig, path)


def buffer_composition(results: Results, path: Path) -> None:
    sweep = results.sweep
    shorts = list(sweep.stream.shorts)
    comp = results.composition
    methods = [*sweep.methods, *sweep.extra_methods]
    fig, axes = plt.subplots(1, len(methods), figsize=(2.8 * len(methods), 3.4), squeeze=False, sharey=True)
    colors = plt.get_cmap("tab10")(np.arange(len(shorts)))
    for ax, method in zip(axes[0], methods):
        sel = comp.filter((pl.col("method") == method) & (pl.col("buffer") == sweep.main_buffer))
        mean = sel.group_by("after", "task").agg(pl.col("slots").mean())
        grid = np.zeros((len(shorts), len(shorts)))
        for after, task, slots in mean.iter_rows():
            grid[shorts.index(after), shorts.index(task)] = slots
        bottom = np.zeros(len(shorts))
        for t in range(len(shorts)):
            ax.bar(np.arange(len(shorts)), grid[:, t], bottom=bottom, color=colors[t], label=shorts[t], width=0.8)
            bottom += grid[:, t]
        ax.set_xticks(np.arange(len(shorts)), shorts, fontsize=7, rotation=45)
        ax.set_title(results.sweep.label(method), fontsize=9)
        ax.set_xlabel("after task", fontsize=8)
    axes[0, 0].set_ylabel(f"memory slots (of {sweep.main_buffer})")
    axes[0, -1].legend(fontsize=7, title="samples of", loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.suptitle("Memory composition by task over the stream (mean over seeds)", fontsize=10)
    _save(fig, path)


def case_study(cases: Sequence[dict], methods: Sequence[str], after: Sequence[int], title: str, path: Path,
               labels: dict[str, str], shorts: Sequence[str]) -> None:
    """Draw the case-study grid: one row per (case, method), one column per snapshot ``after[j]`` (tasks
    learned). Each case is a dict with ``label``, ``task`` (0-based index of its task), ``lanes`` (lane
    boundary polylines [P, 2]), ``agents`` [A, T, F], ``valid`` [A, T], ``future`` [30, 2] (target frame, m)
    and ``panels[i][j]`` (method i after ``after[j]`` tasks): ``heatmap`` [174, 92] probabilities,
    ``endpoints`` [6, 2] and ``fde`` (m)."""
    from pipeline.train.model import X_MAX, X_MIN, Y_MAX, Y_MIN

    rows = [(case, i) for case in cases for i in range(len(methods))]
    fig, axes = plt.subplots(len(rows), len(after), figsize=(2.6 * len(after), 4.4 * len(rows)), squeeze=False,
                             layout="constrained")
    for r, (case, i) in enumerate(rows):
        for j, k in enumerate(after):
            ax, p = axes[r, j], case["panels"][i][j]
            for n, line in enumerate(case["lanes"]):
                ax.plot(line[:, 0], line[:, 1], color="0.75", linewidth=0.7, label="lane boundaries" if n == 0 else None)
            heat = p["heatmap"] / max(float(p["heatmap"].max()), 1e-12)  # relative to the panel's peak
            ax.imshow(np.ma.masked_less(heat, 0.02), origin="lower", extent=(X_MIN, X_MAX, Y_MIN, Y_MAX), cmap="Reds",
                      alpha=0.85, vmin=0, vmax=1)
            agents, valid = case["agents"], case["valid"]
            first = True
            for a in range(1, agents.shape[0]):
                if valid[a].any():
                    xy = agents[a][valid[a], :2]
                    ax.plot(xy[:, 0], xy[:, 1], color="tab:blue", linewidth=1,
                            label="surrounding agents (1 s history, dot: now)" if first else None)
                    ax.scatter(xy[-1, 0], xy[-1, 1], s=10, color="tab:blue")
                    first = False
            ax.plot(agents[0][valid[0], 0], agents[0][valid[0], 1], color="black", linewidth=1.5,
                    label="target (1 s history)")
            ax.plot(case["future"][:, 0], case["future"][:, 1], color="tab:green", linewidth=1.2,
                    label="ground truth (3 s)")
            ax.scatter(*case["future"][-1], marker="*", s=90, color="tab:green", zorder=5)
            ax.scatter(p["endpoints"][:, 0], p["endpoints"][:, 1], marker="x", s=30, color="tab:purple", zorder=6,
                       label="6 predicted endpoints")
            ax.set_xlim(X_MIN, X_MAX)
            ax.set_ylim(Y_MIN, Y_MAX)
            ax.set_aspect("equal")
            learned = "" if k > case["task"] else f" ({shorts[case['task']]} not yet learned)"
            ax.set_title(f"{case['label']}\n{labels.get(methods[i], methods[i])}, after T{k} {shorts[k - 1]}{learned}\n"
                         f"FDE {p['fde']:.2f} m", fontsize=8)
            ax.tick_params(labelsize=7)
            if j == 0:
                ax.set_ylabel("longitudinal (m)", fontsize=8)
            ax.set_xlabel("lateral (m)", fontsize=8)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=3, fontsize=8)
    fig.suptitle(title, fontsize=10)
    _save(fig, path)
