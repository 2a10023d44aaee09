"""Fixed-capacity sample memories.

:class:`MemoryBuffer` is the shared storage: preallocated tensors per batch key (allocated
on the first write, on the device of the data), a fill count, and uniform sampling of
distinct slots. :class:`ReservoirBuffer` (alias :data:`CompletionBuffer`) is the completion
buffer M_cp of the paper (Algorithm 2, reservoir sampling): after n samples have streamed
past, each is held with probability capacity / n. :class:`SeparationBuffer` is the
separation buffer M_sp (Algorithm 1, GSS-greedy selection on gradient diversity).

All random draws use the buffer's ``generator`` (a CPU ``torch.Generator``); slot indices
and scores live on the CPU, the stored tensors on the device of the data.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

import torch.nn.functional as F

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
        """Rows ``slots`` (any device) of every stored key, on the storage device."""
        slots = slots.to(self._device())
        return {k: v[slots] for k, v in self.data.items()}

    def random_slots(self, n: int) -> Tensor:
        """``min(n, size)`` distinct filled slots, uniformly at random."""
        n = min(n, self.size)
        return torch.randperm(self.size, generator=self.generator)[:n]

    def sample(self, n: int) -> Batch:
        return self.get(self.random_slots(n))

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


#: The paper's completion buffer M_cp is plain reservoir sampling.
CompletionBuffer = ReservoirBuffer


#: Algorithm 1's score of a sample with nothing to compare it with (an empty buffer), as GSS-greedy.
FIRST_SCORE = 0.1


def separation_scores(new_grads: Tensor, memory_grads: Tensor) -> Tensor:
    """Algorithm 1 score q_j = 1 + max_b cos(g_j, G_b), in [0, 2], shape [N].

    ``new_grads`` [N, P] are the new samples' gradients, ``memory_grads`` [B, P] those of B
    memory samples, both of the same loss. A zero gradient has cosine 0 with everything. With
    no memory sample to compare against (B = 0) the score is :data:`FIRST_SCORE`.
    """
    if memory_grads.shape[0] == 0:
        return torch.full((new_grads.shape[0],), FIRST_SCORE, dtype=new_grads.dtype, device=new_grads.device)
    cos = F.normalize(new_grads, dim=1) @ F.normalize(memory_grads, dim=1).T  # [N, B]
    return (1.0 + cos.max(dim=1).values).clamp(0.0, 2.0)


def separation_scores_from_gram(gram: Tensor, n_new: int) -> Tensor:
    """:func:`separation_scores` from the Gram matrix ``gram`` [N + B, N + B] of the N new samples'
    gradients followed by the B memory samples' (dot products only: the gradients themselves are not
    needed). Same conventions: a zero gradient has cosine 0 with everything; B = 0 gives FIRST_SCORE."""
    b = gram.shape[0] - n_new
    if b == 0:
        return torch.full((n_new,), FIRST_SCORE, dtype=gram.dtype, device=gram.device)
    norms = gram.diagonal().clamp(min=0.0).sqrt().clamp(min=1e-12)  # F.normalize's eps
    cos = gram[:n_new, n_new:] / (norms[:n_new, None] * norms[None, n_new:])
    return (1.0 + cos.max(dim=1).values).clamp(0.0, 2.0)


class SeparationBuffer(MemoryBuffer):
    """Separation buffer M_sp (paper Algorithm 1, GSS-greedy), given each new sample's score.

    Each stored item keeps the score q it was admitted with (``scores``, CPU float32
    [capacity]); scores are not refreshed when an item is later compared against (as in the
    paper's Algorithm 1; GSS's optional refresh is not done). The caller computes the scores
    of the new samples with :func:`separation_scores` against the gradients of
    ``compare`` distinct random memory samples (:meth:`draw`); the buffer only takes
    the admission decisions, so it works with any loss or gradient (H2C, GSS).
    """

    def __init__(self, capacity: int, generator: torch.Generator, compare: int = 8) -> None:
        super().__init__(capacity, generator)
        if compare <= 0:
            raise ValueError(f"compare must be positive, got {compare}")
        self.compare = compare
        self.scores = torch.zeros(capacity, dtype=torch.float32)

    def draw(self, replay_batch: int) -> tuple[Tensor, int, int]:
        """``max(compare, replay_batch)`` distinct filled slots (fewer while the buffer holds fewer),
        uniformly at random, with how many of them to replay and to compare against: the first
        ``min(n, replay_batch)`` are replayed, the first ``min(n, compare)`` are the B of Algorithm 1."""
        slots = self.random_slots(max(self.compare, replay_batch))
        n = slots.numel()
        return slots, min(n, replay_batch), min(n, self.compare)

    def add(self, batch: Batch, scores: Tensor) -> Tensor:
        """Offer the batch's samples in order; ``scores`` [N] are their q_j.

        While not full a sample is stored in the next free slot. When full, a sample with
        q_j < 1 picks a candidate slot i with probability q_i / sum(q) and replaces it with
        probability q_i / (q_i + q_j); the slot's score becomes q_j. Decisions are sequential
        within the batch (a later sample sees the scores left by earlier ones). Returns the
        slot each sample was written to, -1 where not admitted, shape [N] (CPU int64).
        """
        n = batch_size(batch)
        q = scores.detach().to("cpu", torch.float32)
        written = torch.full((n,), -1, dtype=torch.long)
        filled = self.size
        for j in range(n):
            if filled < self.capacity:
                slot = filled
                filled += 1
            elif q[j] < 1.0:
                total = self.scores.sum()
                if total <= 0:  # every item maximally diverse (q_i = 0): never replaced
                    continue
                slot = int(torch.multinomial(self.scores, 1, generator=self.generator))
                q_i = self.scores[slot]
                if torch.rand((), generator=self.generator) >= q_i / (q_i + q[j]):
                    continue
            else:
                continue
            self.scores[slot] = q[j]
            written[j] = slot
        # A later sample of the batch may replace an earlier one's slot: last writer wins.
        last = {int(s): r for r, s in enumerate(written.tolist()) if s >= 0}
        slots = torch.tensor(list(last), dtype=torch.long)
        self.write(slots, batch, torch.tensor(list(last.values()), dtype=torch.long))
        self.seen += n
        return written

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "scores": self.scores[: self.size].clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.scores = torch.zeros(self.capacity, dtype=torch.float32)
        self.scores[: self.size] = state["scores"]
