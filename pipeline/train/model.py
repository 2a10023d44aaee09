"""The heatmap predictor (UQnet spirit), its focal loss and endpoint decoding.

Frames and grids (internal contract):

* Inputs are in the target frame at t_c: +y longitudinal (along the target's heading), +x lateral to
  the right, metres. ``batch['raster']`` is uint8 ``[N, C, H, W]`` over lateral [-23, 23] m x
  longitudinal [-12, 75] m at the raster resolution ``res`` (H = round(87/res) rows along y, row 0
  behind the target; W = round(46/res) columns along x). ``batch['agents']`` is float32
  ``[N, A, T=10, F=9]`` (x, y, vx, vy, cos h, sin h, length, width, is_vehicle; slot 0 = target) with
  ``batch['agents_valid']`` bool ``[N, A, T]``.
* Output: logits ``[N, 174, 92]`` on the 0.5 m heatmap grid over the same extent; row i has centre
  y = -12 + (i + 0.5) * 0.5 m, column j has centre x = -23 + (j + 0.5) * 0.5 m.

Architecture: a small U-Net on the raster (plus two coordinate channels) at the raster resolution (stride-2 convs
down, 2 x 2 transposed convs up, additive skips),
conditioned by FiLM on an agent context (per-agent MLP over the masked, flattened history; masked max
and mean pooling over the neighbours; the target's own embedding kept apart) at every decoder level, and
read out by 1 x 1 convolutions (which also see the coordinates) as four sub-pixel logits per raster cell,
rearranged (pixel shuffle) into a grid twice as fine: exactly 174 x 92 at the default 1 m raster; other
resolutions are bilinearly resized to 174 x 92 (:func:`bilinear_matrix`).

Per-sample gradients: every parametrised module has a rule of ``h2c.grads`` (the fast path: one batched
forward and backward; ``_CoordConv`` and ``_Pointwise`` bring their own), and the module is also
``torch.func``-compatible for the reference path (``vmap(grad(functional_call(model, params, (batch_of_one,))))``):
GroupNorm instead of BatchNorm (rows never interact), masks by multiplication, no in-place operations on
inputs, no data-dependent Python control flow, no ``.item()``, and every grid is built on the input's
device. :meth:`HeatmapPredictor.forward` expects a leading sample dimension: under ``vmap`` give it a batch
of one (``v.unsqueeze(0)`` per key).
"""
from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from h2c.grads import conv2d_weight_grads
from h2c.interface import Batch
from pydantic import model_validator

from pipeline.params import Number, ParamsError, Section, parse

# -- heatmap grid (metres, target frame) ------------------------------------------------------------
X_MIN, X_MAX = -23.0, 23.0  #: lateral extent (m)
Y_MIN, Y_MAX = -12.0, 75.0  #: longitudinal extent (m)
HEATMAP_RES = 0.5  #: heatmap cell size (m)
HEATMAP_H = round((Y_MAX - Y_MIN) / HEATMAP_RES)  #: 174 rows along y
HEATMAP_W = round((X_MAX - X_MIN) / HEATMAP_RES)  #: 92 columns along x

# -- predictor constants ---------------------------------------------------------------------------
# The focal-loss constants are CornerNet's (Law & Deng, 2018): the paper gives none, and the public
# code uses a different focal loss (alpha = 0.25, gamma = 2).
FOCAL_ALPHA = 2.0  #: CornerNet focal exponent on the prediction (not from the paper)
FOCAL_BETA = 4.0  #: CornerNet penalty-reduction exponent on (1 - Gaussian) (not from the paper)
HEATMAP_SIGMA = 0.6  #: std of the ground-truth Gaussian (m)
N_ENDPOINTS = 6  #: endpoints drawn from the heatmap (W in the paper)
NMS_WINDOW = 7  #: side of the square suppressed around each endpoint (cells)

