"""Endpoint metrics (FDE, miss rates) and the continual-learning summaries of the result matrices.

All positions are in the target frame at t_c (local x lateral right, y longitudinal, metres); headings
are math angles in that (x, y) frame (rad); speeds are m/s.

Result matrices: ``R[c, i]`` (numpy float, ``[n_tasks, n_tasks]``) is the metric on the test set of task
i after training on tasks 0..c (0-based), NaN above the diagonal (not yet seen). ``R_mr`` holds miss
*fractions* in [0, 1]; :func:`group_summary` reports MR in percent, like the paper's tables.

The metrics are declared here once (:data:`FDE`, :data:`MISS_RATE`, :data:`MISS_RATE_2M`,
:class:`pipeline.metric.Metric`); :func:`evaluate` and :func:`group_summary` iterate over
:func:`pipeline.metric.declared`.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np
import torch
from torch import Tensor, nn

from h2c.interface import Batch
from pipeline.metric import Metric, declared, register_metric
from pipeline.train.model import N_ENDPOINTS, decode_endpoints

#: Lateral half-width of the INTERACTION miss box (m).
MISS_LATERAL = 1.0
#: Miss distance of the public code's variant (m).
MISS_2M = 2.0


# -- per-sample metrics -----------------------------------------------------------------------------
def endpoint_errors(endpoints: Tensor, target: Tensor) -> Tensor:
    """Euclidean distance (m) ``[N, K]`` from each endpoint ``[N, K, 2]`` to the label ``[N, 2]``."""
    return torch.linalg.vector_norm(endpoints - target[:, None, :], dim=-1)


def fde(endpoints: Tensor, target: Tensor) -> Tensor:
    """Final displacement error ``[N]`` (m): minimum over the K endpoints ``[N, K, 2]`` of the error to ``target`` ``[N, 2]``."""
    return endpoint_errors(endpoints, target).amin(dim=1)


def box_half_length(speed: Tensor) -> Tensor:
    """Longitudinal half-length th(v) (m) of the miss box for ground-truth speed ``v`` (m/s), elementwise.

    th = 1 for v < 1.4; 1 + (v - 1.4) / (11 - 1.4) for 1.4 <= v <= 11; 2 for v > 11 (continuous).
    """
    return 1.0 + ((speed - 1.4) / (11.0 - 1.4)).clamp(0.0, 1.0)


def miss_box(endpoints: Tensor, target: Tensor, speed_final: Tensor, heading_final: Tensor) -> Tensor:
    """Paper / INTERACTION miss ``bool [N]``: no endpoint inside the box around the label.

    The box is centred on ``target`` ``[N, 2]`` (m), aligned with the ground-truth heading at the
    endpoint ``heading_final`` ``[N]`` (rad, local math angle), with half-length
    :func:`box_half_length` of ``speed_final`` ``[N]`` (m/s, speed at frame 40) along that heading and
    half-width 1 m across it. Points on the boundary count as inside.

    MR is the share of *samples* that miss, a sample missing when none of its W endpoints is
    inside: the INTERACTION convention and the public code's. The paper writes MR as endpoints
    outside the box over N x W endpoints, but its own Table III values are consistent only with
    this per-sample reading.
    """
    d = endpoints - target[:, None, :]  # [N, K, 2]
    cos, sin = torch.cos(heading_final)[:, None], torch.sin(heading_final)[:, None]
    longitudinal = d[..., 0] * cos + d[..., 1] * sin
    lateral = -d[..., 0] * sin + d[..., 1] * cos
    inside = (longitudinal.abs() <= box_half_length(speed_final)[:, None]) & (lateral.abs() <= MISS_LATERAL)
    return ~inside.any(dim=1)


def miss_2m(endpoints: Tensor, target: Tensor) -> Tensor:
    """The public code's miss ``bool [N]``: minimum FDE over the endpoints greater than 2 m."""
    return fde(endpoints, target) > MISS_2M


FDE = register_metric(Metric(
    "fde", "R_FDE", "FDE", "m", 1.0, table="II", description="minimum over the 6 endpoints of the distance to the label",
    per_sample=lambda ends, batch: fde(ends, batch["target"])))
MISS_RATE = register_metric(Metric(
    "mr", "R_MR", "MR", "%", 100.0, upper=1.0, table="III",
    description="share of samples with no endpoint in the INTERACTION box around the label",
    per_sample=lambda ends, batch: miss_box(ends, batch["target"], batch["speed_final"], batch["heading_final"])))
