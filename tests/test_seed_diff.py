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


def test_the_verdict_allows_the_count_that_chance_gives_over_many_summaries() -> None:
    def diffs(beyond: int, total: int) -> list[seed_diff.SeedDiff]:
        return [seed_diff.SeedDiff("IV", "h2c", 200, f"m{i}", 3, 1.0 if i < beyond else 0.1, 0.5) for i in range(total)]

    chance = seed_diff.verdict(diffs(18, 347), 0.95)  # 5 % of 347 is 17.4
    assert (chance.changed, chance.beyond) == (347, 18) and chance.expected == pytest.approx(17.35)
    assert not chance.another_result
    assert seed_diff.verdict(diffs(60, 347), 0.95).another_result
    assert seed_diff.verdict(diffs(3, 5), 0.95).another_result  # 3 of 5: above the 99th percentile (2)
