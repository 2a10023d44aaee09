"""DER: dark experience replay (Buzzega et al., 2020) — replay of logits stored at insertion time."""
from __future__ import annotations

import torch
from torch import Tensor, nn

from h2c.interface import Batch, LossFn, batch_size, concat
from h2c.loss import LOGITS_INIT, distillation_error
from pipeline.train.learners._replay import ReservoirLearner
from pipeline.train.learners.registry import ALPHA, REPLAY_BATCH, register


@register("der", label="DER", settings=(ALPHA, REPLAY_BATCH))
class DER(ReservoirLearner):
    """``mean task loss(new) + alpha * MSE(logits(replay), stored logits)``.

    One forward over ``concat(new, replay)`` (the model has no batch statistics, so this equals
    separate forwards). The stored logits are those of the same forward, i.e. before this
    step's update, as in the DER paper and mammoth. The MSE is the mean over samples and
    heatmap cells (mammoth's ``F.mse_loss``), which keeps alpha on the scale of the task loss.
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
        alpha: float,
    ) -> None:
        super().__init__(model, loss_fn, lr=lr, generator=generator, buffer_size=buffer_size, replay_batch=replay_batch)
        self.alpha = alpha

    def _replay_rows(self) -> list[Batch]:
        """Memory samples to append to the batch (DER: one draw of ``replay_batch``)."""
        return [self.memory.sample(self.replay_batch)]

    def _replay_loss(self, logits: list[Tensor], replay: list[Batch]) -> Tensor:
        return self.alpha * distillation_error(logits[0], replay[0][LOGITS_INIT]).mean()

    def observe(self, batch: Batch) -> float:
        n, keys = batch_size(batch), list(batch)
        replay = self._replay_rows() if len(self.memory) else []
        full = concat(batch, *replay, keys=keys) if replay else batch
        logits = self.model(full)
        loss = self.loss_fn(logits[:n], batch).mean()
        if replay:
            sizes = [batch_size(r) for r in replay]
            loss = loss + self._replay_loss(list(torch.split(logits[n:], sizes)), replay)
        value = self._sgd_step(loss)
        self.memory.add({**batch, LOGITS_INIT: logits[:n].detach()})
        return value
