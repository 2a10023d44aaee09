"""Per-sample gradients of a whole model with ``torch.func``, and flat-gradient helpers.

A flat gradient is one row of length P = the total number of elements of the model's
parameters that require grad, concatenated in ``model.named_parameters()`` order, each
parameter flattened row-major. :func:`per_sample_grads` returns one such row per sample,
computed by ``vmap`` over ``grad`` of ``functional_call`` (no Python loop over samples).
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn
from torch.func import functional_call, grad, vmap

from h2c.interface import Batch, LossFn


class PerSampleGrads(NamedTuple):
    grads: Tensor  #: [N, P] flat per-sample gradients of the per-sample loss
    losses: Tensor  #: [N] per-sample losses (detached)
    logits: Tensor  #: [N, ...] model outputs (detached), from the same forward pass


def trainable(model: nn.Module) -> dict[str, Tensor]:
    """The parameters that require grad, in ``named_parameters`` order."""
    return {name: p for name, p in model.named_parameters() if p.requires_grad}


def per_sample_grads(model: nn.Module, loss_fn: LossFn, batch: Batch) -> PerSampleGrads:
    """Gradient of ``loss_fn(model(x_i), x_i)`` w.r.t. every trainable parameter, for each sample i.

    Each sample is fed to the model as a batch of one (leading dimension 1), so the model and
    ``loss_fn`` see the same shapes as in ordinary batched use. Parameters and buffers are
    detached: the call builds no graph on the model. Dropout-like randomness is drawn
    independently per sample (``randomness="different"``).
    """
    params = {k: v.detach() for k, v in trainable(model).items()}
    frozen = {k: v.detach() for k, v in model.named_parameters() if not v.requires_grad}
    buffers = {k: v.detach() for k, v in model.named_buffers()}

    def sample_loss(p: dict[str, Tensor], sample: Batch) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        one = {k: v.unsqueeze(0) for k, v in sample.items()}
        logits = functional_call(model, ({**p, **frozen}, buffers), (one,))
        loss = loss_fn(logits, one).sum()
        return loss, (loss.detach(), logits.squeeze(0).detach())

    g, (losses, logits) = vmap(grad(sample_loss, has_aux=True), in_dims=(None, 0), randomness="different")(
        params, batch
    )
    n = losses.shape[0]
    flat = torch.cat([g[name].reshape(n, -1) for name in params], dim=1)
    return PerSampleGrads(flat, losses, logits)


def flat_grad(model: nn.Module) -> Tensor:
    """The model's current ``.grad`` as one flat vector [P] (zeros where ``.grad`` is None)."""
    return torch.cat(
        [(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in trainable(model).values()]
    )


def write_grad(model: nn.Module, flat: Tensor, accumulate: bool = False) -> None:
    """Set (or, with ``accumulate``, add to) each trainable parameter's ``.grad`` from the flat vector ``flat`` [P]."""
    params = list(trainable(model).values())
    total = sum(p.numel() for p in params)
    if total != flat.numel():
        raise ValueError(f"flat gradient has {flat.numel()} elements, the model has {total} trainable")
    offset = 0
    for p in params:
        part = flat[offset : offset + p.numel()].view_as(p)
        p.grad = p.grad + part if accumulate and p.grad is not None else part
        offset += p.numel()
