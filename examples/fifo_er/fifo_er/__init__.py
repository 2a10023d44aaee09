"""ER with a first-in-first-out memory: replay of the most recent ``buffer_size`` samples.

An example method of a package outside the toolkit. Importing this module registers it (the
entry point ``fifo_er`` of the group ``h2c.methods`` names this module); its setting
``replay_batch`` comes from params.yaml ``methods.fifo_er``.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import nn

from h2c.buffers import MemoryBuffer
from h2c.interface import Batch, Learner, LossFn, batch_size, concat
from pipeline.train.learners import Setting, register


@register("fifo_er", label="ER (FIFO memory)", settings=(Setting("replay_batch", int, 1),))
class FifoER(Learner):
    """Task loss on ``concat(new, replay)``; the memory keeps the latest samples, overwriting the oldest."""

    def __init__(self, model: nn.Module, loss_fn: LossFn, *, lr: float, generator: torch.Generator,
                 buffer_size: int, replay_batch: int) -> None:
        super().__init__(model, loss_fn, lr=lr, generator=generator)
        self.memory = MemoryBuffer(buffer_size, generator)
        self.replay_batch = replay_batch

    def observe(self, batch: Batch) -> float:
        full = concat(batch, self.memory.sample(self.replay_batch), keys=list(batch)) if len(self.memory) else batch
        value = self._sgd_step(self.loss_fn(self.model(full), full).mean())
        n = batch_size(batch)
        rows = torch.arange(max(0, n - self.memory.capacity), n)  # a batch larger than the memory: its tail
        self.memory.write((self.memory.seen + rows) % self.memory.capacity, batch, rows)
        self.memory.seen += n
        return value

    def buffers(self) -> dict[str, Any]:
        return {"memory": self.memory}
