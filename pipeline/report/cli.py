"""``h2c-report``: the tables and figures of ``reports/`` in a terminal, as markdown, LaTeX or CSV.

``tables`` and ``paper`` read ``reports/runs.csv`` and ``reports/sweep.json`` (committed, so they
work in a fresh clone without rerunning anything); ``plots`` rebuilds the figures from the run
directories; ``diff`` compares ``reports/metrics.json`` at two git revisions through DVC's API.
"""
from __future__ import annotations

import json
import sys
from enum import Enum
from pathlib import Path
from typing import Any, Optional

import polars as pl
import typer
from rich.console import Console
from rich.table import Table as RichTable

from pipeline.errors import InputError, clean_errors
from pipeline.io import atomic_path
from pipeline.report.results import LABELS, Sweep
from pipeline.report.tables import (
    GROUP_TABLES,
    Cell,
    Row,
    Table,
    buffer_table,
    group_table,
    to_csv,
    to_latex,
    to_markdown,
    to_rich,
)
from pipeline.tasks import GROUPS

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Tables and figures of the H2C reproduction.")
PAPER_FILE = Path("data/paper_results.json")
#: The paper's method names -> this project's.
PAPER_METHODS = {"Vanilla": "vanilla", "A-GEM": "agem", "DER": "der", "GSS": "gss", "H2C": "h2c", "Joint": "joint"}


class Format(str, Enum):
    rich = "rich"
    markdown = "markdown"
    latex = "latex"
    csv = "csv"


class Metric(str, Enum):
    fde = "fde"
    mr = "mr"


def _load(reports: Path) -> tuple[pl.DataFrame, Sweep, dict[str, Any]]:
    runs, sweep_file = reports / "runs.csv", reports / "sweep.json"
    for path in (runs, sweep_file):
        if not path.is_file():
            raise InputError(f"{path}: not found; make the reports with `dvc repro aggregate` (or `make repro`)")
    try:
        meta = json.loads(sweep_file.read_text())
        sweep = Sweep.from_json(meta)
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise InputError(f"{sweep_file}: not a sweep description written by `aggregate` ({str(exc)[:60]})") from None
    try:
        values = pl.read_csv(runs, schema={"method": pl.String, "buffer": pl.Int64, "seed": pl.Int64,
                                           "group": pl.String, "metric": pl.String, "value": pl.Float64})
    except (pl.exceptions.ComputeError, pl.exceptions.SchemaError, OSError) as exc:
        raise InputError(f"{runs}: not the per-seed table written by `aggregate` ({str(exc)[:60]})") from None
    expected = {(m, b, s) for m, b, s in ((k.method, k.buffer, k.seed) for k in sweep.runs())}
    found = set(values.select("method", "buffer", "seed").unique().iter_rows())
    missing = sorted(expected - found)
    if missing:
        m, b, s = missing[0]
        raise InputError(
            f"{runs}: no values of method {m}, seed {s}, buffer {b} ({len(missing)} run(s) missing); "
            "rerun `dvc repro aggregate`"
        )
    return values, sweep, meta


def _tables(values: pl.DataFrame, sweep: Sweep, meta: dict[str, Any], groups: list[str],
            metrics: list[str]) -> list[Table]:
    confidence = float(meta.get("confidence", 0.95))
    out = [group_table(key, values, sweep, confidence, tuple(groups)) for key, (fam, _) in GROUP_TABLES.items()
           if fam in metrics]
    if "IV" in groups:
        for metric in metrics:
            out.append(buffer_table(values, sweep, confidence, meta.get("train_samples"), metric=f"{metric}_bwt"))
    return out


def _emit(tables: list[Table], fmt: Format, out: Optional[Path], console: Console) -> None:
    if fmt is Format.rich:
        if out is not None:
            raise InputError("--out needs --format markdown, latex or csv (rich is for the terminal)")
        for t in tables:
            console.print(to_rich(t))
            console.print()
        return
    text = to_csv(tables) if fmt is Format.csv else "\n".join(
        (to_markdown if fmt is Format.markdown else to_latex)(t) for t in tables
    )
    if out is None:
        sys.stdout.write(text)
        return
    if out.is_dir():
        raise InputError(f"--out {out}: is a directory; give a file name")
    with atomic_path(out) as tmp:
        tmp.write_text(text)
    console.print(f"wrote {out}", highlight=False)


def _check_groups(group: Optional[list[str]]) -> list[str]:
    groups = group or list(GROUPS)
    bad = [g for g in groups if g not in GROUPS]
    if bad:
        raise InputError(f"--group {bad[0]!r}: expected one of {', '.join(GROUPS)}")
    return [g for g in GROUPS if g in groups]


FORMAT = typer.Option(Format.rich, "--format", "-f", help="rich (terminal), markdown, latex or csv.")
GROUP = typer.Option(None, "--group", "-g", help="Group(s) I..IV (repeat the option; default: all).")
METRIC = typer.Option(None, "--metric", "-m", help="fde or mr (default: both).")
OUT = typer.Option(None, "--out", "-o", help="Write to this file instead of the terminal.")
REPORTS = typer.Option(Path("reports"), "--reports", help="The reports directory.")


