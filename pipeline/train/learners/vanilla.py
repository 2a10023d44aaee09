"""Vanilla: plain fine-tuning on the stream (the lower bound; Joint reuses it as a run mode)."""
from __future__ import annotations

from h2c.interface import Batch, Learner
from pipeline.train.learners.registry import register


@register("joint", label="Joint", memory=False, joint=True)
@register("vanilla", label="Vanilla", memory=False)
class Vanilla(Learner):
    """One Adam step on the mean task loss of each incoming batch; no memory."""

    def observe(self, batch: Batch) -> float:
        loss = self.loss_fn(self.model(batch), batch).mean()
        return self._sgd_step(loss)
