"""Aggregation of the runs into ``reports/``: metrics.json, tidy CSVs, figures and README.md.

Every output is written atomically. ``reports/metrics.json`` (DVC metrics) is small nested JSON:
``groups.<group>.<method>.<metric>.{mean, std, n}`` for the table rows (methods at the main
buffer size, Vanilla/Joint without memory, references ``cv``/``ctra``) and
``buffer_sizes.<method>.bs<size>.<metric>.{mean, std, n}`` for Group IV's BWT (Table IV, Fig. 9),
so that ``dvc metrics diff`` reads ``groups.IV.h2c.fde_bwt.mean``. FDE in m, MR in %.
``reports/runs.csv`` holds the per-seed values behind them (the input of ``h2c-report tables``),
``reports/memory.csv`` the memory composition of every run, ``reports/sweep.json`` the sweep and the
data counts per task (Table I) they came from.
"""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import polars as pl
import torch
from pydantic import AfterValidator

from pipeline.data.frames import world_to_local
from pipeline.data.loader import load_samples
from pipeline.data.maps import load_scenario_map
from pipeline.io import atomic_path, write_json
from pipeline.params import Name, Number, ParamsError, Section, distinct, get, non_empty, parse, problem
from pipeline.report import figures
from pipeline.report.results import BOUNDS, MEMORY_FILE, Results, RunKey, Sweep, make_command
from pipeline.report.claims import claims
from pipeline.report.tables import Cell, buffer_table, data_table, group_table, summarise, to_markdown
from pipeline.report.tracks import figure_title as tracks_title
from pipeline.tasks import Stream, Task
from pipeline.train.metrics import fde
from pipeline.train.model import HeatmapPredictor, ModelConfig, decode_endpoints
from pipeline.train.run import SNAPSHOT_DIR, TrainParams, deterministic

REPORTS = Path("reports")


def _cell_json(cell: Cell) -> dict[str, Any]:
    return {"mean": cell.mean, "std": cell.std, "n": cell.n}


def _cells(sel: pl.DataFrame, metrics: tuple[str, ...]) -> dict[str, Any]:
    """``{metric: {mean, std, n}}`` over the seeds of ``sel`` (rows of one method, buffer and group)."""
    return {
        metric: _cell_json(summarise(dict(zip(part["seed"].to_list(), part["value"].to_list()))))
        for metric in metrics
        if (part := sel.filter(pl.col("metric") == metric)).height
    }


def metrics_json(results: Results) -> dict[str, Any]:
    sweep, v = results.sweep, results.values
    last = sweep.stream.last_group  # Table IV: the whole stream (the paper: Group IV)
    out: dict[str, Any] = {"groups": {}, "buffer_sizes": {}}
    rows = [*sweep.table_methods, *sweep.extra_rows, *sorted(results.reference)]
    for group in sweep.stream.groups:
        out["groups"][group] = {}
        for method in rows:
            buffer = sweep.buffer_of(method) if method in (*sweep.table_methods, *sweep.extra_rows) else 0
            sel = v.filter((pl.col("method") == method) & (pl.col("buffer") == buffer) & (pl.col("group") == group))
            out["groups"][group][method] = _cells(sel, sweep.summary_names)
    for method in sweep.methods:
        out["buffer_sizes"][method] = {}
        for b in sweep.buffer_sizes:
            sel = v.filter((pl.col("method") == method) & (pl.col("buffer") == b) & (pl.col("group") == last))
            out["buffer_sizes"][method][f"bs{b}"] = _cells(sel, tuple(m.summaries[1] for m in sweep.metrics))
    return out


def _write_csv(path: Path, header: list[str], rows: list[list[Any]]) -> None:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    for row in rows:
        writer.writerow([f"{x:.6g}" if isinstance(x, float) else x for x in row])
    with atomic_path(path) as tmp:
        tmp.write_text(buf.getvalue())


def _last_row_means(results: Results, method: str, buffer: int, name: str, scale: float) -> list[float]:
    return list(results.stack(method, buffer, name)[:, -1].mean(axis=0) * scale)


