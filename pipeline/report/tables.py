"""The paper's Tables II-IV from per-seed results: mean ± std over seeds, best per column, seed-noise mark.

A table is a list of sections (main rows, extra rows, reference rows), each a list of rows of
:class:`Cell`. In every column the best value (lowest: every metric here is an error or a
forgetting, lower is better) among the continual learners — main and extra rows, not Joint (a
different protocol, the upper bound) nor the non-learning references — is marked ``best``; it is
also marked ``significant`` when a paired t interval over the seeds both ran, at
``confidence`` (params ``report.confidence``), of (runner-up − best) lies above 0.
Renderers: rich (terminal), markdown, latex (booktabs tabular) and csv (one line per cell).
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field

import polars as pl
from rich.table import Table as RichTable

from pipeline.metric import Metric
from pipeline.report.results import Sweep
from pipeline.report.stats import paired
from pipeline.tasks import Stream

REFERENCE_METHODS: tuple[str, ...] = ("cv", "ctra")


@dataclass
class Cell:
    mean: float | None
    std: float | None
    n: int
    best: bool = False
    significant: bool = False
    seeds: dict[int, float] = field(default_factory=dict, repr=False)

    def text(self, digits: int = 2) -> str:
        if self.mean is None:
            return "–"
        if digits == 0:  # counts (Table I)
            return f"{self.mean:,.0f}"
        if self.std is None or self.n < 2:
            return f"{self.mean:.{digits}f}"
        return f"{self.mean:.{digits}f} ± {self.std:.{digits}f}"


@dataclass
class Row:
    method: str
    label: str
    cells: list[Cell]


@dataclass
class Table:
    key: str
    title: str
    caption: str
    columns: list[str]
    sections: list[list[Row]]
    digits: int = 2  #: decimals of the cells (0: counts, with thousands separators)
    row_header: str = "method"


def summarise(seeds: dict[int, float]) -> Cell:
    """Mean, sample std (ddof 1; ``None`` for one seed) and n of per-seed values."""
    values = list(seeds.values())
    if not values:
        return Cell(None, None, 0)
    n = len(values)
    mean = sum(values) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else None
    return Cell(mean, std, n, seeds=dict(seeds))


def beyond_noise(best: dict[int, float], runner_up: dict[int, float], confidence: float) -> bool:
    """Paired t interval of (runner-up − best) over the shared seeds lies entirely above 0."""
    shared = set(best) & set(runner_up)
    return paired({s: best[s] for s in shared}, {s: runner_up[s] for s in shared}, confidence).above_zero


def mark_best(sections: list[list[Row]], candidates: set[str], confidence: float) -> None:
    """Mark, per column, the lowest mean among rows of ``candidates`` (ties: all of them, none significant),
    and whether it beats the runner-up beyond seed noise (:func:`beyond_noise`)."""
    rows = [r for section in sections for r in section if r.method in candidates]
    if not rows:
        return
    for j in range(len(rows[0].cells)):
        ranked = sorted((r.cells[j] for r in rows if r.cells[j].mean is not None), key=lambda c: c.mean)
        if not ranked:
            continue
        best = [c for c in ranked if c.mean == ranked[0].mean]
        for c in best:
            c.best = True
        if len(best) == 1 and len(ranked) > 1:
            best[0].significant = beyond_noise(best[0].seeds, ranked[1].seeds, confidence)


def seeds(values: pl.DataFrame, method: str, buffer: int, group: str, metric: str) -> dict[int, float]:
    sel = values.filter(
        (pl.col("method") == method) & (pl.col("buffer") == buffer) & (pl.col("group") == group) & (pl.col("metric") == metric)
    )
    return dict(zip(sel["seed"].to_list(), sel["value"].to_list()))


def _caption(confidence: float, n_seeds: int) -> str:
    return (
        f"Mean ± std over {n_seeds} seeds (sample std, ddof = 1). Bold: best per column among the continual learners (not Joint, "
        f"a different protocol, nor the non-learning references); †: beyond seed noise, i.e. a paired t "
        f"interval at {confidence:.0%} over seeds of (runner-up − best) lies above 0. Lower is better; "
        "BWT > 0 is forgetting."
    )


def group_title(metric: Metric) -> str:
    """"FDE-AVG and FDE-BWT (m)"; a metric the paper does not report says so."""
    title = f"{metric.label}-AVG and {metric.label}-BWT ({metric.unit})"
    return title if metric.table else f"{title}, not in the paper: {metric.description}"


def group_table(metric: Metric, values: pl.DataFrame, sweep: Sweep, confidence: float,
                groups: tuple[str, ...] | None = None) -> Table:
    """AVG and BWT of ``metric`` per group (Table II: FDE, III: MR; a metric outside the paper: its key as the
    table's id), main rows / extra rows / references."""
    groups = tuple(sweep.stream.groups) if groups is None else groups
    cols = [(g, s) for g in groups for s in metric.summaries]

    def row(method: str) -> Row:
        buffer = sweep.buffer_of(method) if method not in REFERENCE_METHODS else 0
        cells = [summarise(seeds(values, method, buffer, g, m)) for g, m in cols]
        return Row(method, sweep.label(method), cells)

    sections = [[row(m) for m in sweep.table_methods], [row(m) for m in sweep.extra_rows]]
    present_refs = set(values.filter(pl.col("seed") == -1)["method"].to_list())
    sections.append([row(m) for m in REFERENCE_METHODS if m in present_refs])
    sections = [s for s in sections if s]
    mark_best(sections, {"vanilla", *sweep.methods, *sweep.extra_rows}, confidence)
    columns = [f"{g} {metric.label}-{kind}" for g in groups for kind in ("AVG", "BWT")]
    buffer_note = f"buffer size {sweep.main_buffer} (Vanilla, Joint: none)"
    key = metric.table or metric.key
    title = f"Table {key}: " if metric.table else ""
    return Table(key, f"{title}{group_title(metric)}, {buffer_note}", _caption(confidence, len(sweep.seeds)), columns,
                 sections)


def buffer_table(values: pl.DataFrame, sweep: Sweep, confidence: float, train_samples: int | None,
                 metric: Metric, group: str | None = None) -> Table:
    """Table IV: Group IV BWT of ``metric`` (the paper: FDE) of the replay methods by buffer size, with the
    buffer-to-data ratio."""
    bwt = metric.summaries[1]
    group = sweep.stream.last_group if group is None else group
    rows = [
        Row(m, sweep.label(m), [summarise(seeds(values, m, b, group, bwt)) for b in sweep.buffer_sizes])
        for m in sweep.methods
    ]
    mark_best([rows], set(sweep.methods), confidence)
    def head(b: int) -> str:
        return f"{b} ({100 * b / train_samples:.1f} %)" if train_samples else str(b)
    ratio = f"; in brackets the buffer-to-data ratio over the {train_samples:,} training samples" if train_samples else ""
    return Table(
        "IV", f"Table IV: Group {group} {metric.label}-BWT ({metric.unit}) by buffer size{ratio}",
        _caption(confidence, len(sweep.seeds)), [head(b) for b in sweep.buffer_sizes], [rows],
    )


def data_table(data: dict[str, dict[str, int]], stream: Stream, paper: dict | None = None) -> Table:
    """Table I: per task, the training samples and test cases of the data used (``data[short]`` with
    ``train_samples`` and ``test_cases``), beside the paper's when given (data/paper_results.json); the
    groups in the caption."""
    columns = ["train samples", "test cases"]
    if paper:
        columns += ["paper: train samples", "paper: test cases"]
    rows, totals = [], [0.0] * len(columns)
    for t in stream.tasks:
        counts = [data.get(t.short, {}).get("train_samples"), data.get(t.short, {}).get("test_cases")]
        if paper:
            counts += [paper["table_I_train_samples"].get(t.short), paper["val_cases"].get(t.short)]
        rows.append(Row(t.short, f"T{t.index + 1} {t.short} ({t.kind})",
                        [Cell(None if c is None else float(c), None, 1) for c in counts]))
        totals = [a + (c or 0) for a, c in zip(totals, counts)]
    total = [Row("total", "all tasks", [Cell(v, None, 1) for v in totals])]
    groups = [f"Group {g}: T1–T{n} ({', '.join(stream.shorts[:n])})" for g, n in stream.groups.items()]
    caption = ("Training samples: targets of the train split; test cases: the val split, one target per case. "
               + "; ".join(groups) + ".")
    title = "Table I: the data per task" + (", beside the paper's (INTERACTION)" if paper else "")
    return Table("I", title, caption, columns, [rows, total], digits=0, row_header="task")


# -- renderers --------------------------------------------------------------------------------------
def to_rich(table: Table) -> RichTable:
    out = RichTable(title=table.title, caption=table.caption, caption_justify="left", title_justify="left")
    out.add_column(table.row_header)
    for c in table.columns:
        out.add_column(c, justify="right")
    for i, section in enumerate(table.sections):
        for k, row in enumerate(section):
            cells = []
            for cell in row.cells:
                text = cell.text(table.digits) + (" †" if cell.significant else "")
                cells.append(f"[bold green]{text}[/]" if cell.best else text)
            out.add_row(row.label, *cells, end_section=k == len(section) - 1 and i < len(table.sections) - 1)
    return out


def to_markdown(table: Table) -> str:
    def fmt(cell: Cell) -> str:
        text = cell.text(table.digits) + ("&nbsp;†" if cell.significant else "")
        return f"**{text}**" if cell.best else text
    lines = [f"**{table.title}**", "", f"| {table.row_header} | " + " | ".join(table.columns) + " |",
             "|---|" + "---:|" * len(table.columns)]
    for i, section in enumerate(table.sections):
        if i:  # a rule between sections: an empty-looking separator row
            lines.append("| | " + " | ".join("" for _ in table.columns) + " |")
        for row in section:
            lines.append(f"| {row.label} | " + " | ".join(fmt(c) for c in row.cells) + " |")
    lines += ["", f"*{table.caption}*", ""]
    return "\n".join(lines)


def _latex_escape(text: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("_", r"\_"), ("#", r"\#"),
                 ("±", r"$\pm$"), ("−", "-"), ("†", r"$^\dagger$")):
        text = text.replace(a, b)
    return text


def to_latex(table: Table) -> str:
    def fmt(cell: Cell) -> str:
        if cell.mean is None:
            return "--"
        if table.digits == 0:
            return f"{cell.mean:,.0f}".replace(",", "{,}")
        text = f"{cell.mean:.2f}" + (rf" $\pm$ {cell.std:.2f}" if cell.std is not None and cell.n > 1 else "")
        text = rf"\textbf{{{text}}}" if cell.best else text
        return text + (r"$^\dagger$" if cell.significant else "")
    lines = [
        "% " + _latex_escape(table.caption),
        r"\begin{tabular}{l" + "r" * len(table.columns) + "}",
        r"\toprule",
        table.row_header.capitalize() + " & " + " & ".join(_latex_escape(c) for c in table.columns) + r" \\",
        r"\midrule",
    ]
    for i, section in enumerate(table.sections):
        if i:
            lines.append(r"\midrule")
        for row in section:
            lines.append(_latex_escape(row.label) + " & " + " & ".join(fmt(c) for c in row.cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", ""]
    return "\n".join(lines)


def to_csv(tables: list[Table]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["table", "method", "column", "mean", "std", "n", "best", "significant"])
    for table in tables:
        for section in table.sections:
            for row in section:
                for column, cell in zip(table.columns, row.cells):
                    writer.writerow([table.key, row.method, column,
                                     "" if cell.mean is None else repr(cell.mean),
                                     "" if cell.std is None else repr(cell.std), cell.n, cell.best, cell.significant])
    return buf.getvalue()
