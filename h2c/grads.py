"""Per-sample gradients of a whole model, and flat-gradient helpers.

A flat gradient is one row of length P = the total number of elements of the model's
parameters that require grad, concatenated in ``model.named_parameters()`` order, each
parameter flattened row-major.

Two ways to the same rows:

* :func:`sample_grads` / :func:`per_sample_grads` (the fast path): **one** ordinary batched
  forward, then one backward to the outputs of the layers that hold parameters (autograd
  computes no weight gradient at all), then each layer's per-sample weight gradient from its
  input and its output gradient by one contraction or weight-gradient kernel (the layer rules
  below, as Opacus's ``GradSampleModule`` does). Because sample i's parameter gradient only depends on row i of
  each layer's input and output gradient, any per-row loss vector works, and a weighted sum of
  the rows is the batched gradient: one pass yields scores and training gradient alike.
  Requires that rows do not interact in the forward (GroupNorm, not BatchNorm) and that every
  module holding a trainable parameter has a rule: ``nn.Linear``, ``nn.Conv2d`` (groups 1,
  zero padding), ``nn.ConvTranspose2d`` (kernel = stride), ``nn.GroupNorm``, or a module of the
  model's own with a ``per_sample_grads(inputs, grad_output)`` method. Anything else is a
  :class:`UnsupportedLayerError` naming the module.
* :func:`per_sample_grads_reference` (the slow reference): ``vmap`` over ``grad`` of
  ``functional_call``, each sample a batch of one. Tests check that both agree in float64.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.func import functional_call, grad, vmap

from h2c.interface import Batch, LossFn

#: (module, its positional inputs, the gradient of the summed loss w.r.t. its output) ->
#: {name of one of the module's own parameters: per-sample gradient [N, *shape]}.
LayerRule = Callable[[nn.Module, tuple, Tensor], dict[str, Tensor]]


class PerSampleGrads(NamedTuple):
    grads: Tensor  #: [N, P] flat per-sample gradients of the per-sample loss
    losses: Tensor  #: [N] per-sample losses (detached)
    logits: Tensor  #: [N, ...] model outputs (detached), from the same forward pass


class UnsupportedLayerError(TypeError):
    """A module holds a trainable parameter but has no per-sample gradient rule."""


def trainable(model: nn.Module) -> dict[str, Tensor]:
    """The parameters that require grad, in ``named_parameters`` order."""
    return {name: p for name, p in model.named_parameters() if p.requires_grad}


# -- layer rules: per-sample weight gradients from (input, output gradient) ------------------------
def _linear(module: nn.Linear, inputs: tuple, g: Tensor) -> dict[str, Tensor]:
    x = inputs[0]
    n = x.shape[0]
    x3, g3 = x.reshape(n, -1, x.shape[-1]), g.reshape(n, -1, g.shape[-1])  # extra dims (agents) are summed
    out = {"weight": torch.bmm(g3.transpose(1, 2), x3)}
    if module.bias is not None:
        out["bias"] = g3.sum(1)
    return out


#: Output positions up to which a conv's per-sample weight gradient takes im2col + one batched product
#: rather than the grouped-convolution kernel (measured on the default model: its 6 x 3 level).
IM2COL_MAX_POSITIONS = 32


def conv2d_weight_grads(module: nn.Conv2d, x: Tensor, g: Tensor) -> dict[str, Tensor]:
    """Per-sample gradients of a Conv2d's weight (and bias) from its input ``x`` [N, C_in, H, W] and
    output gradient ``g`` [N, C_out, H', W']: on large maps the weight-gradient kernel of one grouped
    convolution with the samples as groups (input channels zero-padded to a multiple of 8, where the
    CPU kernels are fastest); on small maps im2col and one batched matrix product; a 1 x 1 conv is
    one batched matrix product. The result has ``x``'s channels (a caller that pads ``x`` slices)."""
    if module.groups != 1 or module.padding_mode != "zeros" or isinstance(module.padding, str):
        raise UnsupportedLayerError(f"Conv2d with groups={module.groups}, padding={module.padding!r}, "
                                    f"padding_mode={module.padding_mode!r}: no per-sample rule (groups 1, zero padding)")
    n, c_in = x.shape[:2]
    c_out = g.shape[1]
    out = {}
    positions = g.shape[2] * g.shape[3]
    if module.kernel_size == (1, 1) and module.stride == (1, 1) and module.padding == (0, 0):
        out["weight"] = torch.bmm(g.reshape(n, c_out, -1), x.reshape(n, c_in, -1).transpose(1, 2)).view(
            n, c_out, c_in, 1, 1)
    elif positions <= IM2COL_MAX_POSITIONS:  # small maps: im2col and one batched product are faster
        cols = F.unfold(x, module.kernel_size, dilation=module.dilation, padding=module.padding, stride=module.stride)
        out["weight"] = torch.bmm(g.reshape(n, c_out, -1), cols.transpose(1, 2)).view(n, c_out, c_in, *module.kernel_size)
    else:
        pad = -c_in % 8
        xp = F.pad(x, (0, 0, 0, 0, 0, pad)) if pad else x  # (the coordinate conv builds its input padded already)
        weight = module.weight.new_empty(1).expand(n * c_out, c_in + pad, *module.kernel_size)  # shape only
        _, w, _ = torch.ops.aten.convolution_backward(
            g.reshape(1, n * c_out, *g.shape[2:]), xp.reshape(1, n * (c_in + pad), *x.shape[2:]), weight, None,
            module.stride, module.padding, module.dilation, False, (0, 0), n, (False, True, False),
        )
        out["weight"] = w.view(n, c_out, c_in + pad, *module.kernel_size)[:, :, :c_in]
    if module.bias is not None:
        out["bias"] = g.reshape(n, c_out, -1).sum(2)
    return out


