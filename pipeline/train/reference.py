"""Non-learning reference predictors: the floor a learned model must beat.

Both read only the target's own observed history (slot 0 of ``batch['agents']``, target frame at
t_c: +y along its heading, +x lateral, metres, m/s) and predict one endpoint at the horizon, 3 s
after t_c (frame 40), so their FDE is the error of that single endpoint and their miss rates use it
alone (K = 1, against the learned predictor's six endpoints).

* ``cv``, constant velocity: the last observed velocity (frame 10) held for 3 s.
* ``ctra``, constant turn rate and acceleration: yaw rate and longitudinal acceleration estimated
  over the last 0.2 s (frames 8 -> 10, yaw from the heading features), held for 3 s and
  integrated in 30 steps of 0.1 s (midpoint rule); the speed never turns negative (a braking car stops).
"""
from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from h2c.interface import Batch
from pipeline.metric import declared

#: Frame period (s) and prediction horizon (steps of it) of the data contract.
DT = 0.1
HORIZON_STEPS = 30
#: Frames back (from t_c) over which CTRA estimates its yaw rate and acceleration.
CTRA_WINDOW = 2


def constant_velocity(batch: Batch) -> Tensor:
    """Endpoints ``[N, 1, 2]`` (local m): position at t_c plus its velocity times the horizon."""
    now = batch["agents"][:, 0, -1]
    return (now[:, 0:2] + now[:, 2:4] * (DT * HORIZON_STEPS))[:, None, :]


def constant_turn_rate_and_acceleration(batch: Batch) -> Tensor:
    """Endpoints ``[N, 1, 2]`` (local m) of a CTRA roll-out from t_c (see the module docstring)."""
    hist = batch["agents"][:, 0]  # [N, T, F]
    now, before = hist[:, -1], hist[:, -1 - CTRA_WINDOW]
    span = DT * CTRA_WINDOW
    heading_now = torch.atan2(now[:, 5], now[:, 4])
    turn = torch.atan2(torch.sin(heading_now - torch.atan2(before[:, 5], before[:, 4])),
                       torch.cos(heading_now - torch.atan2(before[:, 5], before[:, 4])))
    yaw_rate = turn / span
    speed_now = torch.linalg.vector_norm(now[:, 2:4], dim=-1)
    accel = (speed_now - torch.linalg.vector_norm(before[:, 2:4], dim=-1)) / span
    # midpoint rule: each 0.1 s step moves at the speed and heading of its middle
    t = DT * (torch.arange(HORIZON_STEPS, dtype=hist.dtype, device=hist.device) + 0.5)  # [S]
    speed = (speed_now[:, None] + accel[:, None] * t).clamp(min=0.0)  # [N, S]
    heading = heading_now[:, None] + yaw_rate[:, None] * t
    step = speed * DT
    x = now[:, 0] + (step * torch.cos(heading)).sum(dim=1)
    y = now[:, 1] + (step * torch.sin(heading)).sum(dim=1)
    return torch.stack([x, y], dim=-1)[:, None, :]


#: Reference predictors by the name used in run outputs and reports.
REFERENCES: dict[str, Callable[[Batch], Tensor]] = {
    "cv": constant_velocity,
    "ctra": constant_turn_rate_and_acceleration,
}
#: Names shown in tables and figures.
LABELS: dict[str, str] = {"cv": "CV (const. velocity)", "ctra": "CTRA"}


def evaluate_reference(name: str, data: Batch) -> dict[str, float]:
    """Mean of every declared metric of reference ``name`` over a test set: ``{"fde": m, "mr": fraction, ..., "n"}``."""
    if name not in REFERENCES:
        raise ValueError(f"unknown reference predictor {name!r}; known: {', '.join(REFERENCES)}")
    n = data["target"].shape[0]
    if n == 0:
        raise ValueError("evaluate_reference: the test set is empty")
    ends = REFERENCES[name](data)
    return {**{m.key: float(m.per_sample(ends, data).float().mean()) for m in declared()}, "n": n}
