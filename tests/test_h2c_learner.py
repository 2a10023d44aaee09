"""H2C learner: loss terms, fused vs plain gradient, comparisons, determinism, checkpoints."""
from __future__ import annotations

import copy

import pytest
import torch
from torch import Tensor, nn

import h2c.learner
from h2c.buffers import separation_scores, separation_scores_from_gram
from h2c.grads import flat_grad, per_sample_grads
from h2c.interface import select
from h2c.learner import H2C
from h2c.loss import LOGITS_INIT, distillation_error, replay_loss

C, H, W, A, T, F = 3, 12, 8, 4, 10, 9
OUT = (10, 6)  # small heatmap for speed; the learner is shape-agnostic
KEYS = {"raster", "agents", "agents_valid", "target", "future", "speed_final", "heading_final", "sample_id"}


class Tiny(nn.Module):
    """Conv on the raster + linear on the agents -> logits [N, *OUT]."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(C, 2, 3, padding=1)
        self.head = nn.Linear(2 * H * W + A * T * F, OUT[0] * OUT[1])

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        feat = torch.tanh(self.conv(batch["raster"].to(self.conv.weight.dtype) / 255)).flatten(1)
        agents = (batch["agents"] * batch["agents_valid"].unsqueeze(-1)).flatten(1)
        return self.head(torch.cat([feat, agents], 1)).reshape(-1, *OUT)


def task_loss(logits: Tensor, batch: dict[str, Tensor]) -> Tensor:
    flat = logits.flatten(1)
    return (flat.mean(1) - batch["target"][:, 0] / 10).square() + 0.1 * flat.square().mean(1)


def fake_batch(n: int, seed: int, dtype: torch.dtype = torch.float32) -> dict[str, Tensor]:
    """The contract's batch keys (float keys in ``dtype``), with a small raster."""
    g = torch.Generator().manual_seed(seed)
    future = torch.randn(n, 30, 2, generator=g, dtype=dtype) * 10
    return {
        "raster": torch.randint(0, 256, (n, C, H, W), generator=g, dtype=torch.uint8),
        "agents": torch.randn(n, A, T, F, generator=g, dtype=dtype),
        "agents_valid": torch.rand(n, A, T, generator=g) > 0.3,
        "target": future[:, -1].clone(),
        "future": future,
        "speed_final": torch.rand(n, generator=g, dtype=dtype) * 15,
        "heading_final": torch.rand(n, generator=g, dtype=dtype) * 6 - 3,
        "sample_id": torch.arange(seed * 100, seed * 100 + n, dtype=torch.long),
    }


def make(seed: int = 0, dtype: torch.dtype = torch.float32, **kw: object) -> H2C:
    torch.manual_seed(seed)
    kw = {"buffer_size": 20, **kw}
    return H2C(Tiny().to(dtype), task_loss, lr=1e-2, generator=torch.Generator().manual_seed(seed), **kw)


def run(learner: H2C, seeds: range, dtype: torch.dtype = torch.float32) -> list[float]:
    return [learner.observe(fake_batch(8, s, dtype)) for s in seeds]


def assert_buffers_equal(a: H2C, b: H2C, exact: bool = True) -> None:
    assert a.buffers().keys() == b.buffers().keys()
    for name, buf in a.buffers().items():
        other = b.buffers()[name]
        assert (len(buf), buf.seen) == (len(other), other.seen)
        for k, v in buf.data.items():
            same = torch.equal if exact or not v.is_floating_point() else torch.allclose
            assert same(v, other.data[k]), (name, k)
    if "separation" in a.buffers():
        same = torch.equal if exact else torch.allclose
        assert same(a.separation.scores, b.separation.scores)


