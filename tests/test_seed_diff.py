"""h2c-report diff's verdict: per-seed differences paired by seed, the tables' t interval."""
from __future__ import annotations

import pytest

from pipeline.report import seed_diff


def _runs(values: dict[int, float]) -> dict:
    return {("h2c", 200, s): {"groups": {"IV": {"fde_bwt": v}}} for s, v in values.items()}


@pytest.mark.parametrize(("new", "beyond"), [
    ({0: 1.05, 1: 0.90, 2: 1.10}, False),  # scattered around the old values: another machine
    ({0: 1.50, 1: 1.52, 2: 1.49}, True),  # every seed 0.5 m worse: another result
])
def test_a_change_is_beyond_seed_noise_only_when_the_paired_interval_excludes_zero(monkeypatch, new, beyond) -> None:
    old = _runs({0: 1.0, 1: 1.0, 2: 1.0})
    monkeypatch.setattr(seed_diff, "_runs_at", lambda rev, runs_dir: old if rev == "old" else _runs(new))
    (d,) = seed_diff.seed_diffs("old", None, "runs", 0.95)
    assert (d.group, d.method, d.buffer, d.metric, d.n) == ("IV", "h2c", 200, "fde_bwt", 3)
    assert d.mean == pytest.approx(sum(new.values()) / 3 - 1.0)
    assert d.beyond_noise is beyond
