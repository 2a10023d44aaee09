"""What the numbers show, in sentences generated from the per-seed results (reports/README.md, README.md).

Every comparative sentence comes with the tables' seed-noise test (:func:`pipeline.report.stats.paired`,
at ``report.confidence``): a difference whose paired t interval over the seeds holds 0 is said to be
"within seed noise", one whose interval excludes 0 "beyond seed noise". Nothing here is written by
hand; :func:`claims` returns markdown bullets.

Inputs: ``values`` is ``reports/runs.csv`` (FDE in m, MR in %; references with seed −1), ``memory``
``reports/memory.csv`` (memory slots per task after the last task, per run).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import polars as pl

from pipeline.report.results import Sweep
from pipeline.report.stats import Interval, paired, t_interval
from pipeline.report.tables import seeds
from pipeline.tasks import PAPER_STREAM

#: The paper's headline figures (abstract, conclusion), as data/paper_results.json ``headline`` defines them.
HEADLINE_MR = "mr_bwt_reduction_vs_vanilla_points"
HEADLINE_FDE = "fde_bwt_reduction_vs_vanilla_m_as_stated"


def _unit(metric: str) -> str:
    """Unit of a value (and of a difference) of ``metric``: m for FDE, points for MR (in %)."""
    return "m" if metric.startswith("fde") else "points"


def _num(value: float, metric: str) -> str:
    text = f"{value:.2f}" if metric.startswith("fde") else f"{value:.1f}"
    return text.replace("-", "−")


def _with_unit(value: float, metric: str) -> str:
    return f"{_num(value, metric)} {'%' if metric.startswith('mr') and metric.endswith('avg') else _unit(metric)}"


def _name(metric: str) -> str:
    return metric.replace("_2m", " 2 m").replace("_", "-").upper()


def _mean(s: dict[int, float]) -> float:
    return sum(s.values()) / len(s)


def noise(iv: Interval, metric: str, confidence: float, what: str) -> str:
    """``beyond seed noise (paired 95 % interval of <what>: lo to hi m)`` or ``within seed noise (...)``."""
    verdict = "beyond seed noise" if iv.beyond_noise else "within seed noise"
    if iv.n < 2:
        return f"{verdict} (one seed: no interval)"
    return (f"{verdict} (paired {confidence:.0%} interval of {what}: {_num(iv.lo, metric)} to "
            f"{_num(iv.hi, metric)} {_unit(metric)})")


@dataclass(frozen=True)
class Headline:
    """The paper's two headline numbers computed on per-seed values: MR-BWT reduction (mean over the groups of
    Vanilla − H2C, points) and FDE-BWT reduction (sum over the groups of Vanilla − H2C, m), each with the
    interval over seeds of the per-seed figure."""

    mr_points: Interval
    fde_m: Interval


def headline(values: pl.DataFrame, sweep: Sweep, confidence: float, method: str = "h2c") -> Headline:
    """:class:`Headline` of ``method`` at the main buffer against Vanilla, paired by seed."""
    out, groups = [], sweep.stream.bwt_groups
    for metric, combine in (("mr_bwt", lambda xs: sum(xs) / len(xs)), ("fde_bwt", sum)):
        van = {g: seeds(values, "vanilla", 0, g, metric) for g in groups}
        ours = {g: seeds(values, method, sweep.main_buffer, g, metric) for g in groups}
        shared = sorted(set.intersection(*(set(van[g]) & set(ours[g]) for g in groups)))
        out.append(t_interval([combine([van[g][s] - ours[g][s] for g in groups]) for s in shared], confidence))
    return Headline(*out)


def paper_headline(paper: dict) -> tuple[float, float]:
    """The same two figures recomputed from the paper's own Tables II and III (means)."""
    t2, t3 = paper["tables"]["II"]["values"], paper["tables"]["III"]["values"]
    mr = sum(t3["Vanilla"][g]["mr_bwt"]["mean"] - t3["H2C"][g]["mr_bwt"]["mean"] for g in PAPER_STREAM.groups) / len(PAPER_STREAM.groups)
    fde = sum(t2["Vanilla"][g]["fde_bwt"]["mean"] - t2["H2C"][g]["fde_bwt"]["mean"] for g in PAPER_STREAM.groups)
    return mr, fde


