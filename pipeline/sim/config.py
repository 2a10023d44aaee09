"""The simulator's configuration (params.yaml ``simulate``: :class:`SimConfig`), its constants and its random
streams (one generator per seed, scenario and split). The model is described in :mod:`pipeline.sim.simulate`."""
from __future__ import annotations

import zlib
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from pipeline.errors import clip
from pipeline.params import ParamsError, number


DT = 0.1  #: simulation step (s), the INTERACTION frame interval
MAX_TARGETS_PER_CASE = 8  #: training samples counted per case at most
SPAWN_RETRY_S = 0.5  #: a blocked arrival tries again after this long (s)
CONVERGE_DIST = 2.0  #: driving lines closer than this (m), at under 45 degrees, have converged
STOP_LINE_GAP = 0.5  #: distance of the stopped front bumper before an all-way-stop line (m)
CONFLICT_DIST = 3.2  #: driving lines closer than this (m), sharing no lanelet, form a conflict zone
CONFLICT_CLUSTER_GAP = 6.0  #: conflict zones of a route closer than this (m) are entered as one
CONFLICT_MARGIN = 1.0  #: a yielding vehicle stops this far (m) before the conflict zone
CONFLICT_MIN_SPEED = 2.0  #: speed floor (m/s) of the arrival-time estimate at a conflict zone
APPROACH_DIST = 40.0  #: a vehicle's arrival time at its next conflict cluster is fixed this far before it (m)
QUEUE_GAP = 2.0  #: a vehicle this close (m, bumper gap beyond s0) behind a slow leader is queued
BOX_LEADER_SPEED = 5.0  #: a leader slower than this (m/s) beyond a conflict cluster blocks its entry
SPAWN_REACH = 6.5  #: a newcomer waits while a car of another route is this close (m) to its start point
SHARED_TOL = 3.0  #: samples of two routes this close (m) to the same place of a shared run are not in conflict
COMMIT_DECEL = 5.0  #: a vehicle that would need more than this to stop before a zone goes on (m/s^2)


@dataclass(frozen=True)
class SimConfig:
    """Knobs of the simulator (units in the names' comments); see ``simulate:`` in params.yaml."""

    arrival_rate: float = 0.06  #: Poisson arrivals per entry lanelet (1/s); params.yaml sets it per task
    warmup_s: float = 40.0  #: simulated time before the first case (s)
    lookahead: float = 60.0  #: leader search distance along the route (m)
    merge_zone: float = 30.0  #: distance before a shared lanelet within which converging vehicles interact (m)
    accept_gap: float = 3.0  #: a yielding vehicle waits while a priority vehicle is this close in time (s)
    max_lateral_accel: float = 2.5  #: curvature speed cap (m/s^2)
    comfortable_decel: float = 2.0  #: IDM b and the braking envelope before curves (m/s^2)
    max_decel: float = 6.0  #: physical braking limit (m/s^2)
    max_accel: tuple[float, float] = (1.0, 2.0)  #: IDM a, uniform range (m/s^2)
    time_headway: tuple[float, float] = (1.0, 1.8)  #: IDM T, uniform range (s)
    min_gap: tuple[float, float] = (1.5, 3.0)  #: IDM s0, uniform range (m)
    desired_speed_factor: tuple[float, float] = (0.9, 0.1)  #: mean, std of v0 / speed limit (clipped to [0.5, 1])
    length: tuple[float, float] = (4.0, 5.5)  #: vehicle length, uniform range (m)
    width: tuple[float, float] = (1.6, 2.1)  #: vehicle width, uniform range (m)
    lateral_amplitude: float = 0.15  #: amplitude of each lateral sinusoid (m)
    stop_dwell: float = 1.0  #: standstill time at an all-way stop line (s)
    max_vehicles: int = 400  #: simultaneous vehicles per world at most (arrivals wait beyond)
    hard_zone: float = 2.0  #: virtual leaders count for the no-overlap limit this close to the shared run (m)
    max_worlds: int = 128  #: parallel replicas of the scenario simulated at once, at most
    windows_per_world: int = 16  #: cases aimed at per world when choosing the number of worlds

    @classmethod
    def from_params(cls, section: dict[str, Any], source: str = "params.yaml", task: str | None = None) -> SimConfig:
        """Config from the ``simulate`` params section (keys named like the fields; the stage's own keys
        are not read here). Each value is checked against :data:`_RANGES`; :class:`ParamsError` names it.

        ``arrival_rate`` may be one number or a mapping from task short name (``MA``, ``FT``, ...) to a
        number (per-scenario demand); a mapping needs ``task``, the short name of the scenario simulated."""
        kw: dict[str, Any] = {}
        for f in fields(cls):
            if f.name not in section:
                continue
            value, key = section[f.name], f"simulate.{f.name}"
            if f.name == "arrival_rate" and isinstance(value, dict):
                if task is None or task not in value:
                    raise ParamsError(f"{source}: {key} has no entry for task {task}; expected a number per task of "
                                      f"the stream (it has: {', '.join(map(str, value))})")
                value, key = value[task], f"{key}.{task}"
            low, high, low_open = _RANGES[f.name]
            if isinstance(f.default, tuple):
                if not isinstance(value, (list, tuple)) or len(value) != 2:
                    raise ParamsError(f"{source}: {key} is {clip(value)}; expected a pair [low, high]")
                pair = tuple(number(v, key, low=low, high=high, low_open=low_open, source=source) for v in value)
                if f.name != "desired_speed_factor" and pair[0] > pair[1]:
                    raise ParamsError(f"{source}: {key} is {clip(value)}; expected [low, high] with low <= high")
                kw[f.name] = pair
            else:
                integer = isinstance(f.default, int)
                kw[f.name] = number(value, key, integer=integer, low=low, high=high, low_open=low_open, source=source)
        return cls(**kw)


#: Field -> (low, high, low excluded) of :class:`SimConfig` values (pairs: each element).
_RANGES: dict[str, tuple[float, float, bool]] = {
    "arrival_rate": (0.0, 100.0, True),
    "warmup_s": (0.0, 3600.0, False),
    "lookahead": (0.0, 1000.0, True),
    "merge_zone": (0.0, 1000.0, False),
    "accept_gap": (0.0, 60.0, False),
    "max_lateral_accel": (0.0, 20.0, True),
    "comfortable_decel": (0.0, 20.0, True),
    "max_decel": (0.0, 20.0, True),
    "max_accel": (0.0, 20.0, True),
    "time_headway": (0.0, 10.0, True),
    "min_gap": (0.0, 50.0, True),
    "desired_speed_factor": (0.0, 2.0, False),
    "length": (0.0, 30.0, True),
    "width": (0.0, 6.0, True),
    "lateral_amplitude": (0.0, 5.0, False),
    "stop_dwell": (0.0, 60.0, False),
    "max_vehicles": (1, 100_000, False),
    "hard_zone": (0.0, 100.0, False),
    "max_worlds": (1, 4096, False),
    "windows_per_world": (1, 100_000, False),
}


def split_rng(seed: int, scenario: str, split: str) -> np.random.Generator:
    """The generator of one (seed, scenario, split); stable across processes and platforms."""
    return np.random.default_rng([int(seed), zlib.crc32(scenario.encode()), zlib.crc32(split.encode())])
