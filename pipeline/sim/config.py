"""The simulator's configuration (params.yaml ``simulate``: :class:`SimConfig`), its constants and its random
streams (one generator per seed, scenario and split). The model is described in :mod:`pipeline.sim.simulate`."""
from __future__ import annotations

import zlib
from dataclasses import dataclass, fields
from typing import Annotated, Any

import numpy as np
from pydantic import AfterValidator, BeforeValidator, create_model, model_validator

from pipeline.errors import clip
from pipeline.params import Name, Number, ParamsError, PathStr, Section, Seed, parse_value, problem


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
EMERGENCY_DECEL = 8.0  #: no car brakes harder than this (m/s^2, about 0.8 g: full braking on a dry road)
COMMIT_DECEL = 5.0  #: a vehicle that would need more than this to stop before a zone goes on (m/s^2)
BESIDE_CLEARANCE = 0.2  #: a leader this far (m) clear of a follower's side is beside it, not ahead (no hard limit)
BESIDE_RANGE = 3.0  #: ... while the bumper gap along the route is under this (m): more than a step's travel
LATERAL_CLEARANCE = 0.2  #: a driver's own lateral line keeps the car's side this far (m) inside the lanelet bounds
ROOM_SOFTNESS = 0.3  #: where a lateral line's room runs out, it is rounded off over about this much (m)
MERGE_RELAX = 0.3  #: a virtual leader's gap is lengthened by this share of its distance to the shared run ...
MERGE_RELAX_FREE = 15.0  #: ... beyond this distance (m): closer, the lines converge and the plain gap counts
MERGE_BRAKE_ROOM = 5.0  #: a follower more than this (m) before a virtual leader's hard zone brakes no harder than needed
#: before a shared run that begins on a roundabout ring, two routes' crossings this close (m) are not conflict zones:
#: entries into the circulating stream are followed (virtual leaders), not negotiated
RING_ENTRY_ZONE = 30.0
WATCH_RANGE = 15.0  #: cars this close (m, per axis) are checked for a coming touch of footprints
WATCH_HORIZON = (0.0, 0.5, 1.0, 1.5)  #: at these times ahead (s), at constant velocities
WATCH_MARGIN = (0.2, 0.0)  #: footprints grown by this much (m: half length, half width) for the check
WATCH_MIN_SPEED = 0.5  #: a car slower than this (m/s) at a wait point is not watched for (the grant holds it there)
COOLNESS = 0.99  #: weight of the constant-acceleration heuristic in the enhanced IDM (Kesting et al., 2010)


@dataclass(frozen=True)
class SimConfig:
    """Knobs of the simulator (units in the names' comments); see ``simulate:`` in params.yaml."""

    arrival_rate: float = 0.06  #: Poisson arrivals per entry lanelet (1/s); params.yaml sets it per task
    warmup_s: float = 40.0  #: simulated time before the first case (s)
    lookahead: float = 60.0  #: leader search distance along the route (m)
    merge_zone: float = 50.0  #: distance before a shared lanelet within which converging vehicles interact (m)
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
        """Config from the ``simulate`` params section (keys named like the fields, checked by :class:`SimKnobs`;
        the stage's own keys, :data:`STAGE_KEYS`, are not read here); omitted knobs keep their defaults.

        ``arrival_rate`` and ``merge_zone`` (:data:`PER_TASK`) may be one number or a mapping from task short name
        (``MA``, ``FT``, ...) to a number (per-scenario demand, per-scenario view of a merge); a mapping needs
        ``task``, the short name of the scenario simulated."""
        if not isinstance(section, dict):
            raise ParamsError(f"{source}: simulate is {clip(section)}; expected a mapping")
        knobs = parse_value(SimKnobs, {k: v for k, v in section.items() if k not in STAGE_KEYS}, "simulate", source)
        return cls.from_knobs(knobs, source, task)

    @classmethod
    def from_knobs(cls, knobs: Any, source: str = "params.yaml", task: str | None = None) -> SimConfig:
        """Config from checked knobs (a :class:`SimKnobs`, or the :class:`SimulateParams` it is part of); omitted
        knobs keep their defaults, a per-task knob (:data:`PER_TASK`) is resolved for ``task``."""
        kw = {name: getattr(knobs, name) for name in SimKnobs.model_fields if getattr(knobs, name) is not None}
        for name in PER_TASK:
            if isinstance(kw.get(name), dict):
                per_task = kw[name]
                if task is None or task not in per_task:
                    raise ParamsError(f"{source}: simulate.{name} has no entry for task {task}; expected a number per "
                                      f"task of the stream (it has: {', '.join(map(str, per_task))})")
                kw[name] = per_task[task]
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