def _forgetting(values: pl.DataFrame, confidence: float, n_seeds: int, groups: dict[str, int]) -> str:
    parts, verdicts, everywhere = [], [], True
    for metric in ("fde_bwt", "mr_bwt"):
        per = [seeds(values, "vanilla", 0, g, metric) for g in groups]
        ivs = [t_interval(list(s.values()), confidence) for s in per]
        parts.append(f"{_name(metric)} {' / '.join(_num(_mean(s), metric) for s in per)} {_unit(metric)}")
        above = [g for g, iv in zip(groups, ivs) if iv.above_zero]
        everywhere &= len(above) == len(groups)
        if len(above) == len(groups):
            where = "in every group"
        else:
            held = [f"{g} ({_num(iv.lo, metric)} to {_num(iv.hi, metric)})" for g, iv in zip(groups, ivs)
                    if not iv.above_zero]
            where = (f"in Groups {', '.join(above)}" if above else "in no group") + \
                    f"; it holds 0 (within seed noise of no forgetting) in {', '.join(held)}"
        narrow = min(zip(groups, ivs), key=lambda gi: gi[1].lo)
        verdicts.append(f"for {_name(metric)} {where}" + (
            f" (narrowest: Group {narrow[0]}, {_num(narrow[1].lo, metric)} to {_num(narrow[1].hi, metric)} "
            f"{_unit(metric)})"
            if len(above) == len(groups) else ""))
    lead = "Vanilla forgets" if everywhere else "Vanilla's forgetting"
    return (f"**{lead}**: {parts[0]} and {parts[1]} in Groups {'–'.join((next(iter(groups)), list(groups)[-1]))}; "
            f"the {confidence:.0%} t interval over the {n_seeds} seeds lies above 0 " + "; and ".join(verdicts) + ".")


def _learns(values: pl.DataFrame, confidence: float, groups: dict[str, int]) -> str | None:
    if not values.filter(pl.col("method") == "cv").height:
        return None
    ratios, below = [], []
    for g in groups:
        joint, cv = seeds(values, "joint", 0, g, "fde_avg"), seeds(values, "cv", 0, g, "fde_avg")
        ratios.append(_mean(joint) / _mean(cv))
        below.append(paired(cv, joint, confidence).below_zero)
    lower = [g for g, b in zip(groups, below) if b]
    every = "in every group" if all(below) else f"in Groups {', '.join(lower)}" if lower else "in no group"
    lead = "The predictor learns" if all(below) else "Joint against the constant-velocity floor"
    return (f"**{lead}**: Joint's FDE-AVG is {min(ratios):.2f}–{max(ratios):.2f} × the "
            f"constant-velocity predictor's (CV) in Groups {next(iter(groups))}–{list(groups)[-1]} "
            f"({' / '.join(_num(_mean(seeds(values, 'joint', 0, g, 'fde_avg')), 'fde') for g in groups)} m against "
            f"{' / '.join(_num(_mean(seeds(values, 'cv', 0, g, 'fde_avg')), 'fde') for g in groups)} m): lower beyond seed "
            f"noise {every}.")


def _ranked(values: pl.DataFrame, methods: Sequence[str], buffer: int, group: str,
            metric: str) -> list[tuple[str, dict[int, float]]]:
    """``(method, per-seed values)`` of ``methods`` at ``buffer``, lowest mean first."""
    return sorted(((m, seeds(values, m, buffer, group, metric)) for m in methods), key=lambda ms: _mean(ms[1]))


def _ranking(ranked: list[tuple[str, dict[int, float]]], metric: str, confidence: float, sweep: Sweep) -> str:
    """The best of ``ranked`` (:func:`_ranked`) against the runner-up, with the verdict."""
    if len(ranked) < 2:
        return f"{sweep.label(ranked[0][0])} is the only replay method"
    (best, b), (second, r) = ranked[0], ranked[1]
    return (f"{sweep.label(best)}'s is the lowest; against {sweep.label(second)}'s, the runner-up, "
            + noise(paired(b, r, confidence), metric, confidence, f"{sweep.label(second)} − {sweep.label(best)}"))


def _replay(values: pl.DataFrame, sweep: Sweep, confidence: float) -> str:
    group, out = list(sweep.stream.groups)[-1], []
    for metric in ("fde_bwt", "mr_bwt"):
        van = seeds(values, "vanilla", 0, group, metric)
        ranked = _ranked(values, sweep.methods, sweep.main_buffer, group, metric)
        listed = ", ".join(f"{sweep.label(m)} {_num(_mean(s), metric)}" for m, s in ranked)
        per = dict(ranked)
        below = [m for m in sweep.methods if paired(van, per[m], confidence).below_zero]
        within = [m for m in sweep.methods if m not in below]
        vs = (f"below Vanilla's beyond seed noise: {', '.join(sweep.label(m) for m in below) or 'none'}"
              + (f"; within seed noise of it: {', '.join(sweep.label(m) for m in within)}" if within else ""))
        out.append(f"{_name(metric)} {listed} {_unit(metric)} against Vanilla's "
                   f"{_with_unit(_mean(van), metric)}: "
                   f"{_ranking(ranked, metric, confidence, sweep)}; {vs}")
    return f"**Replay** (Group {group}, buffer {sweep.main_buffer}): " + ". ".join(out) + "."


def _by_buffer(values: pl.DataFrame, sweep: Sweep, confidence: float) -> str:
    group, out = list(sweep.stream.groups)[-1], []
    for metric in ("fde_bwt", "mr_bwt"):
        cells = []
        for b in sweep.buffer_sizes:
            ranked = _ranked(values, sweep.methods, b, group, metric)
            (best, s1) = ranked[0]
            if len(ranked) < 2:
                cells.append(f"{b}: {sweep.label(best)} ({_num(_mean(s1), metric)}; the only replay method)")
                continue
            (second, s2) = ranked[1]
            iv = paired(s1, s2, confidence)
            cells.append(f"{b}: {sweep.label(best)} ({_num(_mean(s1), metric)}; against {sweep.label(second)} "
                         f"{'beyond' if iv.beyond_noise else 'within'} seed noise)")
        out.append(f"lowest {_name(metric)} at buffer " + ", ".join(cells))
    return f"**By buffer size** (Table IV, Group {group}): " + "; ".join(out) + "."


