"""A-GEM: averaged gradient episodic memory (Chaudhry et al., 2019), the paper's task-based baseline.

The memory is filled at task boundaries only (:meth:`AGEM.end_task`). The total memory is split
equally over the tasks seen so far: after the k-th boundary each task may hold
``buffer_size // k`` slots; earlier tasks are evicted down to that quota (their stored samples
are a uniform random subset of the task, so keeping a prefix keeps a uniform subset) and the
new task contributes a uniform random subset of its training set. mammoth instead fixes the
quota as ``buffer_size // n_tasks`` from the start and stores only one loader batch per task;
we follow the paper's "buffer size = total memory" reading, which uses the whole memory at
every point of the stream.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from h2c.buffers import MemoryBuffer
from h2c.grads import flat_grad, write_grad
from h2c.interface import Batch, Learner, LossFn, batch_size, concat
from pipeline.train.learners.registry import REPLAY_BATCH, register


def project(g: Tensor, g_ref: Tensor) -> Tensor:
    """A-GEM's projection: ``g - (g.g_ref / g_ref.g_ref) g_ref`` when ``g.g_ref < 0``, else ``g``.

    Branch-free (no host synchronisation); a zero ``g_ref`` leaves ``g`` unchanged.
    """
    dot = torch.dot(g, g_ref)
    coef = torch.clamp(dot, max=0.0) / torch.dot(g_ref, g_ref).clamp_min(torch.finfo(g.dtype).tiny)
    return g - coef * g_ref


@register("agem", label="A-GEM", settings=(REPLAY_BATCH,))
class AGEM(Learner):
    """Gradient of the new batch, projected so it does not increase the loss on a memory sample."""

    task_based = True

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
        self.buffer_size = buffer_size
        self.replay_batch = replay_batch
        self.memory = MemoryBuffer(buffer_size, generator)
        #: Slots held by each task seen so far, in stream order; task k occupies a contiguous range.
        self.task_counts: list[int] = []

    def observe(self, batch: Batch) -> float:
        loss = self.loss_fn(self.model(batch), batch).mean()
        if not len(self.memory):
            return self._sgd_step(loss)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        g = flat_grad(self.model)
        self.optimizer.zero_grad(set_to_none=True)
        memory = self.memory.sample(self.replay_batch)
        self.loss_fn(self.model(memory), memory).mean().backward()
        write_grad(self.model, project(g, flat_grad(self.model)))
        self.optimizer.step()
        return float(loss.detach())

    def end_task(self, task_data: Batch) -> None:
        """Evict every stored task down to the new quota, then store a random subset of this task."""
        quota = self.buffer_size // (len(self.task_counts) + 1)
        starts = torch.tensor([0, *self.task_counts]).cumsum(0)[:-1].tolist()
        keep = [torch.arange(s, s + min(c, quota)) for s, c in zip(starts, self.task_counts)]
        self.task_counts = [min(c, quota) for c in self.task_counts]
        rows = torch.randperm(batch_size(task_data), generator=self.generator)[:quota]
        parts = [{k: v[rows.to(v.device)].to(self.device) for k, v in task_data.items()}]
        if len(self.memory):
            parts.insert(0, self.memory.get(torch.cat(keep).to(self.device)))
        self.task_counts.append(rows.numel())
        stored = concat(*parts)
        self.memory = MemoryBuffer(self.buffer_size, self.generator)
        n = batch_size(stored)
        if n:
            self.memory.write(torch.arange(n), stored, torch.arange(n))

    def buffers(self) -> dict[str, Any]:
        return {"memory": self.memory}

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "task_counts": list(self.task_counts)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.task_counts = list(state["task_counts"])
