"""GSS: gradient-based sample selection (Aljundi et al., 2019), with H2C's separation-buffer rule.

The memory is :class:`h2c.buffers.SeparationBuffer` (paper Algorithm 1, GSS-greedy): each new
sample is scored q = 1 + max cosine similarity between its task-loss gradient and the
gradients of B = ``compare`` random memory samples (0.1 while the memory is empty, as
GSS-greedy), and admitted by the buffer's rule. Replay
is mixed into the batch: the step minimises the mean task loss over ``concat(new, replay)``.

One per-sample-gradient pass (:func:`h2c.grads.per_sample_grads`: one batched forward and
backward) over ``concat(new, memory draw)`` yields both the scores (its rows) and the training
gradient (their weighted mean), so there is no second backward. The draw is ``max(compare, replay_batch)`` distinct memory samples: the first
``replay_batch`` are replayed, the first ``compare`` are the comparison set. All gradients
are taken at the parameters before the update. Departures from mammoth's GSS, following
the paper: B memory samples are drawn per batch rather than GSS's separate comparison
batches, and stored scores are not refreshed after admission.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import nn

from h2c.buffers import SeparationBuffer, separation_scores_from_gram
from h2c.grads import sample_grads, write_grad
from h2c.interface import Batch, Learner, LossFn, batch_size, concat
from pipeline.train.learners.registry import COMPARE, REPLAY_BATCH, register


@register("gss", label="GSS", settings=(COMPARE, REPLAY_BATCH))
class GSS(Learner):
    """Separation-buffer memory, replay mixed into the batch."""

    def __init__(
        self,
        model: nn.Module,
        loss_fn: LossFn,
        *,
        lr: float,
        generator: torch.Generator,
        buffer_size: int,
        replay_batch: int,
        compare: int,
    ) -> None:
        super().__init__(model, loss_fn, lr=lr, generator=generator)
        self.memory = SeparationBuffer(buffer_size, generator, compare)
        self.replay_batch = replay_batch

    def observe(self, batch: Batch) -> float:
        n, keys = batch_size(batch), list(batch)
        slots, n_train, n_compare = self.memory.draw(self.replay_batch)
        drawn = slots.numel()
        full = concat(batch, self.memory.get(slots), keys=keys) if drawn else batch
        weights = torch.zeros(n + drawn, dtype=torch.float64, device=self.device)
        weights[: n + n_train] = 1.0 / (n + n_train)
        g = sample_grads(self.model, full, lambda logits: self.loss_fn(logits, full), weights=weights,
                         per_sample=n + n_compare, gram=True)
        self.optimizer.zero_grad(set_to_none=True)
        write_grad(self.model, g.total)
        self.optimizer.step()
        self.memory.add(batch, separation_scores_from_gram(g.gram, n))
        return float(weights.to(g.losses.dtype) @ g.losses)

    def buffers(self) -> dict[str, Any]:
        return {"memory": self.memory}
