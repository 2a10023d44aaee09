"""Endpoint metrics (FDE, miss rates) and the continual-learning summaries of the result matrices.

All positions are in the target frame at t_c (local x lateral right, y longitudinal, metres); headings
are math angles in that (x, y) frame (rad); speeds are m/s.

Result matrices: ``R[c, i]`` (numpy float, ``[n_tasks, n_tasks]``) is the metric on the test set of task
i after training on tasks 0..c (0-based), NaN above the diagonal (not yet seen). ``R_mr`` holds miss
*fractions* in [0, 1]; :func:`group_summary` reports MR in percent, like the paper's tables.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np
import torch
from torch import Tensor, nn

from h2c.interface import Batch
from pipeline.train.model import N_ENDPOINTS, decode_endpoints
from pipeline.tasks import GROUPS, TASKS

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
    (default: the model's). Returns ``{"fde": m, "mr": fraction, "mr_2m": fraction, "n": samples}`` with FDE
    (m) averaged over samples, ``mr`` the paper's box miss rate (:func:`miss_box`) and ``mr_2m`` the public
    code's (:func:`miss_2m`), both in [0, 1]. Runs under ``torch.no_grad`` in eval mode and restores the
    model's previous train/eval mode.
    """
    device = device if device is not None else next(model.parameters()).device
    was_training = model.training
    model.eval()
    total_fde, total_mr, total_mr2, n = 0.0, 0, 0, 0
    try:
        with torch.no_grad():
            for batch in _batches(data, batch_size):
                batch = {key: value.to(device) for key, value in batch.items()}
                ends = decode_endpoints(model(batch), k=k)
                target = batch["target"]
                total_fde += float(fde(ends, target).sum())
                total_mr += int(miss_box(ends, target, batch["speed_final"], batch["heading_final"]).sum())
                total_mr2 += int(miss_2m(ends, target).sum())
                n += target.shape[0]
    finally:
        model.train(was_training)
    if n == 0:
        raise ValueError("evaluate: the test set is empty")
    return {"fde": total_fde / n, "mr": total_mr / n, "mr_2m": total_mr2 / n, "n": n}


# -- continual result matrices ----------------------------------------------------------------------
def empty_result_matrix(n_tasks: int = len(TASKS)) -> np.ndarray:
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


def group_summary(
    R_fde: np.ndarray,
    R_mr: np.ndarray,
    groups: Mapping[str, int] = GROUPS,
    R_mr_2m: np.ndarray | None = None,
) -> dict[str, dict[str, float]]:
    """``{group: {fde_avg, fde_bwt, mr_avg, mr_bwt}}`` for each group (a prefix of ``groups[g]`` tasks).

    FDE values in metres; ``R_mr`` holds fractions and the MR values are returned in percent (x 100),
    as in the paper's tables. With ``R_mr_2m`` (fractions; the public code's 2 m miss rate) each group
    also gets ``mr_2m_avg`` and ``mr_2m_bwt`` (percent). Groups longer than the matrices are an error;
    pass only the groups whose last row is filled.
    """
    out: dict[str, dict[str, float]] = {}
    for name, n in groups.items():
        out[name] = {
            "fde_avg": avg(R_fde, n),
            "fde_bwt": bwt(R_fde, n),
            "mr_avg": 100.0 * avg(R_mr, n),
            "mr_bwt": 100.0 * bwt(R_mr, n),
        }
        if R_mr_2m is not None:
            out[name] |= {"mr_2m_avg": 100.0 * avg(R_mr_2m, n), "mr_2m_bwt": 100.0 * bwt(R_mr_2m, n)}
    return out
