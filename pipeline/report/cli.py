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
from collections.abc import Callable
from typing import Any, Optional

import polars as pl
import typer
from rich.console import Console
from rich.table import Table as RichTable

from pipeline.errors import InputError, clean_errors
from pipeline.io import atomic_path
from pipeline.report.claims import HEADLINE_FDE, HEADLINE_MR, headline, paper_headline
from pipeline.metric import Metric
from pipeline.report.results import (
    MEMORY_FILE,
    MEMORY_SCHEMA,
    PAPER_FILE,
    VALUES_SCHEMA,
    Sweep,
    load_paper,
)
from pipeline.report.tables import (
    Cell,
    Row,
    Table,
    buffer_table,
    data_table,
    group_table,
    mark_best,
    to_csv,
    to_latex,
    to_markdown,
    to_rich,
)

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Tables and figures of the H2C reproduction.")
#: The paper's method names -> this project's.
PAPER_METHODS = {"Vanilla": "vanilla", "A-GEM": "agem", "DER": "der", "GSS": "gss", "H2C": "h2c", "Joint": "joint"}


class Format(str, Enum):
    rich = "rich"
    markdown = "markdown"
    latex = "latex"
    csv = "csv"


def _check_sweep(sweep: Sweep, meta: dict[str, Any]) -> None:
    """Types of reports/sweep.json (raises TypeError/ValueError, turned into one named error by :func:`_load`)."""
    ints = [*sweep.seeds, *sweep.buffer_sizes, sweep.main_buffer]
    if any(not isinstance(v, int) or isinstance(v, bool) or v < 0 for v in ints):
        raise TypeError("seeds and buffer sizes must be integers >= 0")
    if any(not isinstance(m, str) for m in (*sweep.methods, *sweep.extra_methods, *sweep.memory_free)):
        raise TypeError("methods must be names")
    for name in ("methods", "extra_methods", "memory_free", "seeds", "buffer_sizes"):
        values = getattr(sweep, name)
        if len(set(values)) != len(values):
            raise ValueError(f"{name} lists a value twice: {list(values)}")
    confidence = meta.get("confidence", 0.95)
    if not isinstance(confidence, float) or not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence {confidence!r} is not in (0, 1)")


def _load(reports: Path) -> tuple[pl.DataFrame, Sweep, dict[str, Any]]:
    runs, sweep_file = reports / "runs.csv", reports / "sweep.json"
    for path in (runs, sweep_file):
        if not path.is_file():
            raise InputError(f"{path}: not found; make the reports with `dvc repro aggregate` (or `make repro`)")
    try:
        meta = json.loads(sweep_file.read_text())
        sweep = Sweep.from_json(meta)
        _check_sweep(sweep, meta)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{sweep_file}: not a sweep description written by `aggregate` ({str(exc)[:60]})") from None
    try:
        values = pl.read_csv(runs, schema=VALUES_SCHEMA)
    except (pl.exceptions.ComputeError, pl.exceptions.SchemaError, OSError) as exc:
        raise InputError(f"{runs}: not the per-seed table written by `aggregate` ({str(exc)[:60]})") from None
    cells = pl.any_horizontal(pl.col("method", "buffer", "seed", "group", "metric", "value").is_null())
    bad = values.with_row_index("line", offset=2).filter(cells | ~pl.col("value").is_finite())
    if bad.height:
        r = bad.row(0, named=True)
        raise InputError(f"{runs}: line {r.pop('line')}: {r}: every cell must be set and 'value' a finite number; "
                         "rerun `dvc repro aggregate`")
    key = ["method", "buffer", "seed", "group", "metric"]
    dup = values.filter(pl.struct(key).is_duplicated())
    if dup.height:
        r = dup.row(0, named=True)
        raise InputError(f"{runs}: {dup.height} rows share one key, e.g. method {r['method']}, buffer {r['buffer']}, "
                         f"seed {r['seed']}, group {r['group']}, metric {r['metric']}; expected one row per key "
                         "(a duplicated row would bias the mean); rerun `dvc repro aggregate`")
    names = list(sweep.summary_names)
    groups = list(sweep.stream.groups)
    unknown = values.filter(~pl.col("group").is_in(groups) | ~pl.col("metric").is_in(names))
    if unknown.height:
        r = unknown.row(0, named=True)
        raise InputError(f"{runs}: group {r['group']!r} / metric {r['metric']!r}: expected groups {', '.join(groups)} "
                         f"and metrics {', '.join(names)} (declared in {sweep_file})")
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
            metrics: list[str], data: bool = False, paper: dict[str, Any] | None = None) -> list[Table]:
    """Tables II-IV of ``groups`` and ``metrics``; with ``data``, Table I first (the paper's columns from ``paper``)."""
    confidence = float(meta.get("confidence", 0.95))
    out = [data_table(meta["data"], sweep.stream, paper)] if data and isinstance(meta.get("data"), dict) else []
    chosen = [m for m in sweep.metrics if m.key in metrics]
    out += [group_table(m, values, sweep, confidence, tuple(groups)) for m in chosen]
    if sweep.stream.last_group in groups:
        out += [buffer_table(values, sweep, confidence, meta.get("train_samples"), m) for m in chosen]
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
    if out is None or str(out) == "-":
        sys.stdout.write(text)
        return
    if out.is_dir():
        raise InputError(f"--out {out}: is a directory; give a file name")
    with atomic_path(out) as tmp:
        tmp.write_text(text)
    console.print(f"wrote {out}", highlight=False)


