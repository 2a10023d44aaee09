"""Aggregation of the runs into ``reports/``: metrics.json, tidy CSVs, figures and README.md.

Every output is written atomically. ``reports/metrics.json`` (DVC metrics) is small nested JSON:
``groups.<group>.<method>.<metric>.{mean, std, n}`` for the table rows (methods at the main
buffer size, Vanilla/Joint without memory, references ``cv``/``ctra``) and
``buffer_sizes.<method>.bs<size>.<metric>.{mean, std, n}`` for Group IV's BWT (Table IV, Fig. 8),
so that ``dvc metrics diff`` reads ``groups.IV.h2c.fde_bwt.mean``. FDE in m, MR in %.
``reports/runs.csv`` holds the per-seed values behind them (the input of ``h2c-report tables``),
``reports/sweep.json`` the sweep and data counts they came from.
"""
from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import torch

from pipeline.data.frames import world_to_local
from pipeline.data.loader import load_samples
from pipeline.data.maps import load_scenario_map
from pipeline.io import atomic_path, write_json
from pipeline.params import ParamsError, get
from pipeline.report import figures
from pipeline.report.results import METRICS, Results, RunKey
from pipeline.report.tables import Cell, buffer_table, group_table, summarise, to_markdown
from pipeline.tasks import GROUPS, TASKS, Task
from pipeline.train.metrics import fde
from pipeline.train.model import HeatmapPredictor, ModelConfig, decode_endpoints
from pipeline.train.run import SNAPSHOT_DIR

REPORTS = Path("reports")
SHORTS = [t.short for t in TASKS]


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
    out: dict[str, Any] = {"groups": {}, "buffer_sizes": {}}
    rows = [*sweep.table_methods, *sweep.extra_methods, *sorted(results.reference)]
    for group in GROUPS:
        out["groups"][group] = {}
        for method in rows:
            buffer = sweep.buffer_of(method) if method in (*sweep.table_methods, *sweep.extra_methods) else 0
            sel = v.filter((pl.col("method") == method) & (pl.col("buffer") == buffer) & (pl.col("group") == group))
            out["groups"][group][method] = _cells(sel, METRICS)
    for method in sweep.methods:
        out["buffer_sizes"][method] = {}
        for b in sweep.buffer_sizes:
            sel = v.filter((pl.col("method") == method) & (pl.col("buffer") == b) & (pl.col("group") == "IV"))
            out["buffer_sizes"][method][f"bs{b}"] = _cells(sel, ("fde_bwt", "mr_bwt"))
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
    for name, key, scale, stem in (("R_FDE", "fde", 1.0, "per_task_fde"), ("R_MR", "mr", 100.0, "per_task_mr")):
        replay = {m: _last_row_means(results, m, sweep.main_buffer, name, scale) for m in sweep.methods}
        base = {m: _last_row_means(results, m, 0, name, scale) for m in ("vanilla", "joint")}
        base["cv"] = [results.reference["cv"][s][key] * scale for s in SHORTS]
        for suffix, cols in (("", replay), ("_baselines", base)):
            _write_csv(out / f"{stem}{suffix}.csv", ["task_index", "task", *cols],
                       [[i + 1, s, *(cols[m][i] for m in cols)] for i, s in enumerate(SHORTS)])
    v = results.values.filter(pl.col("group") == "IV")
    for metric, stem in (("fde_bwt", "bwt_by_buffer_fde"), ("mr_bwt", "bwt_by_buffer_mr")):
        rows = []
        for b in sweep.buffer_sizes:
            sel = v.filter((pl.col("buffer") == b) & (pl.col("metric") == metric))
            rows.append([b, *(sel.filter(pl.col("method") == m)["value"].mean() for m in sweep.methods)])
        _write_csv(out / f"{stem}.csv", ["buffer_size", *sweep.methods], rows)
    comp = results.composition.filter((pl.col("buffer") == sweep.main_buffer) & (pl.col("task") == SHORTS[0]))
    rows = []
    for i, after in enumerate(SHORTS):
        sel = comp.filter(pl.col("after") == after)
        rows.append([i + 1, after, *(sel.filter(pl.col("method") == m)["slots"].mean() for m in sweep.methods)])
    _write_csv(out / "memory_t1_slots.csv", ["after_task", "after", *sweep.methods], rows)


# -- Fig. 6 -----------------------------------------------------------------------------------------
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


