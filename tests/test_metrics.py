"""Tests of the endpoint metrics and the continual-learning summaries."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.tasks import PAPER_STREAM
from pipeline.train.metrics import (
    avg,
    box_half_length,
    bwt,
    empty_result_matrix,
    evaluate,
    fde,
    group_summary,
    miss_2m,
    miss_box,
)
from pipeline.train.model import HeatmapPredictor, ModelConfig


def test_fde_is_min_over_endpoints() -> None:
    ends = torch.tensor([[[3.0, 4.0], [1.0, 0.0], [10.0, 10.0]], [[0.0, -2.0], [5.0, 5.0], [0.0, 0.0]]])
    target = torch.tensor([[0.0, 0.0], [0.0, 0.0]])
    assert torch.allclose(fde(ends, target), torch.tensor([1.0, 0.0]))


def test_box_half_length() -> None:
    v = torch.tensor([0.0, 1.0, 1.4, 5.0, 11.0, 12.0])
    expected = torch.tensor([1.0, 1.0, 1.0, 1.0 + 3.6 / 9.6, 2.0, 2.0])
    assert torch.allclose(box_half_length(v), expected)


@pytest.mark.parametrize("v, half", [(1.0, 1.0), (5.0, 1.0 + 3.6 / 9.6), (12.0, 2.0)])
@pytest.mark.parametrize("heading", [math.pi / 2, 0.3, -2.5])
def test_miss_box_inside_outside(v: float, half: float, heading: float) -> None:
    target = torch.tensor([2.0, 30.0])
    along = torch.tensor([math.cos(heading), math.sin(heading)])
    across = torch.tensor([-math.sin(heading), math.cos(heading)])
    eps = 0.02
    offsets = {
        "lon_in": along * (half - eps),
        "lon_out": -along * (half + eps),
        "lat_in": across * (1.0 - eps),
        "lat_out": -across * (1.0 + eps),
        "corner_in": along * (half - eps) + across * (1.0 - eps),
        "corner_out": along * (half - eps) + across * (1.0 + eps),
    }
    for name, off in offsets.items():
        ends = (target + off)[None, None, :]
        missed = miss_box(ends, target[None], torch.tensor([v]), torch.tensor([heading]))
        assert missed.dtype == torch.bool and missed.shape == (1,)
        assert bool(missed[0]) == name.endswith("out"), name


def test_miss_box_any_endpoint_hits() -> None:
    target = torch.zeros(2, 2)
    ends = torch.tensor([[[5.0, 5.0], [0.5, 0.5]], [[5.0, 5.0], [0.0, 3.0]]])
    # heading +y: sample 0's second endpoint is inside; sample 1's is 3 m ahead, beyond th(0) = 1 m
    missed = miss_box(ends, target, torch.zeros(2), torch.full((2,), math.pi / 2))
    assert missed.tolist() == [False, True]


def test_miss_2m() -> None:
    target = torch.zeros(3, 2)
    ends = torch.tensor([[[1.9, 0.0]], [[0.0, 2.1]], [[-1.2, 1.6]]])  # 1.9, 2.1, 2.0 m
    assert miss_2m(ends, target).tolist() == [False, True, False]


def hand_matrix() -> np.ndarray:
    R = empty_result_matrix(3)
    R[0, 0] = 1.0
    R[1, :2] = [2.0, 1.5]
    R[2, :3] = [3.0, 2.5, 0.5]
    return R


def test_avg_bwt_by_hand() -> None:
    R = hand_matrix()
    assert np.isnan(R[0, 1]) and np.isnan(R[1, 2])
    assert avg(R, 1) == 1.0
    assert avg(R, 2) == pytest.approx((2.0 + 1.5) / 2)
    assert avg(R, 3) == pytest.approx((3.0 + 2.5 + 0.5) / 3)
    assert math.isnan(bwt(R, 1))
    assert bwt(R, 2) == pytest.approx(2.0 - 1.0)
    assert bwt(R, 3) == pytest.approx(((3.0 - 1.0) + (2.5 - 1.5)) / 2)
    with pytest.raises(ValueError):
        avg(R, 4)


def test_group_summary_units() -> None:
    R_fde = hand_matrix()
    R_mr = hand_matrix() / 10  # fractions
    out = group_summary({"R_FDE": R_fde, "R_MR": R_mr}, groups={"A": 2, "B": 3})
    assert out["A"] == pytest.approx({"fde_avg": 1.75, "fde_bwt": 1.0, "mr_avg": 17.5, "mr_bwt": 10.0})
    assert out["B"]["mr_bwt"] == pytest.approx(15.0)
    assert out["B"]["mr_avg"] == pytest.approx(20.0)
    with_2m = group_summary({"R_FDE": R_fde, "R_MR": R_mr, "R_MR2m": R_mr / 2}, groups={"A": 2})
    assert with_2m["A"]["mr_2m_avg"] == pytest.approx(8.75) and with_2m["A"]["mr_2m_bwt"] == pytest.approx(5.0)
    full = group_summary({"R_FDE": empty_result_matrix(8), "R_MR": empty_result_matrix(8)}, PAPER_STREAM.groups)
    assert list(full) == ["I", "II", "III", "IV"]
    with pytest.raises(ValueError):
        group_summary({"R_FDE": R_fde, "R_MR": R_mr}, PAPER_STREAM.groups)  # group I needs 5 tasks


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(0.0, 10.0), min_size=16, max_size=16), st.integers(2, 4))
def test_bwt_zero_without_change(values: list[float], n: int) -> None:
    """A learner that never changes its per-task metric has zero BWT."""
    diag = np.array(values[:4])
    R = np.tril(np.tile(diag, (4, 1)))
    R[np.triu_indices(4, 1)] = np.nan
    assert bwt(R, n) == pytest.approx(0.0, abs=1e-12)
    assert avg(R, n) == pytest.approx(float(diag[:n].mean()))


def test_evaluate_runs_and_restores_mode() -> None:
    torch.manual_seed(0)
    model = HeatmapPredictor(ModelConfig(channels=4, depth=1, agent_hidden=8, groups=2), in_channels=2)
    model.train()
    g = torch.Generator().manual_seed(0)

    def batch(n: int) -> dict[str, torch.Tensor]:
        return {
            "raster": torch.randint(0, 256, (n, 2, 87, 46), dtype=torch.uint8, generator=g),
            "agents": torch.randn(n, 3, 10, 9, generator=g),
            "agents_valid": torch.ones(n, 3, 10, dtype=torch.bool),
            "target": torch.randn(n, 2, generator=g) * 3 + torch.tensor([0.0, 15.0]),
            "speed_final": torch.full((n,), 5.0),
            "heading_final": torch.full((n,), math.pi / 2),
        }

    parts = [batch(3), batch(2)]
    out = evaluate(model, parts)
    assert out["n"] == 5 and out["fde"] > 0 and 0 <= out["mr"] <= 1 and 0 <= out["mr_2m"] <= 1
    assert model.training
    whole = {key: torch.cat([b[key] for b in parts]) for key in parts[0]}
    assert evaluate(model, whole, batch_size=2, device=torch.device("cpu")) == pytest.approx(out)
    with pytest.raises(ValueError, match="empty"):
        evaluate(model, [])