def _conv2d(module: nn.Conv2d, inputs: tuple, g: Tensor) -> dict[str, Tensor]:
    return conv2d_weight_grads(module, inputs[0], g)


def _conv_transpose2d(module: nn.ConvTranspose2d, inputs: tuple, g: Tensor) -> dict[str, Tensor]:
    kh, kw = module.kernel_size
    if (module.stride != (kh, kw) or module.padding != (0, 0) or module.output_padding != (0, 0)
            or module.dilation != (1, 1) or module.groups != 1):
        raise UnsupportedLayerError("ConvTranspose2d: per-sample rule only for kernel = stride, no padding, groups 1")
    x = inputs[0]
    n, c_in, h, w = x.shape
    c_out = g.shape[1]
    # out[n, 2h + a, 2w + b] = sum_i x[n, i, h, w] W[i, o, a, b]: each output cell sees one input cell
    g6 = g[:, :, : h * kh, : w * kw].reshape(n, c_out, h, kh, w, kw).permute(0, 1, 3, 5, 2, 4)
    prod = torch.bmm(g6.reshape(n, c_out * kh * kw, h * w), x.reshape(n, c_in, h * w).transpose(1, 2))
    out = {"weight": prod.view(n, c_out, kh, kw, c_in).permute(0, 4, 1, 2, 3)}
    if module.bias is not None:
        out["bias"] = g.sum((2, 3))
    return out


def _group_norm(module: nn.GroupNorm, inputs: tuple, g: Tensor) -> dict[str, Tensor]:
    x = inputs[0]
    dims = tuple(range(2, x.dim()))
    out = {}
    if module.weight is not None:
        out["weight"] = (F.group_norm(x, module.num_groups, eps=module.eps) * g).sum(dims)
    if module.bias is not None:
        out["bias"] = g.sum(dims)
    return out


RULES: dict[type, LayerRule] = {
    nn.Linear: _linear,
    nn.Conv2d: _conv2d,
    nn.ConvTranspose2d: _conv_transpose2d,
    nn.GroupNorm: _group_norm,
}


def _rule(module: nn.Module) -> LayerRule | None:
    own = getattr(module, "per_sample_grads", None)
    if callable(own):  # a module of the model's own (the predictor's coordinate conv and 1 x 1 head)
        return lambda m, inputs, g: own(inputs, g)
    for cls in type(module).__mro__:
        if cls in RULES:
            return RULES[cls]
    return None


# -- the fast path ---------------------------------------------------------------------------------
class WeightedGrads(NamedTuple):
    grads: Tensor | None  #: [K, P] per-sample gradients of the first K row losses (unweighted); None with gram
    gram: Tensor | None  #: [K, K] their Gram matrix (dot products), with ``gram=True``
    total: Tensor  #: [P] sum over all N rows of weight_i x gradient of row loss i
    losses: Tensor  #: [N] row losses (unweighted, detached)
    logits: Tensor  #: [N, ...] model outputs (detached), from the same forward pass


