"""ER: experience replay with a reservoir memory of raw samples (Chaudhry et al., 2019)."""
from __future__ import annotations

from h2c.interface import Batch, concat
from pipeline.train.learners._replay import ReservoirLearner
from pipeline.train.learners.registry import REPLAY_BATCH, register


@register("er", label="ER", settings=(REPLAY_BATCH,))
class ER(ReservoirLearner):
    """Task loss on ``concat(new, replay)`` in one forward/backward, then reservoir insertion.

    As in mammoth, the replayed samples are mixed into the batch (the mean is over all rows)
    and the memory is updated with the new samples after the step.
    """

    def observe(self, batch: Batch) -> float:
        keys = list(batch)
        full = concat(batch, self.memory.sample(self.replay_batch), keys=keys) if len(self.memory) else batch
        loss = self.loss_fn(self.model(full), full).mean()
        value = self._sgd_step(loss)
        self.memory.add(batch)
        return value