def _pair(value: Any) -> Any:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise problem("expected a pair [low, high]")
    return tuple(value)


def _ordered(pair: tuple[float, float]) -> tuple[float, float]:
    if pair[0] > pair[1]:
        raise problem("expected [low, high] with low <= high")
    return pair


#: Knobs that params may also give per task (a mapping from task short name to a number).
PER_TASK: tuple[str, ...] = ("arrival_rate", "merge_zone")


def _knob_type(f: Any) -> Any:
    """A :class:`SimConfig` field's type in params: its range (:data:`_RANGES`); a pair for a tuple field
    (ordered, but for the mean and std of ``desired_speed_factor``); the :data:`PER_TASK` knobs also per task."""
    low, high, low_open = _RANGES[f.name]
    scalar = Number(integer=type(f.default) is int, low=low, high=high, low_open=low_open)
    if isinstance(f.default, tuple):
        pair = Annotated[tuple[scalar, scalar], BeforeValidator(_pair)]
        return pair if f.name == "desired_speed_factor" else Annotated[pair, AfterValidator(_ordered)]
    if f.name in PER_TASK:
        return scalar | dict[str, scalar]
    return scalar


#: The simulator knobs of params ``simulate`` (every :class:`SimConfig` field, each optional).
SimKnobs = create_model("SimKnobs", __base__=Section, __doc__="The simulator knobs of params ``simulate``.",
                        **{f.name: (_knob_type(f), None) for f in fields(SimConfig)})  # None: omitted

#: The simulate stage's own keys of the section (the rest are :class:`SimConfig` knobs).
STAGE_KEYS: tuple[str, ...] = ("out_dir", "seed", "profile", "profiles")
#: Most training samples or validation cases of one scenario.
MAX_COUNT = 10_000_000


class ProfileCounts(Section):
    """``simulate.profiles.<profile>``: training samples and validation cases per task short name."""

    train_samples: dict[str, Number(integer=True, low=1, high=MAX_COUNT)]
    val_cases: dict[str, Number(integer=True, low=1, high=MAX_COUNT)]


class SimulateParams(SimKnobs):  # type: ignore[misc, valid-type]
    """params.yaml ``simulate:``: where and how much to simulate, and the knobs (:class:`SimKnobs`)."""

    out_dir: PathStr  # where the simulator writes; never the licensed data's root
    seed: Seed
    profile: Name  # one of profiles
    profiles: dict[str, ProfileCounts]

    @model_validator(mode="after")
    def _known_profile(self) -> SimulateParams:
        if self.profile not in self.profiles:
            raise ValueError(f"profile {self.profile!r} is not one of simulate.profiles: {', '.join(self.profiles)}")
        return self

    def counts(self, short: str, source: str = "params.yaml") -> tuple[int, int]:
        """(training samples, validation cases) of the task ``short`` in the chosen profile."""
        counts = self.profiles[self.profile]
        if short not in counts.train_samples or short not in counts.val_cases:
            raise ParamsError(f"{source}: simulate.profiles.{self.profile} needs train_samples.{short} and "
                              f"val_cases.{short}")
        return counts.train_samples[short], counts.val_cases[short]


def split_rng(seed: int, scenario: str, split: str) -> np.random.Generator:
    """The generator of one (seed, scenario, split); stable across processes and platforms."""
    return np.random.default_rng([int(seed), zlib.crc32(scenario.encode()), zlib.crc32(split.encode())])