#: Prior probability of a cell at initialisation (CornerNet-style bias init of the output layer).
_PRIOR_PROB = 0.01
#: Per-feature scale applied to the agent features before the MLP: x, y /20 m; vx, vy /10 m/s;
#: cos, sin unscaled; length, width /5 m; is_vehicle unscaled.
_AGENT_FEATURE_SCALE = (1 / 20, 1 / 20, 1 / 10, 1 / 10, 1.0, 1.0, 1 / 5, 1 / 5, 1.0)


def resolve_device(name: str) -> torch.device:
    """``"auto"`` -> CUDA when available, else CPU; any other name is passed to ``torch.device``."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


#: Largest values of the ``model:`` keys (a typo such as channels: 100000 would allocate hundreds of GB).
MODEL_LIMITS: dict[str, int] = {"channels": 256, "depth": 6, "agent_hidden": 1024, "groups": 256}


class ModelConfig(Section):
    """Width/depth of the predictor (params.yaml ``model:``).

    channels: width of the conv encoder at the raster resolution, doubled at each coarser level.
    depth: number of stride-2 levels of the U-Net.
    agent_hidden: width of the agent encoder and of the agent context.
    groups: GroupNorm groups (must divide ``channels``).
    The device is a run setting (``train.device``), not a model one.
    """

    channels: Number(integer=True, low=1, high=MODEL_LIMITS["channels"]) = 8
    depth: Number(integer=True, low=1, high=MODEL_LIMITS["depth"]) = 3
    agent_hidden: Number(integer=True, low=1, high=MODEL_LIMITS["agent_hidden"]) = 64
    groups: Number(integer=True, low=1, high=MODEL_LIMITS["groups"]) = 4

    @model_validator(mode="after")
    def _groups_divide_channels(self) -> ModelConfig:
        if self.channels % self.groups:
            raise ValueError(f"groups ({self.groups}) must divide channels ({self.channels})")
        return self

    def check_raster(self, height: int, width: int, source: str = "params.yaml") -> None:
        """Each of the ``depth`` stride-2 levels needs at least one pixel of a ``height`` x ``width`` raster."""
        if min(height, width) < 2**self.depth:
            raise ParamsError(
                f"{source}: model.depth {self.depth} halves the {height} x {width} raster (preprocess."
                f"raster_resolution) below one pixel; expected depth <= {max(1, min(height, width).bit_length() - 1)}"
            )

    @classmethod
    def from_params(cls, params: dict[str, Any], source: str = "params.yaml") -> ModelConfig:
        """Config from the whole params dict (its ``model`` section); a bad key is an error naming ``source``."""
        return parse(cls, params, "model", source)

    def as_dict(self) -> dict[str, Any]:
        return self.model_dump()


def count_parameters(model: nn.Module) -> int:
    """Number of trainable scalars of ``model``."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def _coord_channels(n: int, height: int, width: int, like: Tensor) -> Tensor:
    """``[n, 2, height, width]`` normalised coordinates in [-1, 1] (x lateral, y longitudinal), on ``like``'s device."""
    ys = torch.linspace(-1.0, 1.0, height, device=like.device, dtype=like.dtype)
    xs = torch.linspace(-1.0, 1.0, width, device=like.device, dtype=like.dtype)
    grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=0)  # [2, height, width]
    return grid.unsqueeze(0).expand(n, 2, height, width)


class _CoordConv(nn.Conv2d):
    """A conv over ``cat([x, coords])`` computed as two convs: ``coords`` (the coordinate channels, one
    sample-independent grid ``[1, 2, H, W]``) is convolved once and broadcast over the batch, the same as
    concatenating it to every sample and cheaper. The weight is the one ``[out, C + 2, k, k]`` parameter."""

    def forward(self, x: Tensor, coords: Tensor) -> Tensor:  # type: ignore[override]
        c_in = x.shape[1]
        return self._conv_forward(x, self.weight[:, :c_in], None) + self._conv_forward(coords, self.weight[:, c_in:], self.bias)

    def per_sample_grads(self, inputs: tuple, grad_output: Tensor) -> dict[str, Tensor]:
        """``h2c.grads`` rule: the plain conv rule on the concatenated input."""
        x, coords = inputs
        n, c_x = x.shape[:2]
        c_in = c_x + coords.shape[1]
        full = x.new_zeros(n, c_in + (-c_in % 8), *x.shape[2:])  # padded to a multiple of 8 channels at once
        full[:, :c_x] = x
        full[:, c_x:c_in] = coords
        grads = conv2d_weight_grads(self, full, grad_output)
        grads["weight"] = grads["weight"][:, :, :c_in]
        return grads