@app.command()
@clean_errors
def tables(fmt: Format = FORMAT, group: Optional[list[str]] = GROUP, metric: Optional[list[Metric]] = METRIC,
           out: Optional[Path] = OUT, reports: Path = REPORTS) -> None:
    """Tables II (FDE), III (MR) per group and IV (Group IV BWT by buffer size): mean ± std over seeds."""
    values, sweep, meta = _load(reports)
    metrics = [m.value for m in metric] if metric else ["fde", "mr"]
    _emit(_tables(values, sweep, meta, _check_groups(group), metrics), fmt, out, Console(stderr=out is None and fmt is not Format.rich))


def _paper_tables(paper: dict[str, Any], groups: list[str], metrics: list[str]) -> list[Table]:
    source = "paper (Lin et al., IEEE T-ITS; 10 runs on INTERACTION)"
    out = []
    for key, (family, title) in GROUP_TABLES.items():
        if family not in metrics:
            continue
        values = paper["tables"][key]["values"]
        rows = []
        for name, per_group in values.items():
            cells = []
            for g in groups:
                for kind in ("avg", "bwt"):
                    v = per_group.get(g, {}).get(f"{family}_{kind}")
                    cells.append(Cell(v["mean"], v["std"], 10) if v else Cell(None, None, 0))
            rows.append(Row(PAPER_METHODS.get(name, name), name, cells))
        columns = [f"{g} {family.upper()}-{kind.upper()}" for g in groups for kind in ("avg", "bwt")]
        out.append(Table(key, f"Table {key}, {source}: {paper['tables'][key]['title']}", "Published values.", columns, [rows]))
    if "IV" in groups and "fde" in metrics:
        values = paper["tables"]["IV"]["values"]
        sizes = sorted({int(b) for per in values.values() for b in per})
        rows = [Row(PAPER_METHODS.get(n, n), n, [Cell(per[str(b)]["mean"], per[str(b)]["std"], 10) if str(b) in per
                                                  else Cell(None, None, 0) for b in sizes]) for n, per in values.items()]
        out.append(Table("IV", f"Table IV, {source}: {paper['tables']['IV']['title']}", "Published values.",
                         [str(b) for b in sizes], [rows]))
    return out


@app.command()
@clean_errors
def paper(fmt: Format = FORMAT, group: Optional[list[str]] = GROUP, metric: Optional[list[Metric]] = METRIC,
          out: Optional[Path] = OUT, reports: Path = REPORTS,
          paper_file: Path = typer.Option(PAPER_FILE, "--paper-file", help="The paper's published tables.")) -> None:
    """The paper's published Tables II-IV beside this project's, same layout, each labelled."""
    if not paper_file.is_file():
        raise InputError(f"{paper_file}: the paper's tables are missing (they ship with the project)")
    published = json.loads(paper_file.read_text())
    groups = _check_groups(group)
    metrics = [m.value for m in metric] if metric else ["fde", "mr"]
    values, sweep, meta = _load(reports)
    ours = _tables(values, sweep, meta, groups, metrics)
    for t in ours:
        t.title = "this project: " + t.title
    theirs = _paper_tables(published, groups, metrics)
    pairs = []
    for t in theirs:
        pairs.append(t)
        pairs += [o for o in ours if o.key == t.key and (t.key != "IV" or "FDE" in o.title)]
    console = Console(stderr=out is None and fmt is not Format.rich)
    if fmt is Format.rich:
        console.print(f"[bold]Source:[/] {published['source']}")
    _emit(pairs, fmt, out, console)


@app.command()
@clean_errors
def plots(params: Path = typer.Option(Path("params.yaml"), "--params", help="Parameters file."),
          reports: Path = REPORTS) -> None:
    """Regenerate the figures of reports/figures/ from the run directories (the aggregate stage's figures)."""
    from pipeline.params import load_params
    from pipeline.report.aggregate import write_figures
    from pipeline.report.results import load_results

    p = load_params(params)
    write_figures(p, load_results(Sweep.from_params(p)), reports / "figures")
    Console().print(f"figures written to {reports / 'figures'}/")


def _flatten(metrics: dict[str, Any]) -> dict[tuple[str, str, str], float]:
    """``groups.<g>.<method>.<metric>.mean`` and ``buffer_sizes.<method>.<bs>.<metric>.mean`` -> {(column, method, metric)}."""
    flat: dict[tuple[str, str, str], float] = {}
    for g, per in (metrics.get("groups") or {}).items():
        for method, values in per.items():
            for metric, v in values.items():
                if isinstance(v, dict) and v.get("mean") is not None:
                    flat[(g, method, metric)] = float(v["mean"])
    for method, per in (metrics.get("buffer_sizes") or {}).items():
        for bs, values in per.items():
            for metric, v in values.items():
                if isinstance(v, dict) and v.get("mean") is not None:
                    flat[(f"IV {bs}", method, metric)] = float(v["mean"])
    return flat


