"""LwF: learning without forgetting (Li and Hoiem, 2017), a distillation baseline without memory.

At the end of each task the model is copied and frozen (the teacher). Every later step minimises

    mean task loss(new batch) + alpha * mean distillation_error(logits, teacher logits)

on the new batch only: the teacher's heatmap logits on the current inputs are the targets, the
squared logit error of :func:`h2c.loss.distillation_error` (DER's term, here with the frozen
previous model in place of stored logits). Before the first task end there is no teacher.
"""
from __future__ import annotations

import copy
from typing import Any

import torch
from torch import Tensor, nn

from h2c.interface import Batch, Learner, LossFn
from h2c.loss import distillation_error
from pipeline.train.learners.registry import Setting, register

ALPHA = Setting("alpha", float, 0.0, help="weight of the distillation to the model before the current task")


@register("lwf", label="LwF", settings=(ALPHA,), memory=False)
class LwF(Learner):
    """Task loss plus distillation to the frozen model of the last task end."""

    task_based = True

    def __init__(self, model: nn.Module, loss_fn: LossFn, *, lr: float, generator: torch.Generator, alpha: float) -> None:
        super().__init__(model, loss_fn, lr=lr, generator=generator)
        self.alpha = alpha
        self.teacher: nn.Module | None = None

    def targets(self, batch: Batch) -> Tensor:
        """The frozen previous model's logits on ``batch`` (the distillation targets)."""
        assert self.teacher is not None
        with torch.no_grad():
            return self.teacher(batch)

    def observe(self, batch: Batch) -> float:
        logits = self.model(batch)
        loss = self.loss_fn(logits, batch).mean()
        if self.teacher is not None:
            loss = loss + self.alpha * distillation_error(logits, self.targets(batch)).mean()
        return self._sgd_step(loss)

    def _freeze(self) -> nn.Module:
        teacher = copy.deepcopy(self.model)
        for p in teacher.parameters():
            p.requires_grad_(False)
        return teacher

    def end_task(self, task_data: Batch) -> None:
        self.teacher = self._freeze()

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "teacher": None if self.teacher is None else self.teacher.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.teacher = None
        if state["teacher"] is not None:
            self.teacher = self._freeze()
            self.teacher.load_state_dict(state["teacher"])