def spy_scores(monkeypatch: pytest.MonkeyPatch) -> list[dict[str, Tensor]]:
    """Record every scoring of the learner, from gradients (plain path) or their Gram matrix (fused
    path): the scores, and the Gram matrix of the B memory gradients compared against."""
    calls: list[dict[str, Tensor]] = []

    def direct(new_grads: Tensor, memory_grads: Tensor) -> Tensor:
        q = separation_scores(new_grads, memory_grads)
        calls.append({"q": q, "memory_gram": memory_grads @ memory_grads.T})
        return q

    def from_gram(gram: Tensor, n_new: int) -> Tensor:
        q = separation_scores_from_gram(gram, n_new)
        calls.append({"q": q, "memory_gram": gram[n_new:, n_new:]})
        return q

    monkeypatch.setattr(h2c.learner, "separation_scores", direct)
    monkeypatch.setattr(h2c.learner, "separation_scores_from_gram", from_gram)
    return calls


def test_replay_loss_is_task_loss_plus_mean_squared_distillation() -> None:
    mem = fake_batch(4, 1)
    logits = torch.randn(4, *OUT)
    mem[LOGITS_INIT] = torch.randn(4, *OUT)
    want = task_loss(logits, mem) + ((logits - mem[LOGITS_INIT]) ** 2).sum((1, 2)) / (OUT[0] * OUT[1])
    assert torch.allclose(replay_loss(task_loss)(logits, mem), want)
    assert torch.equal(distillation_error(logits, logits), torch.zeros(4))


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"compare": 3, "replay_batch": 5},
        {"compare": 6, "replay_batch": 2},
        {"use_completion": False},
        {"use_separation": False},
    ],
)
def test_h2c_loss_is_the_sum_of_its_terms(fused: bool, kw: dict) -> None:
    alpha, beta = 0.7, 0.3
    learner = make(alpha=alpha, beta=beta, fused=fused, **kw)
    run(learner, range(1, 4))
    batch = fake_batch(8, 9)
    state = learner.generator.get_state()
    model = copy.deepcopy(learner.model)
    want = task_loss(model(batch), batch).mean()
    if learner.separation is not None:  # the same draw as observe: M_sp first, then M_cp
        drawn = learner.separation.draw(learner.replay_batch)[0]
        sp = learner.separation.get(drawn)
        sp = select(sp, slice(0, learner.replay_batch))
        want = want + alpha * replay_loss(task_loss)(model(sp), sp).mean()
    if learner.completion is not None:
        cp = learner.completion.sample(learner.replay_batch)
        want = want + beta * replay_loss(task_loss)(model(cp), cp).mean()
    learner.generator.set_state(state)
    assert learner.observe(batch) == pytest.approx(want.item(), rel=1e-5)


def test_fused_gradient_and_scores_equal_the_plain_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """The fast path (one pass, layer rules, Gram scores) against the plain one (ordinary backward, vmap
    per-sample gradients). Float64, so that Adam's normalisation of near-zero gradient entries does not
    amplify rounding."""
    calls = spy_scores(monkeypatch)
    f64 = torch.float64
    fused, plain = make(1, f64, beta=0.5, fused=True), make(1, f64, beta=0.5, fused=False)
    scores: dict[bool, list[Tensor]] = {True: [], False: []}
    for s in range(6):
        batch = fake_batch(8, 20 + s, f64)
        loss_f = fused.observe(batch)
        scores[True].append(calls[-1]["q"])
        loss_p = plain.observe(batch)
        scores[False].append(calls[-1]["q"])
        assert loss_f == pytest.approx(loss_p, rel=1e-12)
        g_f, g_p = flat_grad(fused.model), flat_grad(plain.model)
        assert g_p.norm() > 0 and torch.allclose(g_f, g_p, rtol=1e-10, atol=1e-12)
    for a, b in zip(fused.model.parameters(), plain.model.parameters()):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-12)
    assert len(calls) == 12
    assert all(torch.allclose(a, b, rtol=1e-10) for a, b in zip(scores[True], scores[False]))
    assert_buffers_equal(fused, plain, exact=False)


@pytest.mark.parametrize("fused", [True, False])
def test_scores_compare_against_b_distinct_memory_samples(monkeypatch: pytest.MonkeyPatch, fused: bool) -> None:
    calls = spy_scores(monkeypatch)
    learner = make(2, buffer_size=40, compare=8, replay_batch=4, fused=fused)  # |M_sp| = 20
    run(learner, range(1, 5))
    assert [c["memory_gram"].shape[0] for c in calls] == [0, 8, 8, 8]  # empty memory, then B = 8 (> replay_batch)
    for c in calls[1:]:
        g = c["memory_gram"]
        dist2 = g.diagonal()[:, None] + g.diagonal()[None, :] - 2 * g  # squared distances between the gradients
        assert dist2.add(torch.eye(8) * 1e9).min() > 0  # pairwise distinct samples