MISS_RATE_2M = register_metric(Metric(
    "mr_2m", "R_MR2m", "MR (2 m)", "%", 100.0, upper=1.0,
    description="the public code's miss rate: share of samples whose FDE exceeds 2 m",
    per_sample=lambda ends, batch: miss_2m(ends, batch["target"])))


def _batches(data: Batch | Iterable[Batch], batch_size: int) -> Iterable[Batch]:
    """``data`` itself when it is an iterable of batches; a whole-set Batch split into ``batch_size`` rows."""
    if not isinstance(data, Mapping):
        return data
    n = next(iter(data.values())).shape[0]
    return ({key: value[s : s + batch_size] for key, value in data.items()} for s in range(0, n, batch_size))


def evaluate(
    model: nn.Module,
    data: Batch | Iterable[Batch],
    k: int = N_ENDPOINTS,
    batch_size: int = 256,
    device: torch.device | None = None,
) -> dict[str, float]:
    """Mean metrics of ``model`` over a test set: batches (each with the loader's batch keys) or one whole-set Batch.

    A whole-set Batch is evaluated ``batch_size`` rows at a time; each batch is moved to ``device``
    (default: the model's). Returns ``{<metric key>: mean of its per-sample values, "n": samples}`` for
    every declared metric (FDE in m; the miss rates as fractions in [0, 1]). Runs under ``torch.no_grad``
    in eval mode and restores the model's previous train/eval mode.
    """
    device = device if device is not None else next(model.parameters()).device
    metrics = declared()
    was_training = model.training
    model.eval()
    totals: dict[str, float | int] = {m.key: 0 for m in metrics}
    n = 0
    try:
        with torch.no_grad():
            for batch in _batches(data, batch_size):
                batch = {key: value.to(device) for key, value in batch.items()}
                ends = decode_endpoints(model(batch), k=k)
                for m in metrics:
                    totals[m.key] += m.per_sample(ends, batch).sum().item()  # misses: an exact integer count
                n += batch["target"].shape[0]
    finally:
        model.train(was_training)
    if n == 0:
        raise ValueError("evaluate: the test set is empty")
    return {**{key: total / n for key, total in totals.items()}, "n": n}


# -- continual result matrices ----------------------------------------------------------------------
def empty_result_matrix(n_tasks: int) -> np.ndarray:
    """A ``[n_tasks, n_tasks]`` float64 result matrix filled with NaN (to be filled on and below the diagonal)."""
    return np.full((n_tasks, n_tasks), np.nan)


def _check(R: np.ndarray, n: int) -> None:
    if R.ndim != 2 or R.shape[0] != R.shape[1]:
        raise ValueError(f"result matrix must be square, got shape {R.shape}")
    if not 1 <= n <= R.shape[0]:
        raise ValueError(f"number of tasks n={n} outside 1..{R.shape[0]}")


def avg(R: np.ndarray, n: int) -> float:
    """AVG after the first ``n`` tasks: mean over i < n of ``R[n-1, i]`` (units of R)."""
    _check(R, n)
    return float(np.mean(R[n - 1, :n]))


def bwt(R: np.ndarray, n: int) -> float:
    """Backward transfer after ``n`` tasks: mean over i < n-1 of ``R[n-1, i] - R[i, i]`` (units of R).

    For FDE and MR, positive BWT means forgetting (the error grew). NaN for n = 1 (no earlier task).
    """
    _check(R, n)
    if n == 1:
        return float("nan")
    idx = np.arange(n - 1)
    return float(np.mean(R[n - 1, idx] - R[idx, idx]))


def group_summary(R: Mapping[str, np.ndarray], groups: Mapping[str, int]) -> dict[str, dict[str, float]]:
    """``{group: {<key>_avg, <key>_bwt, ...}}`` for each group (a prefix of ``groups[g]`` tasks) and each declared
    metric whose matrix ``R`` holds (``R``: matrix name -> result matrix): ``scale`` x AVG and x BWT, in the
    metric's unit (FDE in m; MR in percent, as the paper's tables). Groups longer than the matrices are an
    error; pass only the groups whose last row is filled.
    """
    metrics = [m for m in declared() if m.matrix in R]
    return {name: {s: m.scale * f(R[m.matrix], n) for m in metrics for s, f in zip(m.summaries, (avg, bwt))}
            for name, n in groups.items()}
