"""Shared part of the reservoir-replay baselines (ER, DER, DER++): one reservoir memory."""
from __future__ import annotations

from typing import Any

import torch
from torch import nn

from h2c.buffers import ReservoirBuffer
from h2c.interface import Learner, LossFn


class ReservoirLearner(Learner):
    """A learner with one reservoir memory ``self.memory`` of ``buffer_size`` samples.

    The memory stores the batch keys as they arrive (``sample_id`` included, so the run can
    report which task each slot came from) plus whatever extra keys a method adds.
    """

    def __init__(
        self,
        model: nn.Module,
        loss_fn: LossFn,
        *,
        lr: float,
        generator: torch.Generator,
        buffer_size: int,
        replay_batch: int,
    ) -> None:
        super().__init__(model, loss_fn, lr=lr, generator=generator)
        self.memory = ReservoirBuffer(buffer_size, generator)
        self.replay_batch = replay_batch

    def buffers(self) -> dict[str, Any]:
        return {"memory": self.memory}