@pytest.mark.parametrize("fused", [True, False])
def test_new_and_memory_samples_are_scored_with_the_task_loss(monkeypatch: pytest.MonkeyPatch, fused: bool) -> None:
    """Algorithm 1: one loss l for the new sample's gradient and the memory samples' (not the replay loss)."""
    learner = make(8, fused=fused)
    run(learner, range(1, 4))  # stored logits_init now differ from the model's logits
    batch = fake_batch(8, 9)
    state = learner.generator.get_state()
    model = copy.deepcopy(learner.model)
    drawn, _, n_compare = learner.separation.draw(learner.replay_batch)
    compared = select(learner.separation.get(drawn), slice(0, n_compare))
    new_grads = per_sample_grads(model, task_loss, batch).grads
    want = separation_scores(new_grads, per_sample_grads(model, task_loss, compared).grads)
    with_replay_loss = separation_scores(new_grads, per_sample_grads(model, replay_loss(task_loss), compared).grads)
    assert not torch.allclose(want, with_replay_loss, atol=1e-4)  # the check can tell the two losses apart
    learner.generator.set_state(state)
    calls = spy_scores(monkeypatch)
    learner.observe(batch)
    assert len(calls) == 1 and torch.allclose(calls[0]["q"], want, atol=1e-5)


@pytest.mark.parametrize("fused", [True, False])
def test_samples_scored_against_an_empty_buffer_get_the_first_score(fused: bool) -> None:
    learner = make(9, fused=fused)
    learner.observe(fake_batch(8, 1))  # M_sp was empty: nothing to compare with
    assert torch.equal(learner.separation.scores[:8], torch.full((8,), 0.1))
    learner.observe(fake_batch(8, 2))
    assert not torch.allclose(learner.separation.scores[8:10], torch.full((2,), 0.1))


def test_stored_items_are_the_batch_with_pre_step_logits() -> None:
    learner = make(3)
    batch = fake_batch(8, 4)
    before = learner.model(batch).detach()
    learner.observe(batch)
    for buf in learner.buffers().values():
        assert set(buf.data) == KEYS | {LOGITS_INIT}
        assert torch.allclose(buf.data[LOGITS_INIT][:8], before, atol=1e-6)
        assert torch.equal(buf.data["target"][:8], batch["target"])  # float labels, not integers
    assert learner.memory_sample_ids().tolist() == batch["sample_id"].tolist() * 2


def test_buffer_split_and_ablations() -> None:
    both = make(buffer_size=500)
    assert both.separation.capacity == both.completion.capacity == 250
    sp_only = make(buffer_size=500, use_completion=False)
    assert sp_only.completion is None and sp_only.separation.capacity == 500
    assert list(sp_only.buffers()) == ["separation"]
    cp_only = make(buffer_size=500, use_separation=False)
    assert cp_only.separation is None and cp_only.completion.capacity == 500
    with pytest.raises(ValueError, match="at least one"):
        make(use_separation=False, use_completion=False)


def test_same_seed_same_losses_and_memory() -> None:
    a, b = make(4), make(4)
    assert run(a, range(1, 7)) == run(b, range(1, 7))
    assert torch.equal(a.memory_sample_ids(), b.memory_sample_ids())
    assert_buffers_equal(a, b)
    c = make(5)
    assert run(c, range(1, 7)) != run(a, range(7, 13))


def test_state_dict_round_trip() -> None:
    a = make(6)
    run(a, range(1, 5))
    state = copy.deepcopy(a.state_dict())
    assert torch.equal(state["buffers"]["separation"]["scores"], a.separation.scores[: len(a.separation)])
    b = make(7)
    b.load_state_dict(state)
    assert run(a, range(5, 9)) == run(b, range(5, 9))
    assert_buffers_equal(a, b)
