"""Is a difference between two reproductions beyond seed noise? (``h2c-report diff``'s verdict column)

Per run directory ``<runs_dir>/<method>/bs<buffer>/seed<seed>/metrics.json`` at two git revisions (or
the workspace), the per-seed group summaries are paired by seed, and for each (group, method, buffer,
metric) the paired t interval of (new − old) over the shared seeds is computed at the tables'
confidence (params ``report.confidence``), as the tables' † test does. A difference whose interval
holds 0 is "within seed noise" (another machine, another library build), one whose interval excludes
0 is "beyond seed noise".

Hundreds of summaries are compared at once, so even a reproduction that differs only by chance has
about (1 − confidence) of them beyond seed noise. :func:`verdict` therefore compares the count with
the binomial distribution of that count under no real change (its 99th percentile); the summaries
are correlated (groups are prefixes of one run, FDE and MR come from the same predictions), so this
is a guide, not an exact test.
"""
from __future__ import annotations

import json
import re
import subprocess
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import InputError
from pipeline.report.stats import t_interval

_RUN = re.compile(r"^(?P<method>[^/]+)/bs(?P<buffer>\d+)/seed(?P<seed>\d+)/metrics\.json$")


@dataclass(frozen=True)
class SeedDiff:
    group: str
    method: str
    buffer: int
    metric: str
    n: int  #: shared seeds
    mean: float  #: mean of (new - old) over them
    half: float  #: half-width of the paired t interval (nan when n < 2)

    @property
    def beyond_noise(self) -> bool:
        return self.n >= 2 and abs(self.mean) > self.half


def _runs_at(rev: str | None, runs_dir: str) -> dict[tuple[str, int, int], dict]:
    """{(method, buffer, seed): metrics.json} of every run at ``rev`` (None: the workspace)."""
    out: dict[tuple[str, int, int], dict] = {}
    if rev is None:
        for path in Path(runs_dir).glob("*/bs*/seed*/metrics.json"):
            m = _RUN.match(path.relative_to(runs_dir).as_posix())
            if m:
                out[(m["method"], int(m["buffer"]), int(m["seed"]))] = json.loads(path.read_text())
        return out
    listed = subprocess.run(["git", "ls-tree", "-r", "--name-only", rev, "--", runs_dir], capture_output=True, text=True)
    if listed.returncode != 0:
        raise InputError(f"git revision {rev!r}: {listed.stderr.strip() or 'not found'}")
    for name in listed.stdout.split():
        m = _RUN.match(name[len(runs_dir.rstrip('/')) + 1:])
        if m:
            text = subprocess.run(["git", "show", f"{rev}:{name}"], capture_output=True, text=True, check=True).stdout
            out[(m["method"], int(m["buffer"]), int(m["seed"]))] = json.loads(text)
    return out


@dataclass(frozen=True)
class Verdict:
    changed: int  #: summaries whose value changed
    beyond: int  #: of which beyond seed noise
    expected: float  #: expected count beyond seed noise under no real change
    limit: int  #: 99th percentile of that count

    @property
    def another_result(self) -> bool:
        return self.beyond > self.limit


def verdict(diffs: list[SeedDiff], confidence: float) -> Verdict:
    """How many changed summaries are beyond seed noise, against what chance alone gives."""
    from scipy import stats

    changed = [d for d in diffs if d.mean != 0.0 and d.n >= 2]
    p = 1.0 - confidence
    limit = int(stats.binom.ppf(0.99, len(changed), p)) if changed else 0
    return Verdict(len(changed), sum(d.beyond_noise for d in changed), len(changed) * p, limit)


def seed_diffs(old_rev: str | None, new_rev: str | None, runs_dir: str, confidence: float) -> list[SeedDiff]:
    """One :class:`SeedDiff` per (group, method, buffer, metric) present at both revisions."""
    old, new = _runs_at(old_rev, runs_dir), _runs_at(new_rev, runs_dir)
    pairs: dict[tuple[str, str, int, str], list[float]] = {}
    for key in sorted(set(old) & set(new)):
        method, buffer, _ = key
        for group, values in (new[key].get("groups") or {}).items():
            for metric, v in values.items():
                o = ((old[key].get("groups") or {}).get(group) or {}).get(metric)
                if v is not None and o is not None:
                    pairs.setdefault((group, method, buffer, metric), []).append(float(v) - float(o))
    out = []
    for (group, method, buffer, metric), d in pairs.items():
        iv = t_interval(d, confidence)
        out.append(SeedDiff(group, method, buffer, metric, iv.n, iv.mean, iv.half))
    return out
