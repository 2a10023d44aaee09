"""H2C's task-free replay loss.

L_replay(M) = task loss on the memory samples (with their stored float labels) + squared
error between the model's current logits and the logits stored at insertion time
(``logits_init``). The squared error is reduced per sample by the mean over all output
elements (the 174 x 92 heatmap pixels), so each sample contributes one number, on the
same per-sample footing as the task loss; the batch mean is taken by the caller.
"""
from __future__ import annotations

from torch import Tensor

from h2c.interface import Batch, LossFn

#: Memory key holding the model's logits at insertion time (float, same shape as the logits).
LOGITS_INIT = "logits_init"


def distillation_error(logits: Tensor, logits_init: Tensor) -> Tensor:
    """Mean over all non-batch elements of (logits - logits_init)^2, shape [N] (logit units squared)."""
    return (logits - logits_init).square().flatten(1).mean(dim=1)


def replay_loss(loss_fn: LossFn) -> LossFn:
    """The per-sample replay loss ``loss_fn(logits, m) + distillation_error(logits, m[LOGITS_INIT])``."""

    def fn(logits: Tensor, memory: Batch) -> Tensor:
        return loss_fn(logits, memory) + distillation_error(logits, memory[LOGITS_INIT])

    return fn