def _check_groups(group: Optional[list[str]], sweep: Sweep) -> list[str]:
    known = list(sweep.stream.groups)
    groups = group or known
    bad = [g for g in groups if g not in known]
    if bad:
        raise InputError(f"--group {bad[0]!r}: expected one of {', '.join(known)} (params.yaml groups)")
    return [g for g in known if g in groups]


def _check_metrics(metric: Optional[list[str]], sweep: Sweep, default: list[str] | None = None) -> list[str]:
    """The ``--metric`` keys, each a metric the runs declare (reports/sweep.json); ``default`` (or all) without one."""
    known = [m.key for m in sweep.metrics]
    bad = [m for m in metric or [] if m not in known]
    if bad:
        raise InputError(f"--metric {bad[0]!r}: expected one of {', '.join(known)} (the metrics of reports/sweep.json)")
    return list(metric) if metric else list(default if default is not None else known)


FORMAT = typer.Option(Format.rich, "--format", "-f", help="rich (terminal), markdown, latex or csv.")
GROUP = typer.Option(None, "--group", "-g", help="Group(s) I..IV (repeat the option; default: all).")
METRIC = typer.Option(None, "--metric", "-m", help="A declared metric: fde, mr, mr_2m, ... (repeat the option; "
                                                    "default: every declared metric).")
OUT = typer.Option(None, "--out", "-o", help="Write to this file instead of the terminal ('-': stdout; a device or "
                                              "FIFO is written into, a regular file replaced atomically).")
REPORTS = typer.Option(Path("reports"), "--reports", help="The reports directory.")


@app.command()
@clean_errors
def tables(fmt: Format = FORMAT, group: Optional[list[str]] = GROUP, metric: Optional[list[str]] = METRIC,
           out: Optional[Path] = OUT, reports: Path = REPORTS) -> None:
    """Tables II (FDE), III (MR) (and one per other declared metric) per group and IV (Group IV BWT by buffer
    size): mean ± std over seeds."""
    values, sweep, meta = _load(reports)
    metrics = _check_metrics(metric, sweep)
    paper = load_paper(PAPER_FILE) if PAPER_FILE.is_file() else None
    every = group is None and metric is None  # Table I with the full set only
    _emit(_tables(values, sweep, meta, _check_groups(group, sweep), metrics, every, paper), fmt, out,
          Console(stderr=out is None and fmt is not Format.rich))


#: The paper's rows among which its best cell per column is bold, as in the paper (Joint is the upper bound).
PAPER_CANDIDATES = {"vanilla", "agem", "der", "gss", "h2c"}


def _paper_tables(paper: dict[str, Any], groups: list[str], metrics: list[Metric]) -> list[Table]:
    """The paper's Tables II-IV of ``metrics`` (those it has), its best value per column among the continual
    learners in bold (no † mark: the paper gives no per-run values to pair)."""
    source = "paper (Lin et al., IEEE T-ITS; 10 runs on INTERACTION)"
    out = []
    for metric in metrics:
        key, family = metric.table, metric.key
        if key not in paper["tables"]:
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
        mark_best([rows], PAPER_CANDIDATES, 0.95)
        columns = [f"{g} {family.upper()}-{kind.upper()}" for g in groups for kind in ("avg", "bwt")]
        out.append(Table(key, f"Table {key}, {source}: {paper['tables'][key]['title']}", PAPER_CAPTION, columns,
                         [rows]))
    if "IV" in groups and "fde" in [m.key for m in metrics]:
        values = paper["tables"]["IV"]["values"]
        sizes = sorted({int(b) for per in values.values() for b in per})
        rows = [Row(PAPER_METHODS.get(n, n), n, [Cell(per[str(b)]["mean"], per[str(b)]["std"], 10) if str(b) in per
                                                  else Cell(None, None, 0) for b in sizes]) for n, per in values.items()]
        mark_best([rows], PAPER_CANDIDATES, 0.95)
        out.append(Table("IV", f"Table IV, {source}: {paper['tables']['IV']['title']}", PAPER_CAPTION,
                         [str(b) for b in sizes], [rows]))
    return out


