"""Fixed-capacity sample memories.

:class:`MemoryBuffer` is the shared storage: preallocated tensors per batch key (allocated
on the first write, on the device of the data), a fill count, and uniform sampling of
distinct slots. :class:`ReservoirBuffer` is the completion buffer M_cp of the paper
(Algorithm 2, reservoir sampling): after n samples have streamed past, each is held with
probability capacity / n.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from h2c.interface import Batch, batch_size


class MemoryBuffer:
    def __init__(self, capacity: int, generator: torch.Generator) -> None:
        if capacity <= 0:
            raise ValueError(f"buffer capacity must be positive, got {capacity}")
        self.capacity = capacity
        self.generator = generator
        self.data: dict[str, Tensor] = {}
        self.size = 0  # filled slots: 0..size-1
        self.seen = 0  # samples offered so far

    def __len__(self) -> int:
        return self.size

    def is_full(self) -> bool:
        return self.size == self.capacity

    def write(self, slots: Tensor, batch: Batch, rows: Tensor) -> None:
        """Store ``batch[rows]`` into ``slots`` (distinct slots, at most one past ``size``)."""
        if slots.numel() == 0:
            return
        if not self.data:
            self.data = {
                k: torch.zeros((self.capacity, *v.shape[1:]), dtype=v.dtype, device=v.device)
                for k, v in batch.items()
            }
        slots = slots.to(next(iter(self.data.values())).device)
        for k, store in self.data.items():
            store[slots] = batch[k][rows.to(batch[k].device)].to(store.dtype)
        self.size = max(self.size, int(slots.max()) + 1)

    def get(self, slots: Tensor) -> Batch:
        return {k: v[slots] for k, v in self.data.items()}

    def random_slots(self, n: int) -> Tensor:
        """``min(n, size)`` distinct filled slots, uniformly at random."""
        n = min(n, self.size)
        return torch.randperm(self.size, generator=self.generator)[:n]

    def sample(self, n: int) -> Batch:
        return self.get(self.random_slots(n).to(self._device()))

    def _device(self) -> torch.device:
        return next(iter(self.data.values())).device if self.data else torch.device("cpu")

    def state_dict(self) -> dict[str, Any]:
        return {"size": self.size, "seen": self.seen, "data": {k: v[: self.size].clone() for k, v in self.data.items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.size, self.seen = state["size"], state["seen"]
        self.data = {}
        if state["data"]:
            rows = torch.arange(self.size)
            self.write(rows, state["data"], rows)


class ReservoirBuffer(MemoryBuffer):
    """Reservoir sampling (Vitter's Algorithm R), one decision per incoming sample."""

    def add(self, batch: Batch) -> None:
        n = batch_size(batch)
        index = self.seen + torch.arange(n)  # 0-based stream position of each sample
        draw = (torch.rand(n, generator=self.generator) * (index + 1)).long()  # uniform in [0, index]
        slot = torch.where(index < self.capacity, index, draw)
        keep = slot < self.capacity
        rows, slot = torch.nonzero(keep).squeeze(1), slot[keep]
        # Within one batch a later sample overwrites an earlier one drawn to the same slot.
        last = {int(s): int(r) for s, r in zip(slot, rows)}
        slots = torch.tensor(list(last), dtype=torch.long)
        rows = torch.tensor(list(last.values()), dtype=torch.long)
        self.write(slots, batch, rows)
        self.seen += n