def _layers(model: nn.Module, params: dict[str, Tensor]) -> dict[int, tuple[str, LayerRule]]:
    """id(module) -> (its name prefix, its rule), for every module holding a trainable parameter."""
    wanted = {id(p) for p in params.values()}
    layers: dict[int, tuple[str, LayerRule]] = {}
    for prefix, module in model.named_modules():
        own = [name for name, p in module.named_parameters(recurse=False) if id(p) in wanted]
        if not own:
            continue
        rule = _rule(module)
        if rule is None:
            raise UnsupportedLayerError(
                f"per-sample gradients: module {prefix or '(root)'} ({type(module).__name__}) holds the trainable "
                f"parameter(s) {', '.join(own)} but has no rule; known: "
                f"{', '.join(t.__name__ for t in RULES)} or a per_sample_grads(inputs, grad_output) method"
            )
        layers[id(module)] = (f"{prefix}." if prefix else "", rule)
    return layers


def sample_grads(
    model: nn.Module,
    batch: Batch,
    row_loss: Callable[[Tensor], Tensor],
    weights: Tensor | None = None,
    per_sample: int | None = None,
    gram: bool = False,
) -> WeightedGrads:
    """Per-sample gradients of the first ``per_sample`` (default: all) row losses and the weighted
    total gradient of all rows, at the current parameters, from one forward and one backward.

    ``row_loss`` maps the logits [N, ...] to a loss per row [N] in which row i depends on row i of
    the logits only (the task loss, the distillation error). ``weights`` [N] (default: none, and
    ``total`` is zeros) weight the rows in ``total``. The backward runs on the weighted sum (a
    per-sample row of weight 0 with weight 1), autograd computes only the layers' output gradients,
    and each layer's rule gives its per-row weight gradients, from which come ``total`` and the
    per-sample rows. With ``gram=True`` the per-sample rows are never concatenated: only their Gram
    matrix is returned, summed layer by layer (all that cosine scores need). Builds no ``.grad``.
    """
    params = trainable(model)
    layers = _layers(model, params)
    records: list[tuple[nn.Module, tuple, Tensor]] = []

    def capture(module: nn.Module, args: tuple, output: Tensor) -> None:
        records.append((module, args, output))

    handles = [m.register_forward_hook(capture) for m in model.modules() if id(m) in layers]
    try:
        logits = model(batch)
    finally:
        for handle in handles:
            handle.remove()
    losses = row_loss(logits)
    n = losses.shape[0]
    k = n if per_sample is None else per_sample
    w = weights.to(losses.dtype) if weights is not None else torch.zeros(n, dtype=losses.dtype, device=losses.device)
    scale = w.clone()  # the backward weights
    scale[:k] = torch.where(w[:k] == 0, torch.ones_like(w[:k]), w[:k])
    nonzero = scale != 0
    inv = torch.where(nonzero, 1.0 / torch.where(nonzero, scale, torch.ones_like(scale)), torch.zeros_like(scale))
    coef = w * inv  # row i's share of total: 1, or 0 for a per-sample row of weight 0
    outputs = [out for _, _, out in records]
    grads = torch.autograd.grad((losses * scale).sum(), outputs, allow_unused=True) if outputs else ()
    per: dict[str, Tensor] = {}  # parameter name -> [N, numel]: gradient of scale_i x loss_i
    with torch.no_grad():
        for (module, args, out), g in zip(records, grads):
            prefix, rule = layers[id(module)]
            for name, value in rule(module, args, g if g is not None else torch.zeros_like(out)).items():
                key, value = prefix + name, value.reshape(n, -1)
                per[key] = per[key] + value if key in per else value
        rows = [per[name] if name in per else p.new_zeros(n, p.numel()) for name, p in params.items()]
        total = torch.cat([coef.to(r.dtype) @ r for r in rows]) if weights is not None else \
            losses.new_zeros(sum(p.numel() for p in params.values()))
        inv_k = inv[:k].to(losses.dtype)
        if gram:
            raw = sum(r[:k] @ r[:k].T for r in rows)
            return WeightedGrads(None, raw * inv_k[:, None] * inv_k[None, :], total, losses.detach(), logits.detach())
        flat = torch.cat([r[:k] for r in rows], dim=1)
        if bool((scale[:k] != 1).any()):
            flat = flat * inv_k[:, None]
    return WeightedGrads(flat, None, total, losses.detach(), logits.detach())


def per_sample_grads(model: nn.Module, loss_fn: LossFn, batch: Batch) -> PerSampleGrads:
    """Gradient of ``loss_fn(model(x_i), x_i)`` w.r.t. every trainable parameter, for each sample i
    (:func:`sample_grads` with the task loss)."""
    g = sample_grads(model, batch, lambda logits: loss_fn(logits, batch))
    return PerSampleGrads(g.grads, g.losses, g.logits)


def per_sample_grads_reference(model: nn.Module, loss_fn: LossFn, batch: Batch) -> PerSampleGrads:
    """The same rows as :func:`per_sample_grads` by ``vmap`` over ``grad`` (the slow reference).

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