PAPER_CAPTION = ("Published values (mean ± std over 10 runs). Bold: best per column among the continual learners "
                 "(not Joint), as the paper marks it.")


def _headline_lines(published: dict[str, Any], values: pl.DataFrame, sweep: Sweep, confidence: float) -> list[str]:
    """The paper's two headline numbers: as stated, recomputed from its tables, and on this project's runs."""
    stated = published.get("headline", {})
    mr, fde = paper_headline(published)
    lines = ["The paper's headline numbers (H2C against Vanilla; " + stated.get("note", "") + "):",
             f"  MR-BWT reduction, mean over Groups I-IV (points): paper states {stated.get(HEADLINE_MR)}, its "
             f"Table III gives {mr:.2f}"]
    ours = headline(values, sweep, confidence) if "h2c" in sweep.methods else None
    if ours:
        lines[-1] += (f"; this project {ours.mr_points.mean:.2f} ({confidence:.0%} interval over seeds "
                      f"{ours.mr_points.lo:.2f} to {ours.mr_points.hi:.2f})")
    lines.append(f"  FDE-BWT reduction, sum over Groups I-IV (m): paper states {stated.get(HEADLINE_FDE)}, its "
                 f"Table II gives {fde:.2f}")
    if ours:
        lines[-1] += (f"; this project {ours.fde_m.mean:.2f} ({confidence:.0%} interval over seeds "
                      f"{ours.fde_m.lo:.2f} to {ours.fde_m.hi:.2f})")
    return lines


@app.command()
@clean_errors
def paper(fmt: Format = FORMAT, group: Optional[list[str]] = GROUP, metric: Optional[list[str]] = METRIC,
          out: Optional[Path] = OUT, reports: Path = REPORTS,
          paper_file: Path = typer.Option(PAPER_FILE, "--paper-file", help="The paper's published tables.")) -> None:
    """The paper's published Tables I-IV beside this project's, same layout, each labelled; then the paper's
    headline numbers (as stated, from its tables, on this project's runs)."""
    published = load_paper(paper_file)
    values, sweep, meta = _load(reports)
    groups = _check_groups(group, sweep)
    metrics = _check_metrics(metric, sweep, [m.key for m in sweep.metrics if m.table])  # default: the paper's
    ours = _tables(values, sweep, meta, groups, metrics, data=True, paper=published)
    for t in ours:
        t.title = "this project: " + t.title
    theirs = _paper_tables(published, groups, [m for m in sweep.metrics if m.key in metrics])
    pairs = [t for t in ours if t.key == "I"]
    for t in theirs:
        pairs.append(t)
        pairs += [o for o in ours if o.key == t.key and (t.key != "IV" or "FDE" in o.title)]
    console = Console(stderr=out is None and fmt is not Format.rich)
    if fmt is Format.rich:
        console.print(f"[bold]Source:[/] {published['source']}")
    _emit(pairs, fmt, out, console)
    if fmt is Format.rich:
        console.print("\n".join(_headline_lines(published, values, sweep, float(meta.get("confidence", 0.95)))),
                      highlight=False)


@app.command()
@clean_errors
def methods() -> None:
    """Every registered method (this repository's and those of installed packages' entry points) and metric."""
    from pipeline.metric import declared
    from pipeline.train.learners import ENTRY_POINT_GROUP, methods as registered

    table = RichTable(title=f"Methods (params.yaml methods.<name>; other packages: entry point group {ENTRY_POINT_GROUP})",
                      title_justify="left")
    for column in ("name", "label", "settings", "memory", "task boundaries", "registered by"):
        table.add_column(column)
    for m in registered().values():
        settings = ", ".join(s.name for s in m.settings) or "–"
        table.add_row(m.name, m.label, settings, "yes" if m.memory else "no",
                      "joint" if m.joint else "yes" if m.task_based else "no",
                      m.source.removeprefix("pipeline.train.learners."))
    console = Console()
    console.print(table)
    metrics = RichTable(title="Metrics (pipeline.metric)", title_justify="left")
    for column in ("key", "matrix", "label", "unit", "paper table", "description"):
        metrics.add_column(column)
    for m in declared():
        metrics.add_row(m.key, m.matrix, m.label, m.unit, m.table or "–", m.description)
    console.print(metrics)


