"""Online EWC: elastic weight consolidation with a running Fisher (Schwarz et al., 2018; Kirkpatrick et al., 2017).

A regularisation baseline without memory. At the end of each task the diagonal empirical Fisher
of the task loss, ``F_t = mean_i g_i^2`` over the task's training samples (per-sample gradients,
one batched pass per chunk: :func:`h2c.grads.sample_grads`), is folded into the running Fisher
``F = gamma * F + F_t`` and the parameters are anchored, ``theta* = theta``. Every step minimises

    mean task loss + penalty / 2 * sum_k F_k (theta_k - theta*_k)^2

(no penalty before the first task ends). mammoth's ``ewc_on`` is the same rule with the
Fisher of the log-likelihood of a classifier; here the task loss is the heatmap focal loss.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from h2c.grads import sample_grads, trainable
from h2c.interface import Batch, Learner, LossFn, batch_size, select
from pipeline.train.learners.registry import Setting, register

PENALTY = Setting("penalty", float, 0.0, help="EWC's lambda: weight of the Fisher-weighted quadratic penalty")
GAMMA = Setting("gamma", float, 0.0, high=1.0, help="online EWC's decay of the running Fisher at each task end")
#: Samples per per-sample-gradient pass of the Fisher (bounds memory: chunk x parameters floats).
FISHER_CHUNK = 64


def flat_params(model: nn.Module) -> Tensor:
    """The trainable parameters as one flat row (h2c.grads' order), differentiable."""
    return torch.cat([p.reshape(-1) for p in trainable(model).values()])


def diagonal_fisher(model: nn.Module, loss_fn: LossFn, data: Batch, chunk: int = FISHER_CHUNK) -> Tensor:
    """``mean_i g_i^2``: the diagonal empirical Fisher of ``loss_fn`` over the samples of ``data``, [P]."""
    device = next(model.parameters()).device
    n = batch_size(data)
    total = torch.zeros_like(flat_params(model).detach())
    for start in range(0, n, chunk):
        rows = {k: v.to(device) for k, v in select(data, slice(start, start + chunk)).items()}
        g = sample_grads(model, rows, lambda logits: loss_fn(logits, rows))
        total += g.grads.square().sum(dim=0)
    return total / max(n, 1)


@register("ewc", label="EWC (online)", settings=(PENALTY, GAMMA), memory=False)
class EWC(Learner):
    """Task loss plus the online-EWC penalty towards the parameters at the last task end."""

    task_based = True

    def __init__(self, model: nn.Module, loss_fn: LossFn, *, lr: float, generator: torch.Generator,
                 penalty: float, gamma: float) -> None:
        super().__init__(model, loss_fn, lr=lr, generator=generator)
        self.penalty, self.gamma = penalty, gamma
        self.fisher: Tensor | None = None  # running Fisher F, [P]
        self.anchor: Tensor | None = None  # theta* at the last task end, [P]

    def quadratic_penalty(self) -> Tensor:
        """``penalty / 2 * sum F (theta - theta*)^2`` (0 before the first task end)."""
        if self.fisher is None or self.anchor is None:
            return flat_params(self.model).new_zeros(())
        return 0.5 * self.penalty * (self.fisher * (flat_params(self.model) - self.anchor).square()).sum()

    def observe(self, batch: Batch) -> float:
        return self._sgd_step(self.loss_fn(self.model(batch), batch).mean() + self.quadratic_penalty())

    def end_task(self, task_data: Batch) -> None:
        fisher = diagonal_fisher(self.model, self.loss_fn, task_data)
        self.fisher = fisher if self.fisher is None else self.gamma * self.fisher + fisher
        self.anchor = flat_params(self.model).detach().clone()

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "fisher": self.fisher, "anchor": self.anchor}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.fisher, self.anchor = state["fisher"], state["anchor"]