def _metrics_at(rev: Optional[str], target: str) -> dict[str, Any]:
    import dvc.api
    from dvc.exceptions import DvcException

    where = f"{target} at {rev or 'the workspace'}"
    try:
        shown = dvc.api.metrics_show(target, rev=rev)
    except FileNotFoundError:
        raise InputError(f"{where}: not found (no reports at that revision: `dvc repro aggregate`, then commit)") from None
    except (DvcException, OSError) as exc:
        raise InputError(f"{where}: {str(exc)[:120]}") from None
    if not shown:
        raise InputError(f"{where}: no metrics (was `dvc repro aggregate` run and committed there?)")
    return shown


@app.command()
@clean_errors
def diff(a_rev: str = typer.Argument(..., help="Old git revision (e.g. HEAD~1)."),
         b_rev: Optional[str] = typer.Argument(None, help="New git revision (default: the workspace)."),
         metric: Optional[list[Metric]] = METRIC,
         target: str = typer.Option("reports/metrics.json", "--target", help="Metrics file to compare."),
         params: Path = typer.Option(Path("params.yaml"), "--params", help="Parameters file (train.runs_dir, "
                                                                           "report.confidence).")) -> None:
    """This project's tables at two revisions: every changed cell as old → new (Δ), one table per metric;
    then, from the runs' per-seed numbers paired by seed, whether each change is beyond seed noise."""
    old, new = _flatten(_metrics_at(a_rev, target)), _flatten(_metrics_at(b_rev, target))
    families = [m.value for m in metric] if metric else ["fde", "mr"]
    console = Console()
    changed = 0
    for fam in families:
        for kind in ("avg", "bwt"):
            name = f"{fam}_{kind}"
            cols = sorted({c for c, _, m in (*old, *new) if m == name}, key=lambda c: (len(c.split()[0]), c))
            methods = list(dict.fromkeys(me for _, me, m in (*old, *new) if m == name))
            table = RichTable(title=f"{name.replace('_', '-').upper()}: {a_rev} → {b_rev or 'workspace'}",
                              title_justify="left")
            table.add_column("method")
            for c in cols:
                table.add_column(c, justify="right")
            any_row = False
            for me in methods:
                cells = []
                for c in cols:
                    o, n = old.get((c, me, name)), new.get((c, me, name))
                    if o is None and n is None:
                        cells.append("")
                    elif o is None or n is None:
                        cells.append(f"{'–' if o is None else f'{o:.2f}'} → {'–' if n is None else f'{n:.2f}'}")
                        changed += 1
                    elif abs(n - o) > 1e-12:
                        cells.append(f"{o:.2f} → {n:.2f} ([{'red' if n > o else 'green'}]{n - o:+.2f}[/])")
                        changed += 1
                    else:
                        cells.append(f"[dim]{n:.2f}[/]")
                table.add_row(LABELS.get(me, me), *cells)
                any_row = True
            if any_row:
                console.print(table)
    console.print(f"{changed} cell(s) changed" if changed else "no change")
    if changed:
        _noise_verdict(a_rev, b_rev, families, params, console)


def _noise_verdict(a_rev: str, b_rev: Optional[str], families: list[str], params: Path, console: Console) -> None:
    from pipeline.params import get, load_params
    from pipeline.report.seed_diff import seed_diffs, verdict

    p = load_params(params)
    confidence = float(get(p, "report.confidence", str(params)))
    diffs = [d for d in seed_diffs(a_rev, b_rev, str(get(p, "train.runs_dir", str(params))), confidence)
             if d.metric.split("_")[0] in families and d.mean != 0.0]
    table = RichTable(title=f"per-seed paired differences (new − old), {confidence:.0%} t interval over seeds",
                      title_justify="left")
    for column in ("group", "method", "buffer", "metric", "seeds", "mean Δ", "interval", "verdict"):
        table.add_column(column)
    for d in sorted(diffs, key=lambda d: (d.group, d.method, d.buffer, d.metric)):
        table.add_row(d.group, LABELS.get(d.method, d.method), str(d.buffer), d.metric, str(d.n), f"{d.mean:+.3f}",
                      f"±{d.half:.3f}" if d.n >= 2 else "–",
                      "[red]beyond seed noise[/]" if d.beyond_noise else "within seed noise")
    if diffs:
        console.print(table)
    v = verdict(diffs, confidence)
    console.print(f"{v.beyond} of {v.changed} changed per-seed summaries beyond seed noise; chance alone gives "
                  f"{v.expected:.1f} on average, up to {v.limit} (99th percentile): "
                  + ("more than chance: another result" if v.another_result
                     else "no more than chance: within seed noise, as another machine or library build gives"),
                  highlight=False)