def _extra(values: pl.DataFrame, sweep: Sweep, confidence: float) -> list[str]:
    """One bullet per extra row: against the best main row and Joint (FDE-AVG); a memory-free one also against
    Vanilla, the other method without memory."""
    group, out = list(sweep.stream.groups)[-1], []
    for extra in sweep.extra_rows:
        parts, buffer = [], sweep.buffer_of(extra)
        for metric in ("fde_avg", "fde_bwt"):
            e = seeds(values, extra, buffer, group, metric)
            best, b = _ranked(values, sweep.methods, sweep.main_buffer, group, metric)[0]
            text = (f"{_name(metric)} {_with_unit(_mean(e), metric)} against {sweep.label(best)}'s "
                    f"{_num(_mean(b), metric)} (the lowest of the main rows): "
                    + noise(paired(b, e, confidence), metric, confidence, f"{sweep.label(extra)} − {sweep.label(best)}"))
            if extra in sweep.memory_free:
                v = seeds(values, "vanilla", 0, group, metric)
                text += (f"; against Vanilla's {_num(_mean(v), metric)}: "
                         + noise(paired(v, e, confidence), metric, confidence, f"{sweep.label(extra)} − Vanilla"))
            if metric == "fde_avg":
                j = seeds(values, "joint", 0, group, metric)
                text += (f"; against Joint's {_num(_mean(j), metric)}: "
                         + noise(paired(j, e, confidence), metric, confidence, f"{sweep.label(extra)} − Joint"))
            parts.append(text)
        where = "no memory" if extra in sweep.memory_free else f"buffer {sweep.main_buffer}"
        out.append(f"**{sweep.label(extra)}** (an extra row; Group {group}, {where}): " + ". ".join(parts) + ".")
    return out


def _headline(values: pl.DataFrame, sweep: Sweep, confidence: float, paper: dict | None) -> str | None:
    if "h2c" not in sweep.methods:
        return None
    h = headline(values, sweep, confidence)
    stated = (paper or {}).get("headline", {})
    versus = (lambda key: f"; paper: {stated[key]}" if key in stated else "")
    groups = list(sweep.stream.bwt_groups)
    return (f"**The paper's headline measures** on these runs (buffer {sweep.main_buffer}): H2C reduces MR-BWT "
            f"against Vanilla by {_num(h.mr_points.mean, 'mr')} points (mean over Groups {groups[0]}–{groups[-1]} of "
            f"Vanilla − H2C"
            f"{versus(HEADLINE_MR)}), {noise(h.mr_points, 'mr', confidence, 'the per-seed figure')}; "
            f"and FDE-BWT by {_num(h.fde_m.mean, 'fde')} m (the sum over the {len(groups)} groups, as the paper computes its "
            f"figure{versus(HEADLINE_FDE)}), {noise(h.fde_m, 'fde', confidence, 'the per-seed figure')}.")


def _memory(memory: pl.DataFrame | None, sweep: Sweep) -> str | None:
    if memory is None or not memory.height:
        return None
    last, first = sweep.stream.shorts[-1], sweep.stream.shorts[0]
    sel = memory.filter((pl.col("buffer") == sweep.main_buffer) & (pl.col("after") == last) & (pl.col("task") == first))
    parts = []
    for m in [*sweep.methods, *sweep.extra_methods]:
        slots = sel.filter(pl.col("method") == m)["slots"]
        if slots.len():
            lo, hi = int(slots.min()), int(slots.max())
            span = f"{lo}" if lo == hi else f"{lo}–{hi}"
            parts.append(f"{sweep.label(m)} {span}")
    note = " (H2C: its two buffers, M_sp and M_cp, together; `buffer.json` does not split them)" \
        if "h2c" in sweep.methods else ""
    return (f"**Memory** (`reports/figures/buffer_composition.png`): after all {len(sweep.stream)} tasks, slots of the "
            f"{sweep.main_buffer} holding T1 ({first}) samples, range over seeds: {', '.join(parts)}{note}; an even "
            f"share would be {sweep.main_buffer // len(sweep.stream)}.")


def claims(values: pl.DataFrame, sweep: Sweep, confidence: float, memory: pl.DataFrame | None = None,
           paper: dict | None = None) -> list[str]:
    """The markdown bullets of "What the numbers show", in order; each sentence from the numbers."""
    n = len(sweep.seeds)
    bullets = [_forgetting(values, confidence, n, sweep.stream.bwt_groups), _learns(values, confidence, sweep.stream.groups),
               _replay(values, sweep, confidence),
               _by_buffer(values, sweep, confidence), *_extra(values, sweep, confidence),
               _headline(values, sweep, confidence, paper), _memory(memory, sweep)]
    return [f"- {b}" for b in bullets if b]
