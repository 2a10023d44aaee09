"""The H2C learner: separation buffer M_sp + completion buffer M_cp, task-free replay.

One step on a new batch S (N samples)::

    L = mean_S L_s + alpha * mean_{R_sp} L_replay + beta * mean_{R_cp} L_replay

with R_sp, R_cp ``replay_batch`` distinct random samples of M_sp and M_cp, L_s the task
loss and L_replay = task loss + distillation to the stored logits (:mod:`h2c.loss`). After
the step the new samples are offered to both buffers, stored with ``logits_init`` = the
model's logits on them from this step's forward pass (before the update, as DER stores
them). The separation scores q_j compare each new sample's task-loss gradient with the
task-loss gradients of the first ``compare`` samples of the M_sp draw (so R_sp doubles as
the B comparison samples; B = min(compare, |M_sp|)), one loss l for both as in the paper's
Algorithm 1 (and GSS); all gradients are taken at the parameters before the update. With
nothing to compare against (an empty M_sp) a sample's score is Algorithm 1's 0.1.

Fused path (default): one forward and one backward over [S ; R_sp ; R_cp ; R_sp(replayed)]
(:func:`h2c.grads.sample_grads`), with a loss per row: the task loss on S and on the R_sp draw
(their per-sample gradients give the scores), the weighted completion replay
(beta / |R_cp|: task loss + distillation) on R_cp, and the weighted distillation term
(alpha / |R_sp replayed|) on a second copy of the replayed R_sp rows (their task-loss
gradients must stay apart for the scores). The training gradient is the weighted sum of the
rows. The plain path (``fused=False``, and the completion-only ablation, which scores nothing)
does an ordinary backward of L plus, when there is a separation buffer, the slow reference
per-sample gradients (``vmap``) for the scores; both paths give the same result up to float
rounding (tested in float64).

Departures of the public reference code, where this follows the paper: the separation
score compares against B = ``compare`` memory samples (the code: one); memory labels are
stored as floats (the code: metre labels as integers); beta weights the completion term
(the code never reads it); no 1.5 m shift of the first endpoint (a decoding matter, not
done anywhere here).
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from h2c.buffers import (
    MemoryBuffer,
    ReservoirBuffer,
    SeparationBuffer,
    separation_scores,
    separation_scores_from_gram,
)
from h2c.grads import per_sample_grads_reference, sample_grads, write_grad
from h2c.interface import Batch, Learner, LossFn, batch_size, concat, select
from h2c.loss import LOGITS_INIT, distillation_error, replay_loss


class H2C(Learner):
    """H2C (paper): total memory ``buffer_size`` split equally, |M_sp| = |M_cp| = buffer_size // 2.

    Ablations: with ``use_separation=False`` (or ``use_completion=False``) the remaining
    buffer gets the whole ``buffer_size`` and its loss term alone is kept.
    """

    def __init__(
        self,
        model: nn.Module,
        loss_fn: LossFn,
        *,
        lr: float,
        generator: torch.Generator,
        buffer_size: int,
        alpha: float = 1.0,
        beta: float = 1.0,
        compare: int = 8,
        replay_batch: int = 8,
        use_separation: bool = True,
        use_completion: bool = True,
        fused: bool = True,
    ) -> None:
        super().__init__(model, loss_fn, lr=lr, generator=generator)
        if not (use_separation or use_completion):
            raise ValueError("H2C needs at least one of the separation and completion buffers")
        if replay_batch <= 0:
            raise ValueError(f"replay_batch must be positive, got {replay_batch}")
        capacity = buffer_size // 2 if use_separation and use_completion else buffer_size
        self.separation = SeparationBuffer(capacity, generator, compare) if use_separation else None
        self.completion = ReservoirBuffer(capacity, generator) if use_completion else None
        self.alpha, self.beta = alpha, beta
        self.replay_batch = replay_batch
        self.fused = fused
        self.replay_loss = replay_loss(loss_fn)

    def observe(self, batch: Batch) -> float:
        """One step on ``batch`` plus replay, then insertion into the buffers; returns L (float)."""
        sp, n_sp_train, n_compare = self._draw_separation()
        cp = self.completion.sample(self.replay_batch) if self.completion is not None else {}
        step = self._fused_step if self.fused and self.separation is not None else self._plain_step
        loss, logits, q = step(batch, sp, n_sp_train, n_compare, cp)
        new = {**batch, LOGITS_INIT: logits}
        if self.separation is not None:
            self.separation.add(new, q)
        if self.completion is not None:
            self.completion.add(new)
        return loss

    def _draw_separation(self) -> tuple[Batch, int, int]:
        """Distinct random M_sp samples: the first ``n_train`` are replayed, the first ``n_compare`` scored against."""
        if self.separation is None:
            return {}, 0, 0
        slots, n_train, n_compare = self.separation.draw(self.replay_batch)
        return self.separation.get(slots), n_train, n_compare

    def _fused_step(
        self, batch: Batch, sp: Batch, n_sp_train: int, n_compare: int, cp: Batch
    ) -> tuple[float, Tensor, Tensor]:
        n, n_sp, n_cp = batch_size(batch), (batch_size(sp) if sp else 0), (batch_size(cp) if cp else 0)
        keys = list(batch)
        sp_train = select(sp, slice(0, n_sp_train)) if n_sp_train else {}
        parts = [b for b in (batch, sp, cp, sp_train) if b]
        rows = concat(*parts, keys=keys) if len(parts) > 1 else batch
        head, cp_end = n + n_sp, n + n_sp + n_cp

        def row_loss(logits: Tensor) -> Tensor:
            losses = [self.loss_fn(logits[:head], select(rows, slice(0, head)))]  # the task loss
            if n_cp:
                losses.append(self.replay_loss(logits[head:cp_end], cp))
            if n_sp_train:
                losses.append(distillation_error(logits[cp_end:], sp_train[LOGITS_INIT]))
            return torch.cat(losses)

        w = torch.zeros(cp_end + n_sp_train, dtype=torch.float64, device=self.device)  # cast to the loss dtype later
        w[:n] = 1.0 / n
        if n_sp_train:  # the rest of the draw is compare-only: weight 0
            w[n : n + n_sp_train] = w[cp_end:] = self.alpha / n_sp_train
        if n_cp:
            w[head:cp_end] = self.beta / n_cp
        g = sample_grads(self.model, rows, row_loss, weights=w, per_sample=n + n_compare, gram=True)
        self.optimizer.zero_grad(set_to_none=True)
        write_grad(self.model, g.total)
        self.optimizer.step()
        q = separation_scores_from_gram(g.gram, n)
        return float(w.to(g.losses.dtype) @ g.losses), g.logits[:n], q

    def _plain_step(
        self, batch: Batch, sp: Batch, n_sp_train: int, n_compare: int, cp: Batch
    ) -> tuple[float, Tensor, Tensor]:
        logits = self.model(batch)
        loss = self.loss_fn(logits, batch).mean()
        if sp:
            replay = select(sp, slice(0, n_sp_train))
            loss = loss + self.alpha * self.replay_loss(self.model(replay), replay).mean()
        if cp:
            loss = loss + self.beta * self.replay_loss(self.model(cp), cp).mean()
        q = torch.ones(batch_size(batch))  # unused: no separation buffer to offer it to
        if self.separation is not None:
            new_grads = per_sample_grads_reference(self.model, self.loss_fn, batch).grads
            memory_grads = (
                per_sample_grads_reference(self.model, self.loss_fn, select(sp, slice(0, n_compare))).grads
                if n_compare
                else new_grads[:0]
            )
            q = separation_scores(new_grads, memory_grads)
        return self._sgd_step(loss), logits.detach(), q

    def buffers(self) -> dict[str, MemoryBuffer]:
        """M_sp then M_cp (those in use); :meth:`memory_sample_ids` lists their samples in this order."""
        named: dict[str, MemoryBuffer | None] = {"separation": self.separation, "completion": self.completion}
        return {name: buf for name, buf in named.items() if buf is not None}