def write_plots(results: Results, out: Path) -> None:
    """Tidy CSVs for ``dvc plots``: one row per x value, one column per method (means over seeds)."""
    sweep = results.sweep
    shorts = sweep.stream.shorts
    for metric in sweep.metrics:
        stem = f"per_task_{metric.key}"
        replay = {m: _last_row_means(results, m, sweep.main_buffer, metric.matrix, metric.scale) for m in sweep.methods}
        base = {m: _last_row_means(results, m, 0, metric.matrix, metric.scale) for m in BOUNDS}
        base["cv"] = [results.reference["cv"][s][metric.key] * metric.scale for s in shorts]
        for suffix, cols in (("", replay), ("_baselines", base)):
            _write_csv(out / f"{stem}{suffix}.csv", ["task_index", "task", *cols],
                       [[i + 1, s, *(cols[m][i] for m in cols)] for i, s in enumerate(shorts)])
    v = results.values.filter(pl.col("group") == sweep.stream.last_group)
    for metric, stem in ((m.summaries[1], f"bwt_by_buffer_{m.key}") for m in sweep.metrics):
        rows = []
        for b in sweep.buffer_sizes:
            sel = v.filter((pl.col("buffer") == b) & (pl.col("metric") == metric))
            rows.append([b, *(sel.filter(pl.col("method") == m)["value"].mean() for m in sweep.methods)])
        _write_csv(out / f"{stem}.csv", ["buffer_size", *sweep.methods], rows)
    comp = results.composition.filter((pl.col("buffer") == sweep.main_buffer) & (pl.col("task") == shorts[0]))
    rows = []
    for i, after in enumerate(shorts):
        sel = comp.filter(pl.col("after") == after)
        rows.append([i + 1, after, *(sel.filter(pl.col("method") == m)["slots"].mean() for m in sweep.methods)])
    _write_csv(out / "memory_t1_slots.csv", ["after_task", "after", *sweep.methods], rows)


# -- Fig. 7 -----------------------------------------------------------------------------------------
def _lanes_local(maps_dir: Path, task: Task, origin_xy: np.ndarray, origin_psi: float) -> list[np.ndarray]:
    lmap = load_scenario_map(maps_dir, task.scenario)
    lines, seen = [], set()
    for ll in lmap.laneletLayer:
        for bound in (ll.leftBound, ll.rightBound):
            if bound.id in seen:
                continue
            seen.add(bound.id)
            xy = np.array([[p.x, p.y] for p in bound])
            local = world_to_local(xy, origin_xy, np.asarray(origin_psi))
            if (np.abs(local[:, 0]) < 40).any() and ((local[:, 1] > -20) & (local[:, 1] < 85)).any():
                lines.append(local)
    return lines


def _below_one(value: float) -> float:
    if value >= 1.0:
        raise problem("expected a number > 0 and < 1")
    return value


class CaseStudyParams(Section):
    """``report.case_study`` (Fig. 7): one test case of each task, after each of ``after`` tasks, per method."""

    tasks: Annotated[list[Name], AfterValidator(non_empty), AfterValidator(distinct)]  # short names, e.g. [MA, FT]
    after: Annotated[list[Number(integer=True, low=1)], AfterValidator(non_empty)]  # each one of train.snapshots
    min_travel: Number(low=0.0)  # m the case's target travels in 3 s at least
    methods: Annotated[list[Name], AfterValidator(non_empty), AfterValidator(distinct)]  # run at the main buffer


class ReportParams(Section):
    """params.yaml ``report:``."""

    confidence: Annotated[Number(low=0.0, low_open=True), AfterValidator(_below_one)]  # paired t interval, in (0, 1)
    case_study: CaseStudyParams


def _case_study_params(params: dict[str, Any], sweep: Sweep, source: str) -> tuple[list[Task], list[int], float, list[str]]:
    """``report.case_study``: its tasks, the snapshots to show (each in ``train.snapshots``), min travel, methods."""
    cs = parse(ReportParams, params, "report", source).case_study
    tasks = []
    for short in cs.tasks:
        if short not in sweep.stream.shorts:
            raise ParamsError(f"{source}: report.case_study.tasks: {short!r} is not one of "
                              f"{', '.join(sweep.stream.shorts)} (params.yaml stream)")
        tasks.append(sweep.stream.by_short(short))
    kept = set(parse(TrainParams, params, "train", source).snapshots)
    bad = [k for k in cs.after if k not in kept]
    if bad:
        raise ParamsError(
            f"{source}: report.case_study.after {cs.after!r}: each must be one of train.snapshots "
            f"{sorted(kept)!r} (the runs keep the weights after those tasks only)"
        )
    runs = [*sweep.table_methods, *sweep.extra_rows]
    if any(m not in runs for m in cs.methods):
        raise ParamsError(f"{source}: report.case_study.methods {cs.methods!r}: expected methods that the sweep runs "
                          f"at its main buffer size ({', '.join(runs)})")
    return tasks, cs.after, cs.min_travel, cs.methods


