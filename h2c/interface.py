"""The one learner interface shared by every method.

A *batch* is a ``dict[str, Tensor]`` whose tensors share the leading sample dimension
(keys and shapes: ``pipeline.data.loader.BATCH_KEYS``). A learner owns the model and its
optimiser and is fed the stream one batch at a time through :meth:`Learner.observe`.
The task id never reaches a task-free learner: only task-based methods (A-GEM) override
:meth:`Learner.end_task`, which the run calls at a task boundary with that task's data.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from h2c.optim import Adam

Batch = dict[str, Tensor]
#: (model output, batch) -> per-sample task loss, shape [N].
LossFn = Callable[[Tensor, Batch], Tensor]


def batch_size(batch: Batch) -> int:
    return next(iter(batch.values())).shape[0]


def select(batch: Batch, index: Tensor | slice) -> Batch:
    """Rows ``index`` of every tensor of the batch."""
    return {k: v[index] for k, v in batch.items()}


def concat(*batches: Batch, keys: list[str] | None = None) -> Batch:
    """Concatenate batches along the sample dimension (on ``keys``, default: the first's)."""
    keys = keys if keys is not None else list(batches[0])
    return {k: torch.cat([b[k] for b in batches]) for k in keys}


class Learner:
    """Base class: a model, its Adam optimiser and a generator for the method's randomness."""

    #: True for methods that need task boundaries (A-GEM); False for task-free ones.
    task_based: bool = False

    def __init__(self, model: nn.Module, loss_fn: LossFn, *, lr: float, generator: torch.Generator) -> None:
        self.model = model
        self.loss_fn = loss_fn
        self.optimizer = Adam(model.parameters(), lr=lr)
        self.generator = generator

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def observe(self, batch: Batch) -> float:
        """One optimisation step on ``batch`` (plus the method's replay); returns the loss."""
        raise NotImplementedError

    def end_task(self, task_data: Batch) -> None:
        """Task-boundary hook, used only by task-based methods; ``task_data`` is the task's training set."""

    def memory_sample_ids(self) -> Tensor:
        """``sample_id`` of every occupied slot of :meth:`buffers`, in their order (CPU int64; a
        sample held in two buffers appears twice; empty for memory-free methods)."""
        ids = [buf.data["sample_id"][: len(buf)].cpu() for buf in self.buffers().values() if len(buf)]
        return torch.cat(ids) if ids else torch.empty(0, dtype=torch.long)

    def _sgd_step(self, loss: Tensor) -> float:
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return float(loss.detach())

    def buffers(self) -> dict[str, Any]:
        """Named memory buffers (objects with ``state_dict``/``load_state_dict``)."""
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "buffers": {name: buf.state_dict() for name, buf in self.buffers().items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        for name, buf in self.buffers().items():
            buf.load_state_dict(state["buffers"][name])