def write_case_study(params: dict[str, Any], results: Results, path: Path) -> None:
    sweep = results.sweep
    cs = get(params, "report.case_study")
    task = next((t for t in TASKS if t.short == cs["task"]), None)
    if task is None:
        raise ParamsError(f"params.yaml: report.case_study.task {cs['task']!r} is not one of {', '.join(SHORTS)}")
    after = [k for k in get(params, "train.snapshots") if 1 <= k <= len(TASKS)]
    if not after:
        raise ParamsError("params.yaml: train.snapshots is empty; the case study (report.case_study) needs at least one")
    samples = load_samples(Path(get(params, "data.samples_dir")) / "val" / f"{task.scenario}.parquet")
    travel = float(cs["min_travel"])
    moved = np.flatnonzero(np.linalg.norm(samples.tensors["target"].numpy(), axis=1) >= travel)
    if moved.size == 0:
        raise ParamsError(
            f"params.yaml: report.case_study.min_travel {travel} m: no test case of {task.short} travels that far in 3 s"
        )
    row = int(moved[0])
    case = {k: v[row : row + 1] for k, v in samples.tensors.items()}
    meta = samples.meta.row(row, named=True)
    model_cfg = ModelConfig.from_params(params)
    seed = sweep.seeds[0]
    panels = []
    for method in cs["methods"]:
        key = RunKey(method, sweep.buffer_of(method), seed)
        row_panels = []
        for k in after:
            snap = sweep.run_dir(key) / SNAPSHOT_DIR / f"model_T{k}.pt"
            if not snap.is_file():
                raise ParamsError(
                    f"{snap}: missing model snapshot ({key.describe()}, after {k} tasks); train.snapshots must list {k} "
                    f"and the run must be made with it: `dvc repro {key.stage}`"
                )
            model = HeatmapPredictor(model_cfg, case["raster"].shape[1])
            model.load_state_dict(torch.load(snap, map_location="cpu", weights_only=True))
            model.eval()
            with torch.no_grad():
                logits = model(case)
            ends = decode_endpoints(logits)
            row_panels.append({
                "heatmap": torch.sigmoid(logits[0]).numpy(), "endpoints": ends[0].numpy(),
                "fde": float(fde(ends, case["target"])[0]), "agents": case["agents"][0].numpy(),
                "valid": case["agents_valid"][0].numpy(), "future": case["future"][0].numpy(),
            })
        panels.append(row_panels)
    lanes = _lanes_local(Path(get(params, "data.maps_dir")), task, np.array([meta["origin_x"], meta["origin_y"]]),
                         float(meta["origin_psi"]))
    title = (f"Fig. 6: case {meta['case_id']} (track {meta['track_id']}) of T{task.index + 1} {task.short}, seed {seed}; "
             "red: predicted heatmap, x: endpoints, green: ground truth")
    figures.case_study(panels, cs["methods"], after, lanes, title, path)


def write_figures(params: dict[str, Any], results: Results, fig_dir: Path) -> None:
    """Figs. 5-8 and the memory composition into ``fig_dir``."""
    figures.r_matrices(results, fig_dir / "fig5_R_matrices.png")
    figures.per_task(results, fig_dir / "fig7_per_task.png")
    figures.bwt_by_buffer(results, fig_dir / "fig8_bwt_by_buffer.png")
    figures.buffer_composition(results, fig_dir / "buffer_composition.png")
    write_case_study(params, results, fig_dir / "fig6_case_study.png")


# -- README -----------------------------------------------------------------------------------------
def readme(results: Results, params: dict[str, Any], train_samples: int, confidence: float) -> str:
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
        f"Data: {source}; {train_samples:,} training samples over the {len(TASKS)} tasks; "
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
    for key in ("II", "III"):
        parts.append(to_markdown(group_table(key, results.values, sweep, confidence)))
    parts.append(to_markdown(buffer_table(results.values, sweep, confidence, train_samples)))
    parts += [
        "## Figures",
        "",
        "![Fig. 5](figures/fig5_R_matrices.png)",
        "",
        "![Fig. 7](figures/fig7_per_task.png)",
        "",
        "![Fig. 8](figures/fig8_bwt_by_buffer.png)",
        "",
        "![Fig. 6](figures/fig6_case_study.png)",
        "",
        "![Memory composition](figures/buffer_composition.png)",
        "",
    ]
    return "\n".join(parts)


def aggregate(params: dict[str, Any], results: Results, train_samples: int, out: Path = REPORTS) -> None:
    """Write every file of ``reports/`` (see the module docstring)."""
    confidence = float(get(params, "report.confidence"))
    if not 0.0 < confidence < 1.0 or math.isnan(confidence):
        raise ParamsError(f"params.yaml: report.confidence must be in (0, 1), got {confidence!r}")
    write_json(out / "metrics.json", metrics_json(results))
    write_json(out / "sweep.json", {**results.sweep.to_json(), "train_samples": train_samples, "confidence": confidence})
    with atomic_path(out / "runs.csv") as tmp:
        results.values.sort("method", "buffer", "seed", "group", "metric").write_csv(tmp)
    write_plots(results, out / "plots")
    write_figures(params, results, out / "figures")
    with atomic_path(out / "README.md") as tmp:
        tmp.write_text(readme(results, params, train_samples, confidence))
