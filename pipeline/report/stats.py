"""The one seed-noise test of the reports: a t interval over seeds of paired differences.

Used by the tables' † mark, the generated claims (:mod:`pipeline.report.claims`) and ``h2c-report
diff``: a difference whose interval holds 0 is "within seed noise".
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class Interval:
    """Mean of ``n`` differences and the half-width of its t interval (NaN when n < 2)."""

    mean: float
    half: float
    n: int

    @property
    def lo(self) -> float:
        return self.mean - self.half

    @property
    def hi(self) -> float:
        return self.mean + self.half

    @property
    def beyond_noise(self) -> bool:
        """The interval excludes 0 (never with fewer than two differences)."""
        return self.n >= 2 and abs(self.mean) > self.half

    @property
    def above_zero(self) -> bool:
        return self.beyond_noise and self.mean > 0.0

    @property
    def below_zero(self) -> bool:
        return self.beyond_noise and self.mean < 0.0


def t_interval(diffs: Sequence[float], confidence: float) -> Interval:
    """t interval at ``confidence`` of the mean of ``diffs`` (sample std, ddof = 1; zero width when all are equal)."""
    n = len(diffs)
    if n == 0:
        return Interval(math.nan, math.nan, 0)
    mean = sum(diffs) / n
    if n < 2:
        return Interval(mean, math.nan, n)
    sd = math.sqrt(sum((d - mean) ** 2 for d in diffs) / (n - 1))
    if sd == 0.0:
        return Interval(mean, 0.0, n)
    from scipy import stats  # imported when needed: keeps `h2c-report` quick to start

    return Interval(mean, float(stats.t.ppf(0.5 + confidence / 2.0, n - 1)) * sd / math.sqrt(n), n)


def paired(a: dict[int, float], b: dict[int, float], confidence: float) -> Interval:
    """Interval of (b − a) over the seeds both have; a reference without seeds (one value, seed −1) pairs with
    every seed of the other side."""
    if set(a) == {-1}:
        a = dict.fromkeys(b, a[-1])
    if set(b) == {-1}:
        b = dict.fromkeys(a, b[-1])
    shared = sorted(set(a) & set(b))
    return t_interval([b[s] - a[s] for s in shared], confidence)
