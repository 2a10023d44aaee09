"""Aggregation maths, tables and the h2c-report CLI on hand-made run outputs."""
from __future__ import annotations

import csv
import io
import math
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import polars as pl
import yaml
import pytest
import torch
from typer.testing import CliRunner

from pipeline.io import write_json
from pipeline.report.cli import app
from pipeline.report.results import MissingRunError, Results, RunKey, Sweep, load_results
from pipeline.report.tables import beyond_noise, buffer_table, group_table, summarise, to_csv, to_latex, to_markdown
from pipeline.report.aggregate import metrics_json, write_plots
from pipeline.tasks import PAPER_STREAM
from pipeline.metric import declared
from pipeline.train.metrics import FDE, MISS_RATE, group_summary
from pipeline.train.reference import constant_turn_rate_and_acceleration, constant_velocity, evaluate_reference

ROOT = Path(__file__).resolve().parents[1]
N = len(PAPER_STREAM.tasks)
SHORTS = [t.short for t in PAPER_STREAM.tasks]


def sweep(tmp_path: Path, seeds: tuple[int, ...] = (0, 1, 2)) -> Sweep:
    return Sweep(seeds=seeds, main_buffer=10, methods=("der", "h2c"), buffer_sizes=(10, 20), extra_methods=("er",),
                 runs_dir=tmp_path / "runs", memory_free=("vanilla", "joint", "lwf"),
                 labels={m: m.upper() for m in ("vanilla", "der", "h2c", "er", "joint", "lwf", "cv")}, metrics=declared())


def matrix(diag: float, forget: float) -> np.ndarray:
    """R with ``diag`` on the diagonal and ``diag + forget * (c - i)`` below it (error grows with age)."""
    R = np.full((N, N), np.nan)
    for c in range(N):
        for i in range(c + 1):
            R[c, i] = diag + forget * (c - i)
    return R


