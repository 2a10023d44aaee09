"""The fast per-sample gradients (h2c.grads.sample_grads: layer rules from one batched pass) against the
slow reference (vmap), in float64 on the real predictor (GroupNorm, FiLM, coordinate conv, 1 x 1 head,
transposed convs, linear layers over agents), and the learners that use them (GSS, H2C, its ablations)."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from h2c.buffers import separation_scores, separation_scores_from_gram
from h2c.grads import UnsupportedLayerError, flat_grad, per_sample_grads, per_sample_grads_reference, sample_grads
from h2c.learner import H2C
from h2c.loss import LOGITS_INIT, distillation_error
from pipeline.train.learners.gss import GSS
from pipeline.train.model import HeatmapPredictor, ModelConfig, bilinear_matrix, task_loss

C, A, T, FEAT = 5, 4, 10, 9
SMALL = ModelConfig(channels=4, depth=2, agent_hidden=16, groups=2)
F64 = torch.float64


def batch(n: int, seed: int, res: float = 2.0) -> dict[str, Tensor]:
    g = torch.Generator().manual_seed(seed)
    h, w = round(87 / res), round(46 / res)
    valid = torch.rand(n, A, T, generator=g) > 0.3
    valid[:, 0] = True
    future = torch.cumsum(torch.rand(n, 30, 2, generator=g, dtype=F64) * torch.tensor([0.4, 1.2], dtype=F64), 1)
    return {
        "raster": torch.randint(0, 256, (n, C, h, w), dtype=torch.uint8, generator=g),
        "agents": torch.randn(n, A, T, FEAT, generator=g, dtype=F64) * 3,
        "agents_valid": valid,
        "target": future[:, -1].clone(),
        "future": future,
        "speed_final": torch.rand(n, generator=g, dtype=F64) * 15,
        "heading_final": torch.rand(n, generator=g, dtype=F64) * 6 - 3,
        "sample_id": torch.arange(seed * 100, seed * 100 + n, dtype=torch.long),
    }


def model(seed: int = 0, res: float = 2.0) -> HeatmapPredictor:
    torch.manual_seed(seed)
    m = HeatmapPredictor(SMALL, C).to(F64)
    with torch.no_grad():  # nonzero FiLM biases and GroupNorm affines, so that every rule is exercised
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return m


@pytest.mark.parametrize("res", [1.0, 2.0])
def test_fast_per_sample_grads_equal_the_vmap_reference(res: float) -> None:
    m, b = model(res=res), batch(5, 1, res)
    fast, slow = per_sample_grads(m, task_loss, b), per_sample_grads_reference(m, task_loss, b)
    assert fast.grads.shape == slow.grads.shape and slow.grads.abs().max() > 0
    assert torch.allclose(fast.grads, slow.grads, rtol=1e-9, atol=1e-12)
    assert torch.allclose(fast.losses, slow.losses, rtol=1e-12)
    assert all(p.grad is None for p in m.parameters())


def test_weighted_total_rows_and_gram_from_one_pass() -> None:
    """Rows of weight 0 inside the per-sample part still give their gradient, and count 0 in the total."""
    m, b = model(), batch(6, 2)
    w = torch.tensor([0.125, 0.125, 0.0, 0.5, 2.0, 0.0], dtype=F64)
    init = torch.randn(6, 174, 92, dtype=F64)

    def row_loss(logits: Tensor) -> Tensor:  # a different loss on the last rows, as H2C's replay rows
        return torch.cat([task_loss(logits[:4], {"target": b["target"][:4]}), distillation_error(logits[4:], init[4:])])

    got = sample_grads(m, b, row_loss, weights=w, per_sample=4)
    ref_task = per_sample_grads_reference(m, task_loss, {k: v[:4] for k, v in b.items()}).grads
    assert torch.allclose(got.grads, ref_task, rtol=1e-9, atol=1e-12)
    m.zero_grad()
    (w * row_loss(m(b))).sum().backward()
    assert torch.allclose(got.total, flat_grad(m), rtol=1e-9, atol=1e-12)
    gram = sample_grads(m, b, row_loss, weights=w, per_sample=4, gram=True)
    assert gram.grads is None and torch.allclose(gram.gram, ref_task @ ref_task.T, rtol=1e-9)
    assert torch.allclose(gram.total, got.total, rtol=1e-12, atol=1e-15)


def test_scores_from_the_gram_matrix_equal_the_scores_from_gradients() -> None:
    g = torch.randn(11, 40, dtype=F64)
    g[2] = 0.0  # a zero gradient: cosine 0 with everything
    assert torch.allclose(separation_scores_from_gram(g @ g.T, 8), separation_scores(g[:8], g[8:]), rtol=1e-12)
    assert torch.equal(separation_scores_from_gram(g[:8] @ g[:8].T, 8), separation_scores(g[:8], g[:0]))


def test_a_layer_without_a_rule_is_named() -> None:
    net = nn.Sequential(nn.Conv2d(C, 2, 3, padding=1), nn.BatchNorm2d(2), nn.Flatten(), nn.LazyLinear(3))

    class Wrapped(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = net

        def forward(self, b: dict[str, Tensor]) -> Tensor:
            return self.net(b["raster"].double() / 255)

    w = Wrapped().double()
    w(batch(2, 0))
    with pytest.raises(UnsupportedLayerError, match=r"net\.1 \(BatchNorm2d\)"):
        per_sample_grads(w, lambda z, b: z.square().sum(1), batch(2, 0))


def test_bilinear_matrix_resize_equals_interpolate() -> None:
    x = torch.randn(3, 44, 23, dtype=F64)
    want = F.interpolate(x[:, None], size=(174, 92), mode="bilinear", align_corners=False)[:, 0]
    got = bilinear_matrix(174, 44, x) @ x @ bilinear_matrix(92, 23, x).T
    assert torch.allclose(got, want, rtol=1e-12, atol=1e-12)


def _gss_reference_step(learner: GSS, b: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
    """GSS's gradient and scores by the vmap reference, without stepping (the learner's draw replayed)."""
    state = learner.generator.get_state()
    slots, n_train, n_compare = learner.memory.draw(learner.replay_batch)
    learner.generator.set_state(state)
    full = {k: torch.cat([b[k], learner.memory.get(slots)[k]]) for k in b} if slots.numel() else b
    g = per_sample_grads_reference(learner.model, task_loss, full).grads
    n = b["target"].shape[0]
    w = torch.zeros(g.shape[0], dtype=F64)
    w[: n + n_train] = 1.0 / (n + n_train)
    return w @ g, separation_scores(g[:n], g[n : n + n_compare])


def test_gss_fast_step_equals_the_reference() -> None:
    learner = GSS(model(3), task_loss, lr=1e-3, generator=torch.Generator().manual_seed(0), buffer_size=12,
                  replay_batch=4, compare=6)
    for s in range(5):
        b = batch(4, 10 + s)
        want_grad, want_scores = _gss_reference_step(learner, b)
        scores: list[Tensor] = []
        add = learner.memory.add
        learner.memory.add = lambda items, q: (scores.append(q), add(items, q))[1]  # type: ignore[method-assign]
        learner.observe(b)
        learner.memory.add = add  # type: ignore[method-assign]
        assert torch.allclose(flat_grad(learner.model), want_grad, rtol=1e-9, atol=1e-12)
        assert torch.allclose(scores[0].to(F64), want_scores, rtol=1e-9)


@pytest.mark.parametrize("kw", [{}, {"use_completion": False}, {"use_separation": False}],
                         ids=["h2c", "h2c_sp_only", "h2c_cp_only"])
def test_h2c_fast_path_equals_the_plain_reference_path(kw: dict) -> None:
    fast, plain = (H2C(model(4), task_loss, lr=1e-3, generator=torch.Generator().manual_seed(1), buffer_size=16,
                       alpha=0.7, beta=0.5, compare=6, replay_batch=4, fused=fused, **kw) for fused in (True, False))
    for s in range(5):
        b = batch(4, 20 + s)
        assert fast.observe(b) == pytest.approx(plain.observe(b), rel=1e-10)
        assert torch.allclose(flat_grad(fast.model), flat_grad(plain.model), rtol=1e-9, atol=1e-12)
    for a, c in zip(fast.model.parameters(), plain.model.parameters()):
        assert torch.allclose(a, c, rtol=1e-9, atol=1e-12)
    for name, buf in fast.buffers().items():
        other = plain.buffers()[name]
        assert torch.equal(buf.data["sample_id"], other.data["sample_id"])
        assert torch.allclose(buf.data[LOGITS_INIT], other.data[LOGITS_INIT], rtol=1e-9, atol=1e-12)