def _case(samples_dir: Path, task: Task, travel: float, source: str) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The first test case of ``task`` (val file order) whose target travels at least ``travel`` m in 3 s."""
    samples = load_samples(samples_dir / "val" / f"{task.scenario}.parquet")
    moved = np.flatnonzero(np.linalg.norm(samples.tensors["target"].numpy(), axis=1) >= travel)
    if moved.size == 0:
        raise ParamsError(
            f"{source}: report.case_study.min_travel {travel} m: no test case of {task.short} travels that far in 3 s"
        )
    row = int(moved[0])
    return {k: v[row : row + 1] for k, v in samples.tensors.items()}, samples.meta.row(row, named=True)


def write_case_study(params: dict[str, Any], results: Results, path: Path, source: str = "params.yaml") -> None:
    """Fig. 7: each case of ``report.case_study.tasks`` predicted by each method after each of ``after`` tasks
    (the runs' snapshots; seed ``sweep.seeds[0]``, buffer ``sweep.main_buffer``)."""
    sweep = results.sweep
    tasks, after, travel, methods = _case_study_params(params, sweep, source)
    model_cfg = ModelConfig.from_params(params, source)
    seed = sweep.seeds[0]
    models: dict[tuple[str, int], HeatmapPredictor] = {}
    cases = []
    for task in tasks:
        case, meta = _case(Path(get(params, "data.samples_dir", source)), task, travel, source)
        panels = []
        for method in methods:
            key = RunKey(method, sweep.buffer_of(method), seed)
            row_panels = []
            for k in after:
                if (method, k) not in models:
                    snap = sweep.run_dir(key) / SNAPSHOT_DIR / f"model_T{k}.pt"
                    if not snap.is_file():
                        raise ParamsError(
                            f"{snap}: missing model snapshot ({key.describe()}, after {k} tasks); train.snapshots must "
                            f"list {k} and the run must be made with it: {make_command(sweep.run_dir(key))}"
                        )
                    model = HeatmapPredictor(model_cfg, case["raster"].shape[1])
                    model.load_state_dict(torch.load(snap, map_location="cpu", weights_only=True))
                    models[(method, k)] = model.eval()
                with torch.no_grad(), deterministic(1):  # the kernels of the runs (no oneDNN)
                    logits = models[(method, k)](case)
                ends = decode_endpoints(logits)
                row_panels.append({"heatmap": torch.sigmoid(logits[0]).numpy(), "endpoints": ends[0].numpy(),
                                   "fde": float(fde(ends, case["target"])[0])})
            panels.append(row_panels)
        lanes = _lanes_local(Path(get(params, "data.maps_dir")), task, np.array([meta["origin_x"], meta["origin_y"]]),
                             float(meta["origin_psi"]))
        cases.append({"label": f"case {meta['case_id']} (track {meta['track_id']}) of T{task.index + 1} {task.short}",
                      "task": task.index, "lanes": lanes, "agents": case["agents"][0].numpy(),
                      "valid": case["agents_valid"][0].numpy(), "future": case["future"][0].numpy(),
                      "panels": panels})
    title = figures.figure_title(
        "case_study", f"test cases after successive tasks (seed {seed}, buffer {sweep.main_buffer}; target frame)\n"
                      "red: predicted heatmap, each panel scaled to its own peak (cells under 2 % of it blank)")
    figures.case_study(cases, methods, after, title, path, results.sweep.labels, sweep.stream.shorts)


def write_figures(params: dict[str, Any], results: Results, fig_dir: Path, source: str = "params.yaml") -> None:
    """Figs. 6-9 (Fig. 5 is the tracks stage's) and the memory composition into ``fig_dir``."""
    figures.r_matrices(results, fig_dir / figures.figure_file("R_matrices"))
    figures.per_task(results, fig_dir / figures.figure_file("per_task"))
    figures.bwt_by_buffer(results, fig_dir / figures.figure_file("bwt_by_buffer"))
    figures.buffer_composition(results, fig_dir / "buffer_composition.png")
    write_case_study(params, results, fig_dir / figures.figure_file("case_study"), source)


# -- README -----------------------------------------------------------------------------------------
def data_counts(results: Results) -> dict[str, dict[str, int]]:
    """Per task: training samples (``<runs_dir>/reference/metrics.json``) and test cases (the CV predictor's ``n``)."""
    cv = results.reference.get("cv", {})
    return {t.short: {"train_samples": int(results.train_samples.get(t.short, 0)),
                      "test_cases": int(cv.get(t.short, {}).get("n", 0))} for t in results.sweep.stream.tasks}


def _tracks_grid(stream: Stream) -> list[str]:
    """Fig. 5 (the tracks stage's per-scenario PNGs, ``reports/tracks/``) as a two-column markdown table."""
    cells = [f"![{tracks_title(t.scenario, stream)}](tracks/{t.scenario}.png)" for t in stream.tasks]
    rows = ["| | |", "|---|---|"]
    for i in range(0, len(cells), 2):
        rows.append("| " + " | ".join(cells[i:i + 2] + [""] * (2 - len(cells[i:i + 2]))) + " |")
    return rows


def readme(results: Results, params: dict[str, Any], train_samples: int, confidence: float,
           paper: dict[str, Any] | None = None) -> str:
    sweep = results.sweep
    sim = params.get("simulate", {})
    raw_root = get(params, "data.raw_root")
    simulated = str(raw_root) == str(sim.get("out_dir"))
    source = (f"simulated INTERACTION-format tracks (`simulate.profile: {sim.get('profile')}`, seed {sim.get('seed')}) "
              "on the real INTERACTION maps" if simulated else f"the tracks under `{raw_root}`")
    parts = [
        "# Results",
        "",
        "Generated by `dvc repro` (stage `aggregate`); do not edit. `h2c-report tables` prints these tables, "
        "`h2c-report paper` puts the paper's beside them.",
        "",
        f"Data: {source}; {train_samples:,} training samples over the {len(sweep.stream)} tasks; "
        f"raster {get(params, 'preprocess.raster_resolution')} m/pixel. "
        f"Seeds {list(sweep.seeds)}; main buffer size {sweep.main_buffer}; "
        f"buffer sizes {list(sweep.buffer_sizes)}. Protocol: {json.dumps(params.get('train', {}))}.",
        "",
    ]
    if simulated:
        parts += [
            "> These numbers come from the simulator's tracks, not from the licensed INTERACTION data: they show the "
            "methods' mechanics (forgetting, replay, memory composition) on the same footing, not the paper's numbers. "
            "Run `h2c-report paper` to see the paper's tables beside them.",
            "",
        ]
    parts.append(to_markdown(data_table(data_counts(results), results.sweep.stream, paper)))
    for metric in sweep.metrics:
        parts.append(to_markdown(group_table(metric, results.values, sweep, confidence)))
    for metric in sweep.metrics:
        parts.append(to_markdown(buffer_table(results.values, sweep, confidence, train_samples, metric)))
    parts += [
        "## What the numbers show",
        "",
        f"Generated from `runs.csv` and `memory.csv`: every comparison is paired by seed, at {confidence:.0%}, as the "
        "tables' †; \"within seed noise\": the interval holds 0.",
        "",
        *claims(results.values, sweep, confidence, results.composition, paper),
        "",
        "## Figures",
        "",
        "**Fig. 5: the scenarios** (stage `tracks`): the training tracks over each map, coloured by speed.",
        "",
        *_tracks_grid(sweep.stream),
        "",
    ]
    for name in ("R_matrices", "case_study", "per_task", "bwt_by_buffer"):
        parts += [f"![Fig. {figures.FIGURES[name]}](figures/{figures.figure_file(name)})", ""]
    parts += ["![Memory composition](figures/buffer_composition.png)", ""]
    return "\n".join(parts)


def aggregate(params: dict[str, Any], results: Results, train_samples: int, out: Path = REPORTS,
              paper: dict[str, Any] | None = None, source: str = "params.yaml") -> None:
    """Write every file of ``reports/`` (see the module docstring); ``paper``: data/paper_results.json."""
    confidence = parse(ReportParams, params, "report", source).confidence
    write_json(out / "metrics.json", metrics_json(results))
    write_json(out / "sweep.json", {**results.sweep.to_json(), "train_samples": train_samples, "confidence": confidence,
                                    "data": data_counts(results)})
    with atomic_path(out / "runs.csv") as tmp:
        results.values.sort("method", "buffer", "seed", "group", "metric").write_csv(tmp)
    with atomic_path(out / MEMORY_FILE) as tmp:
        results.composition.write_csv(tmp)  # runs in the sweep's order, tasks in stream order
    write_plots(results, out / "plots")
    write_figures(params, results, out / "figures", source)
    with atomic_path(out / "README.md") as tmp:
        tmp.write_text(readme(results, params, train_samples, confidence, paper))
