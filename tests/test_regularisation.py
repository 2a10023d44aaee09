"""The regularisation baselines: online EWC's Fisher and penalty, LwF's frozen teacher."""
from __future__ import annotations

import copy

import torch
from torch import nn

from h2c.interface import select
from pipeline.train.learners.ewc import EWC, diagonal_fisher, flat_params
from pipeline.train.learners.lwf import LwF
from pipeline.train.learners.vanilla import Vanilla
from h2c.loss import distillation_error
from test_learners import TinyModel, make_batch, tiny_loss


def ewc(penalty: float = 2.0, gamma: float = 0.5, seed: int = 0) -> EWC:
    torch.manual_seed(seed)
    return EWC(TinyModel(), tiny_loss, lr=0.05, generator=torch.Generator().manual_seed(seed), penalty=penalty, gamma=gamma)


def test_fisher_is_the_mean_squared_per_sample_gradient() -> None:
    model, data = TinyModel(), make_batch(70, 0)  # 70 > one chunk of 64: the chunks add up
    expected = torch.zeros_like(flat_params(model))
    for i in range(70):
        model.zero_grad()
        tiny_loss(model(select(data, slice(i, i + 1))), select(data, slice(i, i + 1))).sum().backward()
        expected += torch.cat([p.grad.reshape(-1) for p in model.parameters()]).square()
    torch.testing.assert_close(diagonal_fisher(model, tiny_loss, data), expected / 70)


def test_penalty_is_zero_at_the_anchor_and_fisher_weighted_away_from_it() -> None:
    learner = ewc(penalty=2.0)
    assert float(learner.quadratic_penalty().detach()) == 0.0  # no task ended yet
    learner.end_task(make_batch(16, 0))
    assert float(learner.quadratic_penalty().detach()) == 0.0  # at the anchor
    fisher = torch.linspace(0.0, 3.0, flat_params(learner.model).numel())
    learner.fisher = fisher
    delta = torch.linspace(-1.0, 1.0, fisher.numel())
    with torch.no_grad():
        start = 0
        for p in learner.model.parameters():
            p += delta[start : start + p.numel()].reshape(p.shape)
            start += p.numel()
    torch.testing.assert_close(learner.quadratic_penalty(), 0.5 * 2.0 * (fisher * delta.square()).sum())
    # doubling the distance quadruples the penalty; a direction of zero Fisher costs nothing
    with torch.no_grad():
        start = 0
        for p in learner.model.parameters():
            p += delta[start : start + p.numel()].reshape(p.shape)
            start += p.numel()
    torch.testing.assert_close(learner.quadratic_penalty(), 4 * 0.5 * 2.0 * (fisher * delta.square()).sum())
    learner.anchor = flat_params(learner.model).detach().clone()
    learner.anchor[0] += 5.0  # fisher[0] == 0
    assert float(learner.quadratic_penalty().detach()) == 0.0


def test_online_fisher_decays_by_gamma_and_the_anchor_moves() -> None:
    learner = ewc(gamma=0.5)
    first, second = make_batch(16, 0), make_batch(16, 100, sign=-1.0)
    learner.end_task(first)
    f1 = learner.fisher.clone()
    for step in range(3):
        learner.observe(make_batch(4, 200 + 4 * step, sign=-1.0))
    f2 = diagonal_fisher(learner.model, tiny_loss, second)
    learner.end_task(second)
    torch.testing.assert_close(learner.fisher, 0.5 * f1 + f2)
    torch.testing.assert_close(learner.anchor, flat_params(learner.model).detach())


def test_the_penalty_holds_the_weights_near_the_anchor_the_more_the_larger_it_is() -> None:
    drift = []
    for penalty in (0.0, 10.0, 100.0, 1000.0):
        learner = ewc(penalty=penalty, seed=1)
        learner.end_task(make_batch(32, 0))
        for step in range(20):
            learner.observe(make_batch(8, 100 + 8 * step, sign=-1.0))  # a task that pulls the weights away
        drift.append(float((flat_params(learner.model).detach() - learner.anchor).norm()))
    assert drift == sorted(drift, reverse=True) and drift[-1] < 0.2 * drift[0]


def test_before_the_first_task_end_both_train_as_vanilla() -> None:
    torch.manual_seed(4)
    vanilla = Vanilla(TinyModel(), tiny_loss, lr=0.05, generator=torch.Generator())
    torch.manual_seed(4)
    lwf = LwF(TinyModel(), tiny_loss, lr=0.05, generator=torch.Generator(), alpha=3.0)
    e = ewc(penalty=3.0, seed=4)
    for step in range(4):
        batch = make_batch(4, 4 * step)
        assert vanilla.observe(batch) == lwf.observe(batch) == e.observe(batch)


def test_lwf_target_is_the_frozen_previous_models_output() -> None:
    torch.manual_seed(2)
    learner = LwF(TinyModel(), tiny_loss, lr=0.1, generator=torch.Generator(), alpha=0.7)
    for step in range(3):
        learner.observe(make_batch(4, 4 * step))
    learner.end_task(make_batch(8, 40))
    previous = copy.deepcopy(learner.model)
    probe = make_batch(5, 500)
    for step in range(6):
        batch = make_batch(4, 60 + 4 * step, sign=-1.0)
        logits, targets = learner.model(batch), previous(batch)
        expected = tiny_loss(logits, batch).mean() + 0.7 * distillation_error(logits, targets).mean()
        assert abs(learner.observe(batch) - float(expected.detach())) < 1e-6
    assert not torch.equal(learner.model(probe), previous(probe))  # the student moved ...
    torch.testing.assert_close(learner.targets(probe), previous(probe), rtol=0, atol=0)  # ... the teacher did not
    assert all(not p.requires_grad for p in learner.teacher.parameters())
    learner.end_task(make_batch(8, 80))  # a new task end: the teacher becomes the current model
    torch.testing.assert_close(learner.targets(probe), learner.model(probe).detach(), rtol=0, atol=0)


def test_regularisers_keep_no_memory() -> None:
    for learner in (ewc(), LwF(TinyModel(), tiny_loss, lr=0.1, generator=torch.Generator(), alpha=1.0)):
        learner.observe(make_batch(4, 0))
        learner.end_task(make_batch(8, 10))
        assert learner.memory_sample_ids().numel() == 0 and learner.task_based
        assert isinstance(learner.model, nn.Module)
