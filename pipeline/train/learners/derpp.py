"""DER++ (Buzzega et al., 2020): DER plus the task loss on a second, independent replay draw."""
from __future__ import annotations

import torch
from torch import Tensor, nn

from h2c.interface import Batch, LossFn
from h2c.loss import LOGITS_INIT, distillation_error
from pipeline.train.learners.der import DER
from pipeline.train.learners.registry import ALPHA, BETA, REPLAY_BATCH, register


@register("derpp", label="DER++", settings=(ALPHA, BETA, REPLAY_BATCH))
class DERPP(DER):
    """``DER loss + beta * mean task loss(replay2)``, all three parts in one forward."""

    def __init__(
        self,
        model: nn.Module,
        loss_fn: LossFn,
        *,
        lr: float,
        generator: torch.Generator,
        buffer_size: int,
        replay_batch: int,
        alpha: float,
        beta: float,
    ) -> None:
        super().__init__(
            model, loss_fn, lr=lr, generator=generator, buffer_size=buffer_size, replay_batch=replay_batch, alpha=alpha
        )
        self.beta = beta

    def _replay_rows(self) -> list[Batch]:
        return [self.memory.sample(self.replay_batch), self.memory.sample(self.replay_batch)]

    def _replay_loss(self, logits: list[Tensor], replay: list[Batch]) -> Tensor:
        mse = distillation_error(logits[0], replay[0][LOGITS_INIT]).mean()
        return self.alpha * mse + self.beta * self.loss_fn(logits[1], replay[1]).mean()