@app.command()
@clean_errors
def readme(check: bool = typer.Option(False, "--check", help="Only say which generated blocks differ (exit 1 if any)."),
           path: Path = typer.Option(Path("README.md"), "--readme", help="The README whose blocks to write."),
           params: Path = typer.Option(Path("params.yaml"), "--params", help="Parameters file."),
           reports: Path = REPORTS) -> None:
    """Rewrite README.md's generated blocks (results, profiles) from reports/, params.yaml and profiles/."""
    from pipeline.params import load_params
    from pipeline.report.readme import profiles_block, render, results_block

    if not path.is_file():
        raise InputError(f"{path}: not found")
    values, sweep, meta = _load(reports)
    memory_file = reports / MEMORY_FILE
    memory = None
    if memory_file.is_file():
        try:
            memory = pl.read_csv(memory_file, schema=MEMORY_SCHEMA)
        except (pl.exceptions.ComputeError, pl.exceptions.SchemaError, OSError) as exc:
            raise InputError(f"{memory_file}: not the memory table written by `aggregate` ({str(exc)[:60]})") from None
        if memory.null_count().sum_horizontal().item() or (memory["slots"] < 0).any():
            raise InputError(f"{memory_file}: empty cells or negative slot counts; rerun `dvc repro aggregate`")
    p = load_params(params)
    blocks = {"results": results_block(values, sweep, meta, memory, load_paper(PAPER_FILE)),
              "profiles": profiles_block(Path("."), p, sweep, meta.get("data") or {})}
    text = path.read_text()
    new = render(text, blocks, path)
    console = Console()
    if check:
        stale = [name for name, body in blocks.items() if f"readme: {name} -->\n{body}<!-- end" not in text]
        if stale:
            console.print(f"{path}: generated block(s) {', '.join(stale)} differ from the numbers; run `h2c-report readme`",
                          highlight=False)
            raise typer.Exit(1)
        console.print(f"{path}: generated blocks up to date", highlight=False)
        return
    if new != text:
        with atomic_path(path) as tmp:
            tmp.write_text(new)
    console.print(f"{path}: {', '.join(blocks)} {'rewritten' if new != text else 'already up to date'}", highlight=False)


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
         metric: Optional[list[str]] = METRIC,
         target: str = typer.Option("reports/metrics.json", "--target", help="Metrics file to compare."),
         params: Path = typer.Option(Path("params.yaml"), "--params", help="Parameters file (train.runs_dir, "
                                                                           "report.confidence).")) -> None:
    """This project's tables at two revisions: every changed cell as old → new (Δ), one table per metric;
    then, from the runs' per-seed numbers paired by seed, whether each change is beyond seed noise."""
    old, new = _flatten(_metrics_at(a_rev, target)), _flatten(_metrics_at(b_rev, target))
    label = _labels()
    families = metric or list(dict.fromkeys(m.rsplit("_", 1)[0] for _, _, m in (*old, *new)))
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
                table.add_row(label(me), *cells)
                any_row = True
            if any_row:
                console.print(table)
    console.print(f"{changed} cell(s) changed" if changed else "no change")
    if changed:
        _noise_verdict(a_rev, b_rev, families, params, console, label)


def _labels(path: Path = Path("reports/sweep.json")) -> Callable[[str], str]:
    """Method name -> its label, from the workspace's reports/sweep.json (the name itself where it has none)."""
    try:
        labels = json.loads(path.read_text()).get("labels", {})
    except (OSError, ValueError, AttributeError):
        labels = {}
    labels = labels if isinstance(labels, dict) else {}
    return lambda method: str(labels.get(method, method))


def _noise_verdict(a_rev: str, b_rev: Optional[str], families: list[str], params: Path, console: Console,
                   label: Callable[[str], str]) -> None:
    from pipeline.params import get, load_params
    from pipeline.report.seed_diff import seed_diffs, verdict

    p = load_params(params)
    confidence = float(get(p, "report.confidence", str(params)))
    diffs = [d for d in seed_diffs(a_rev, b_rev, str(get(p, "train.runs_dir", str(params))), confidence)
             if d.metric.rsplit("_", 1)[0] in families and d.mean != 0.0]
    table = RichTable(title=f"per-seed paired differences (new − old), {confidence:.0%} t interval over seeds",
                      title_justify="left")
    for column in ("group", "method", "buffer", "metric", "seeds", "mean Δ", "interval", "verdict"):
        table.add_column(column)
    for d in sorted(diffs, key=lambda d: (d.group, d.method, d.buffer, d.metric)):
        table.add_row(d.group, label(d.method), str(d.buffer), d.metric, str(d.n), f"{d.mean:+.3f}",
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