class _Pointwise(nn.Conv2d):
    """A 1 x 1 conv as a channel contraction (much faster than 1 x 1 conv kernels on CPU); an optional
    sample-independent ``extra`` input ``[1, C_extra, H, W]`` (the coordinates) takes the weight's last
    columns and is contracted once, then broadcast."""

    def forward(self, x: Tensor, extra: Tensor | None = None) -> Tensor:  # type: ignore[override]
        w = self.weight[:, :, 0, 0]
        c = x.shape[1]
        bias = self.bias[:, None, None]
        rest = bias if extra is None else torch.einsum("oc,nchw->nohw", w[:, c:], extra) + bias
        return torch.einsum("oc,nchw->nohw", w[:, :c], x) + rest

    def per_sample_grads(self, inputs: tuple, grad_output: Tensor) -> dict[str, Tensor]:
        """``h2c.grads`` rule: weight [N, out, in, 1, 1] and bias [N, out] per sample."""
        x, extra = inputs[0], (inputs[1] if len(inputs) > 1 else None)
        full = x if extra is None else torch.cat([x, extra.expand(x.shape[0], *extra.shape[1:])], dim=1)
        weight = torch.einsum("nohw,nchw->noc", grad_output, full)
        return {"weight": weight[..., None, None], "bias": grad_output.sum((2, 3))}


class _ConvBlock(nn.Sequential):
    """3 x 3 conv -> GroupNorm -> ReLU."""

    def __init__(self, c_in: int, c_out: int, groups: int, stride: int = 1, conv: type[nn.Conv2d] = nn.Conv2d) -> None:
        super().__init__(
            conv(c_in, c_out, 3, stride=stride, padding=1, bias=False),
            nn.GroupNorm(groups, c_out),
            nn.ReLU(),
        )


class _Film(nn.Module):
    """Feature-wise affine modulation of a feature map by a context vector: f * (1 + gamma) + beta."""

    def __init__(self, context: int, channels: int) -> None:
        super().__init__()
        self.proj = nn.Linear(context, 2 * channels)
        nn.init.zeros_(self.proj.bias)

    def forward(self, feat: Tensor, ctx: Tensor) -> Tensor:
        gamma, beta = self.proj(ctx)[:, :, None, None].chunk(2, dim=1)
        return feat * (1.0 + gamma) + beta