def write_run(sw: Sweep, key: RunKey, R_fde: np.ndarray, R_mr: np.ndarray, rows: list[int] | None = None) -> None:
    rows = list(range(N)) if rows is None else rows
    out = sw.run_dir(key)
    done = {g: n for g, n in PAPER_STREAM.groups.items() if n - 1 in rows}
    groups = group_summary({"R_FDE": R_fde, "R_MR": R_mr, "R_MR2m": R_mr}, done) if done else {}
    if key.method == "joint":
        for g in groups.values():
            for k in list(g):
                if k.endswith("bwt"):
                    g[k] = None
    to_json = lambda M: [[None if np.isnan(v) else float(v) for v in r] for r in M]  # noqa: E731
    write_json(out / "metrics.json", {
        "method": key.method, "seed": key.seed, "buffer_size": key.buffer, "tasks": SHORTS, "rows_done": rows,
        "R_FDE": to_json(R_fde), "R_MR": to_json(R_mr), "R_MR2m": to_json(R_mr),
        "groups": {g: {k: (None if v is None or (isinstance(v, float) and math.isnan(v)) else v) for k, v in s.items()}
                   for g, s in groups.items()},
    })
    slots = {s: (key.buffer // N if key.buffer else 0) for s in SHORTS}
    write_json(out / "buffer.json", {"tasks": SHORTS, "after_each_task": [{"after": s, "slots": slots} for s in SHORTS]})


def write_reference(sw: Sweep, fde: float = 3.0, mr: float = 0.5) -> None:
    per = {s: {"fde": fde, "mr": mr, "mr_2m": mr, "n": 10} for s in SHORTS}
    write_json(sw.runs_dir / "reference" / "metrics.json",
               {"tasks": SHORTS, "train_samples": {s: 100 for s in SHORTS}, "predictors": {"cv": per}})


def write_all(sw: Sweep, forget: dict[str, float], noise: float = 0.0) -> None:
    """Every run of ``sw``: method m forgets ``forget[m]`` m per task of age, plus a per-seed offset ``noise * seed``."""
    for key in sw.runs():
        f = forget.get(key.method, 0.1) * (1.0 if key.buffer in (0, sw.main_buffer) else 0.5)
        off = noise * (key.seed - 1) * (1 if key.method == "h2c" else -1)
        write_run(sw, key, matrix(1.0 + off, f + off / 10), matrix(0.2, f / 10))
    write_reference(sw)


# -- aggregation maths ------------------------------------------------------------------------------
def test_results_hold_avg_bwt_of_hand_made_matrices_and_std_over_seeds(tmp_path: Path) -> None:
    sw = sweep(tmp_path)
    write_all(sw, {"vanilla": 0.5, "der": 0.2, "h2c": 0.1, "joint": 0.0, "er": 0.3}, noise=0.1)
    res = load_results(sw)
    v = res.values
    one = v.filter((pl.col("method") == "vanilla") & (pl.col("seed") == 1) & (pl.col("group") == "I"))
    got = dict(zip(one["metric"], one["value"]))
    # Group I (5 tasks), R[c, i] = 1 + 0.5 (c - i): AVG = mean_i (1 + 0.5 (4 - i)) = 2.0; BWT = mean_{i<4} 0.5 (4 - i) = 1.25
    assert got["fde_avg"] == pytest.approx(2.0) and got["fde_bwt"] == pytest.approx(1.25)
    assert got["mr_avg"] == pytest.approx(100 * (0.2 + 0.05 * 2)) and got["mr_bwt"] == pytest.approx(100 * 0.125)
    # Joint has no BWT row at all, only AVG
    joint = set(v.filter(pl.col("method") == "joint")["metric"].unique())
    assert joint == {"fde_avg", "mr_avg", "mr_2m_avg"}
    # std over seeds: h2c's FDE-AVG of group I is 1 + off + 0.1 * 2 + ..., off = 0.1 (seed - 1) -> offsets -0.1, 0, 0.1
    m = metrics_json(res)
    cell = m["groups"]["I"]["h2c"]["fde_avg"]
    per_seed = [1 + o + (0.1 + o / 10) * 2 for o in (-0.1, 0.0, 0.1)]
    assert cell["n"] == 3 and cell["mean"] == pytest.approx(np.mean(per_seed))
    assert cell["std"] == pytest.approx(np.std(per_seed, ddof=1))
    assert "fde_bwt" not in m["groups"]["IV"]["joint"]
    # references: AVG is the task mean, BWT 0 (they do not learn)
    assert m["groups"]["II"]["cv"]["fde_avg"]["mean"] == pytest.approx(3.0)
    assert m["groups"]["II"]["cv"]["mr_bwt"]["mean"] == 0.0
    # Table IV keys: buffer_sizes.<method>.bs<size>
    assert set(m["buffer_sizes"]["h2c"]) == {"bs10", "bs20"}


def test_summarise_and_paired_interval() -> None:
    cell = summarise({0: 1.0, 1: 2.0, 2: 3.0})
    assert (cell.mean, cell.std, cell.n) == (2.0, 1.0, 3)
    assert summarise({0: 4.0}).std is None and summarise({}).mean is None
    best = {0: 1.0, 1: 1.1, 2: 0.9, 3: 1.0}
    # the runner-up is worse by 0.5 +- 0.01 on every seed: beyond noise
    assert beyond_noise(best, {s: v + 0.5 + 0.01 * (s % 2) for s, v in best.items()}, 0.95)
    # worse on average but not consistently (paired differences +0.6, -0.4, +0.5, -0.3): within noise
    assert not beyond_noise(best, {0: 1.6, 1: 0.7, 2: 1.4, 3: 0.7}, 0.95)
    # one shared seed is never enough
    assert not beyond_noise({0: 1.0}, {0: 5.0}, 0.95)


def test_best_is_marked_and_significance_only_when_beyond_noise(tmp_path: Path) -> None:
    sw = sweep(tmp_path)
    # h2c clearly best: it forgets least, consistently on every seed
    write_all(sw, {"vanilla": 0.5, "der": 0.3, "h2c": 0.05, "joint": 0.0, "er": 0.4}, noise=0.01)
    table = group_table(FDE, load_results(sw).values, sw, 0.95)
    main, extra, refs = table.sections
    assert [r.method for r in main] == ["vanilla", "der", "h2c", "joint"] and [r.method for r in extra] == ["er", "lwf"]
    assert [r.method for r in refs] == ["cv"]
    h2c = next(r for r in main if r.method == "h2c")
    bwt_cols = [j for j, c in enumerate(table.columns) if c.endswith("BWT")]
    assert all(h2c.cells[j].best and h2c.cells[j].significant for j in bwt_cols)
    # Joint (fde_avg 1.0, no forgetting) is never marked, though its AVG is the lowest
    assert not any(c.best for r in main if r.method == "joint" for c in r.cells)
    # now h2c and der are within seed noise of each other: best marked, no dagger
    sw2 = sweep(tmp_path / "b")
    write_all(sw2, {"vanilla": 0.5, "der": 0.1, "h2c": 0.1, "joint": 0.0, "er": 0.4}, noise=0.3)
    table2 = group_table(FDE, load_results(sw2).values, sw2, 0.95)
    marked = [c for s in table2.sections for r in s for c in r.cells if c.best]
    assert marked and not any(c.significant for c in marked)


def test_renderers_markdown_latex_csv(tmp_path: Path) -> None:
    sw = sweep(tmp_path)
    write_all(sw, {"vanilla": 0.5, "der": 0.3, "h2c": 0.05, "joint": 0.0, "er": 0.4}, noise=0.01)
    values = load_results(sw).values
    tables = [group_table(FDE, values, sw, 0.95), group_table(MISS_RATE, values, sw, 0.95),
              buffer_table(values, sw, 0.95, train_samples=800, metric=FDE)]
    md = to_markdown(tables[0])
    lines = [ln for ln in md.splitlines() if ln.startswith("|")]
    widths = {ln.count("|") for ln in lines}
    assert len(widths) == 1 and re.fullmatch(r"\|---\|(---:\|)+", lines[1])
    assert "**" in md and "±" in md
    tex = to_latex(tables[2])
    assert tex.count(r"\begin{tabular}") == 1 and tex.count(r"\end{tabular}") == 1
    body = [ln for ln in tex.splitlines() if ln.endswith(r"\\")]
    assert {ln.count("&") for ln in body} == {len(tables[2].columns)}
    assert r"\textbf{" in tex and r"$\pm$" in tex and "(1.2 \\%)" in tex  # 10 / 800 samples
    engine = shutil.which("pdflatex")
    if engine:  # compile it where a TeX engine is installed (Debian: texlive-latex-base, texlive-latex-recommended)
        doc = tmp_path / "t.tex"
        doc.write_text("\\documentclass{article}\\usepackage{booktabs}\\begin{document}\n" + tex + "\\end{document}\n")
        proc = subprocess.run([engine, "-interaction=nonstopmode", "-halt-on-error", doc.name], cwd=tmp_path,
                              capture_output=True, text=True)
        assert proc.returncode == 0, proc.stdout[-2000:]
    rows = list(csv.DictReader(io.StringIO(to_csv(tables))))
    cell = next(r for r in rows if r["table"] == "IV" and r["method"] == "h2c" and r["column"].startswith("10 "))
    ref = next(c for r in tables[2].sections[0] if r.method == "h2c" for c in r.cells[:1])
    assert float(cell["mean"]) == ref.mean and int(cell["n"]) == 3 and cell["best"] == "True"


def test_missing_and_incomplete_runs_are_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The command that makes a missing run names its stage as DVC's own index has it (a main row, an extra row)."""
    sw = sweep(tmp_path)
    write_all(sw, {})
    shutil.copy(ROOT / "dvc.yaml", tmp_path)
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    params["train"]["runs_dir"] = "runs"
    params["sweep"] |= {"seeds": list(sw.seeds), "main_buffer": sw.main_buffer, "methods": list(sw.methods),
                        "buffer_sizes": list(sw.buffer_sizes), "extra_methods": list(sw.extra_methods)}
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    subprocess.run(["dvc", "init", "--no-scm", "-q"], cwd=tmp_path, check=True)
    monkeypatch.chdir(tmp_path)
    (sw.run_dir(RunKey("h2c", 20, 1)) / "metrics.json").unlink()
    with pytest.raises(MissingRunError, match=r"missing run \(method h2c, seed 1, buffer 20\); make it with `dvc repro train@h2c-20-1`"):
        load_results(sw)
    write_run(sw, RunKey("h2c", 20, 1), matrix(1, 0), matrix(0.1, 0))
    (sw.run_dir(RunKey("er", 10, 2)) / "metrics.json").unlink()
    with pytest.raises(MissingRunError, match=r"missing run \(method er, seed 2, buffer 10\); make it with `dvc repro train-extra@er-2`"):
        load_results(sw)
    write_run(sw, RunKey("er", 10, 2), matrix(1, 0), matrix(0.1, 0))
    write_run(sw, RunKey("h2c", 20, 1), matrix(1, 0), matrix(0.1, 0), rows=[0, 1, 2, 3, 4])
    with pytest.raises(MissingRunError, match=r"incomplete run \(method h2c, seed 1, buffer 20\): 5 of 8 tasks done, groups II, III, IV"):
        load_results(sw)


def test_plots_are_tidy_csvs(tmp_path: Path) -> None:
    sw = sweep(tmp_path)
    write_all(sw, {"vanilla": 0.5, "der": 0.3, "h2c": 0.05, "joint": 0.0, "er": 0.4})
    write_plots(load_results(sw), tmp_path / "plots")
    per_task = pl.read_csv(tmp_path / "plots" / "per_task_fde.csv")
    assert per_task.columns == ["task_index", "task", "der", "h2c"] and per_task["task"].to_list() == SHORTS
    # after 8 tasks, task i was learnt 7 - i tasks ago: FDE 1 + 0.05 (7 - i)
    assert per_task["h2c"].to_list() == pytest.approx([1 + 0.05 * (7 - i) for i in range(N)])
    bwt = pl.read_csv(tmp_path / "plots" / "bwt_by_buffer_mr.csv")
    assert bwt["buffer_size"].to_list() == [10, 20]


# -- CLI --------------------------------------------------------------------------------------------
def write_reports(results: Results, reports: Path, train_samples: int) -> Path:
    """The files of ``reports/`` that `h2c-report tables` reads (runs.csv, metrics.json, sweep.json), as aggregate
    writes them."""
    reports.mkdir()
    results.values.write_csv(reports / "runs.csv")
    write_json(reports / "metrics.json", metrics_json(results))
    write_json(reports / "sweep.json", {**results.sweep.to_json(), "train_samples": train_samples, "confidence": 0.95})
    return reports


def _reports(tmp_path: Path) -> Path:
    sw = sweep(tmp_path)
    write_all(sw, {"vanilla": 0.5, "der": 0.3, "h2c": 0.05, "joint": 0.0, "er": 0.4}, noise=0.01)
    return write_reports(load_results(sw), tmp_path / "reports", 800)


def test_h2c_report_tables_formats(tmp_path: Path) -> None:
    reports = _reports(tmp_path)
    runner = CliRunner()
    rich = runner.invoke(app, ["tables", "--reports", str(reports)])
    assert rich.exit_code == 0, rich.output
    assert "Table II" in rich.output and "Table IV" in rich.output and "H2C" in rich.output
    out = tmp_path / "t.csv"
    res = runner.invoke(app, ["tables", "--reports", str(reports), "-f", "csv", "-g", "IV", "-m", "fde", "--out", str(out)])
    assert res.exit_code == 0, res.output
    rows = list(csv.DictReader(out.open()))
    assert {r["table"] for r in rows} == {"II", "IV"} and all(r["column"].startswith(("IV", "10", "20")) for r in rows)
    md = runner.invoke(app, ["tables", "--reports", str(reports), "-f", "markdown", "-m", "mr"])
    assert md.exit_code == 0 and "Table III" in md.output and "Table II:" not in md.output
    paper = runner.invoke(app, ["paper", "--reports", str(reports), "-f", "markdown", "-g", "I"])
    assert paper.exit_code == 0, paper.output
    assert "paper (Lin et al." in paper.output and "this project:" in paper.output and "2.45 ± 0.27" in paper.output
    bad = runner.invoke(app, ["tables", "--reports", str(tmp_path / "nowhere")])
    assert bad.exit_code == 1 and "dvc repro aggregate" in bad.output and "Traceback" not in bad.output
    bad_group = runner.invoke(app, ["tables", "--reports", str(reports), "-g", "V"])
    assert bad_group.exit_code == 1 and "--group 'V'" in bad_group.output


# -- reference predictors ---------------------------------------------------------------------------
def _track(xy: np.ndarray, heading: np.ndarray, future: np.ndarray, speed: float) -> dict[str, torch.Tensor]:
    v = speed * np.stack([np.cos(heading), np.sin(heading)], 1)
    feats = np.concatenate([xy, v, np.cos(heading)[:, None], np.sin(heading)[:, None], np.full((10, 3), [4.5, 1.8, 1.0])], 1)
    agents = torch.zeros(1, 2, 10, 9)
    agents[0, 0] = torch.tensor(feats, dtype=torch.float32)
    end = future[-1]
    return {"agents": agents, "agents_valid": torch.ones(1, 2, 10, dtype=torch.bool),
            "target": torch.tensor(end[None], dtype=torch.float32), "future": torch.tensor(future[None], dtype=torch.float32),
            "speed_final": torch.tensor([8.0]), "heading_final": torch.tensor([math.pi / 2])}


def test_constant_velocity_is_exact_on_a_straight_line() -> None:
    t = np.arange(-9, 1) * 0.1  # frames 1..10, t_c = 0
    xy = np.stack([np.zeros(10), 8.0 * t], 1)
    future = np.stack([np.zeros(30), 8.0 * np.arange(1, 31) * 0.1], 1)
    batch = _track(xy, np.full(10, math.pi / 2), future, 8.0)
    assert constant_velocity(batch)[0, 0].tolist() == pytest.approx([0.0, 24.0], abs=1e-5)
    result = evaluate_reference("cv", batch)
    assert result["fde"] == pytest.approx(0.0, abs=1e-5) and result["mr"] == 0.0 and result["n"] == 1


def test_ctra_follows_a_circle_that_cv_cuts() -> None:
    radius, speed = 20.0, 8.0
    omega = speed / radius
    t = np.arange(-9, 31) * 0.1
    # circle through the origin, heading +y at t = 0, turning left (towards -x)
    ang = omega * t
    xy = np.stack([radius * (np.cos(ang) - 1), radius * np.sin(ang)], 1)
    heading = math.pi / 2 + ang
    batch = _track(xy[:10], heading[:10], xy[10:], speed)
    ctra = evaluate_reference("ctra", batch)["fde"]
    cv = evaluate_reference("cv", batch)["fde"]
    assert ctra < 0.05 and cv > 5.0
    assert constant_turn_rate_and_acceleration(batch).shape == (1, 1, 2)