class AgentEncoder(nn.Module):
    """Agent histories ``[N, A, T, F]`` + validity ``[N, A, T]`` -> context ``[N, hidden]``.

    Each agent's history (features scaled by ``_AGENT_FEATURE_SCALE``, zeroed where invalid, plus the
    validity flag) is flattened over time and embedded by a two-layer MLP. The target (slot 0) keeps its
    own embedding; neighbours (slots 1..A-1) that are valid at any frame are pooled by masked max and
    masked mean (zeros when there is none). The three are fused by a linear layer.
    """

    def __init__(self, history: int, n_features: int, hidden: int) -> None:
        super().__init__()
        if n_features != len(_AGENT_FEATURE_SCALE):
            raise ValueError(f"agent features: expected {len(_AGENT_FEATURE_SCALE)}, got {n_features}")
        self.register_buffer("scale", torch.tensor(_AGENT_FEATURE_SCALE), persistent=False)
        self.embed = nn.Sequential(
            nn.Linear(history * (n_features + 1), hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
        )
        self.fuse = nn.Sequential(nn.Linear(3 * hidden, hidden), nn.ReLU())

    def forward(self, agents: Tensor, valid: Tensor) -> Tensor:
        n, a = agents.shape[:2]
        step_valid = valid.to(agents.dtype).unsqueeze(-1)  # [N, A, T, 1]
        feats = torch.cat([agents * self.scale * step_valid, step_valid], dim=-1)
        emb = self.embed(feats.reshape(n, a, -1))  # [N, A, hidden], >= 0 (ReLU)
        present = step_valid.amax(dim=(2, 3)).unsqueeze(-1)  # [N, A, 1]: valid at any frame
        target = emb[:, 0] * present[:, 0]
        nb, nb_mask = emb[:, 1:] * present[:, 1:], present[:, 1:]
        nb_max = nb.amax(dim=1) if a > 1 else torch.zeros_like(target)
        nb_mean = nb.sum(dim=1) / nb_mask.sum(dim=1).clamp(min=1.0)
        return self.fuse(torch.cat([target, nb_max, nb_mean], dim=-1))


class HeatmapPredictor(nn.Module):
    """Raster + agent histories -> endpoint logits ``[N, 174, 92]`` (see the module docstring).

    ``in_channels`` is the raster's channel count C (``pipeline.data.raster.N_CHANNELS``); ``history`` (T) and
    ``n_agent_features`` (F) are the agent tensor's last two dimensions. Any raster resolution works: at
    1 m the sub-pixel read-out is exactly 174 x 92; otherwise it is bilinearly resized to that grid.
    """

    def __init__(self, cfg: ModelConfig, in_channels: int, history: int = 10, n_agent_features: int = 9) -> None:
        super().__init__()
        self.cfg = cfg
        c, g, h = cfg.channels, cfg.groups, cfg.agent_hidden
        widths = [c * 2**i for i in range(cfg.depth + 1)]  # level 0 (raster res) .. depth (coarsest)
        self.agents = AgentEncoder(history, n_agent_features, h)
        self.stem = _ConvBlock(in_channels + 2, c, g, conv=_CoordConv)
        self.down = nn.ModuleList(
            nn.Sequential(_ConvBlock(widths[i], widths[i + 1], g, stride=2), _ConvBlock(widths[i + 1], widths[i + 1], g))
            for i in range(cfg.depth)
        )
        self.film_bottleneck = _Film(h, widths[-1])
        self.up = nn.ModuleList(nn.ConvTranspose2d(widths[i + 1], widths[i], 2, stride=2) for i in range(cfg.depth))
        self.up_conv = nn.ModuleList(_ConvBlock(widths[i], widths[i], g) for i in range(cfg.depth))
        self.up_film = nn.ModuleList(_Film(h, widths[i]) for i in range(cfg.depth))
        # Sub-pixel read-out: 4 logits per raster cell, rearranged into the 2x finer grid.
        self.head = nn.Sequential(_Pointwise(c + 2, c, 1), nn.ReLU(), _Pointwise(c, 4, 1), nn.PixelShuffle(2))
        nn.init.constant_(self.head[-2].bias, -math.log((1 - _PRIOR_PROB) / _PRIOR_PROB))

    def forward(self, batch: Batch) -> Tensor:
        """Logits ``[N, 174, 92]`` (float32) from ``raster``, ``agents`` and ``agents_valid``."""
        raster = batch["raster"]
        n, c_in, height, width = raster.shape
        ctx = self.agents(batch["agents"], batch["agents_valid"])
        x = raster.to(ctx.dtype) / 255.0
        coords = _coord_channels(1, height, width, x)  # [1, 2, H, W], sample-independent
        # The coordinate channels enter linearly (stem conv, first head layer): their contribution is
        # computed once from the unbatched grid and broadcast (_CoordConv, _Pointwise).
        stem_conv, stem_norm, stem_act = self.stem
        x = stem_act(stem_norm(stem_conv(x, coords)))
        skips = [x]
        for down in self.down:
            x = down(x)
            skips.append(x)
        x = self.film_bottleneck(x, ctx)
        for i in reversed(range(self.cfg.depth)):
            skip = skips[i]
            x = self.up[i](x)[..., : skip.shape[-2], : skip.shape[-1]]  # 2x up, cropped to the odd size
            x = self.up_film[i](self.up_conv[i](x + skip), ctx)
        h0, _, h2, _ = self.head
        sub = h2(F.relu(h0(x, coords)))
        # pixel shuffle (x2) by reshape/permute: sub-pixel (a, b) of cell (i, j) -> row 2i + a, column 2j + b
        logits = sub.reshape(n, 2, 2, height, width).permute(0, 3, 1, 4, 2).reshape(n, 2 * height, 2 * width)
        if logits.shape[-2:] != (HEATMAP_H, HEATMAP_W):  # raster resolution other than 1 m: bilinear resize
            rows = bilinear_matrix(HEATMAP_H, logits.shape[-2], logits)
            cols = bilinear_matrix(HEATMAP_W, logits.shape[-1], logits)
            logits = rows @ logits @ cols.T
        return logits


def bilinear_matrix(size_out: int, size_in: int, like: Tensor) -> Tensor:
    """``[size_out, size_in]`` weights of 1-D linear interpolation (``align_corners=False``, as
    ``F.interpolate``), on ``like``'s device and dtype. A bilinear resize of ``x [..., H, W]`` is
    ``A_H @ x @ A_W.T``: two small matrix products, forward and backward, instead of the CPU's slow
    ``upsample_bilinear2d`` backward (2.7 ms against 7.5 ms for 32 heatmaps)."""
    eye = torch.eye(size_in, device=like.device, dtype=like.dtype)
    return F.interpolate(eye[None], size=size_out, mode="linear", align_corners=False)[0].T


# -- grid <-> metres --------------------------------------------------------------------------------
def cell_centres(device: torch.device | None = None) -> tuple[Tensor, Tensor]:
    """Heatmap cell centres: ``x`` [92] (lateral, m, per column) and ``y`` [174] (longitudinal, m, per row)."""
    xs = X_MIN + (torch.arange(HEATMAP_W, device=device, dtype=torch.float32) + 0.5) * HEATMAP_RES
    ys = Y_MIN + (torch.arange(HEATMAP_H, device=device, dtype=torch.float32) + 0.5) * HEATMAP_RES
    return xs, ys


def cells_to_metres(rows: Tensor, cols: Tensor) -> Tensor:
    """Integer cell indices (any equal shapes) -> local ``[..., 2]`` (x, y) metres at the cell centres."""
    x = X_MIN + (cols.to(torch.float32) + 0.5) * HEATMAP_RES
    y = Y_MIN + (rows.to(torch.float32) + 0.5) * HEATMAP_RES
    return torch.stack([x, y], dim=-1)


def metres_to_cells(xy: Tensor) -> tuple[Tensor, Tensor]:
    """Local ``[..., 2]`` (x, y) metres -> (row, col) int64 of the containing cell, clamped onto the grid."""
    col = torch.floor((xy[..., 0] - X_MIN) / HEATMAP_RES).clamp(0, HEATMAP_W - 1).long()
    row = torch.floor((xy[..., 1] - Y_MIN) / HEATMAP_RES).clamp(0, HEATMAP_H - 1).long()
    return row, col


# -- loss -------------------------------------------------------------------------------------------
def gaussian_heatmap(target_xy: Tensor, sigma: float = HEATMAP_SIGMA) -> Tensor:
    """``[N, 174, 92]`` values exp(-d^2 / (2 sigma^2)), d = distance (m) from each cell centre to the label."""
    xs, ys = cell_centres(target_xy.device)
    gx = torch.exp(-((xs[None, :] - target_xy[:, 0, None]) ** 2) / (2.0 * sigma**2))  # [N, 92]
    gy = torch.exp(-((ys[None, :] - target_xy[:, 1, None]) ** 2) / (2.0 * sigma**2))  # [N, 174]
    return gy[:, :, None] * gx[:, None, :]


def focal_loss(
    logits: Tensor, target_xy: Tensor, sigma: float = HEATMAP_SIGMA, alpha: float = FOCAL_ALPHA, beta: float = FOCAL_BETA
) -> Tensor:
    """Per-sample CornerNet focal loss ``[N]`` of logits ``[N, 174, 92]`` against a Gaussian at ``target_xy`` ``[N, 2]`` (local m).

    The positive pixel is the cell containing the label (labels beyond the extent are clamped onto the
    border cell); every other pixel is a negative down-weighted by (1 - Y)^beta, Y the Gaussian (sigma m)
    centred on the exact label:

        L = -[(1 - p)^alpha log p]_pos - sum_neg (1 - Y)^beta p^alpha log(1 - p),   p = sigmoid(logit).

    Normalisation: CornerNet divides by the number of positives, which is exactly one per sample here,
    so the per-sample loss is the plain sum over the 174 x 92 pixels. Computed from ``logsigmoid`` for
    numerical stability; differentiable in ``logits`` only.
    """
    gauss = gaussian_heatmap(target_xy, sigma)
    row, col = metres_to_cells(target_xy)
    n = logits.shape[0]
    flat = logits.reshape(n, HEATMAP_H * HEATMAP_W)
    pos_idx = (row * HEATMAP_W + col)[:, None]  # [N, 1]
    # Constant (label-only) weights: (1 - Y)^beta on the negatives, 0 on the positive pixel.
    far = 1.0 - gauss
    penalty = (far * far) * (far * far) if beta == 4.0 else far**beta  # two squares: pow(4) is slow on CPU
    neg_weight = penalty.reshape(n, -1).scatter(1, pos_idx, 0.0)
    log_1mp = F.logsigmoid(-flat)  # log(1 - p)
    p = torch.exp(flat + log_1mp)  # sigmoid: log p = logit + log(1 - p)
    p_alpha = p * p if alpha == 2.0 else p**alpha
    neg = (neg_weight * p_alpha * log_1mp).sum(dim=1)
    pos_logit = flat.gather(1, pos_idx)[:, 0]
    pos = (torch.sigmoid(-pos_logit) ** alpha * F.logsigmoid(pos_logit))  # (1 - p)^alpha log p at the positive
    return -(pos + neg)


def task_loss(logits: Tensor, batch: Batch) -> Tensor:
    """The LossFn of every learner: :func:`focal_loss` against ``batch['target']`` -> ``[N]``."""
    return focal_loss(logits, batch["target"])


# -- decoding ---------------------------------------------------------------------------------------
def decode_endpoints(logits: Tensor, k: int = N_ENDPOINTS, window: int = NMS_WINDOW) -> Tensor:
    """Greedy NMS on logits ``[N, 174, 92]`` -> ``k`` endpoints ``[N, k, 2]`` (local x, y m at cell centres).

    Take the argmax cell, suppress the ``window`` x ``window`` cells centred on it, repeat ``k`` times;
    vectorised over the batch. Endpoints are in decreasing logit order. Following the paper, no offset is
    applied: the public H2C code shifts its first endpoint by 1.5 m, we return the argmax cell centre.
    """
    if k < 1 or window < 1 or window % 2 == 0:
        raise ValueError(f"decode_endpoints: need k >= 1 and an odd window >= 1, got k={k}, window={window}")
    n, height, width = logits.shape
    half = window // 2
    flat = logits.detach().reshape(n, height * width)
    rows = torch.arange(height, device=logits.device)
    cols = torch.arange(width, device=logits.device)
    picked_r, picked_c = [], []
    for _ in range(k):
        idx = flat.argmax(dim=1)
        r, c = idx // width, idx % width
        picked_r.append(r)
        picked_c.append(c)
        near = ((rows[None, :, None] - r[:, None, None]).abs() <= half) & (
            (cols[None, None, :] - c[:, None, None]).abs() <= half
        )
        flat = flat.masked_fill(near.reshape(n, -1), float("-inf"))
    return cells_to_metres(torch.stack(picked_r, dim=1), torch.stack(picked_c, dim=1))
