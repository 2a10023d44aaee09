"""The task stream of the paper (Table I) and its groups."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Task:
    index: int  # 0-based position in the stream (T1 -> 0)
    short: str
    scenario: str
    kind: str


TASKS: tuple[Task, ...] = (
    Task(0, "MA", "DR_USA_Intersection_MA", "intersection"),
    Task(1, "FT", "DR_USA_Roundabout_FT", "roundabout"),
    Task(2, "LN", "DR_CHN_Roundabout_LN", "roundabout"),
    Task(3, "ZS2", "DR_CHN_Merging_ZS2", "merging"),
    Task(4, "OF", "DR_DEU_Roundabout_OF", "roundabout"),
    Task(5, "EP0", "DR_USA_Intersection_EP0", "intersection"),
    Task(6, "GL", "DR_USA_Intersection_GL", "intersection"),
    Task(7, "ZS0", "DR_CHN_Merging_ZS0", "merging"),
)

#: Groups I-IV are prefixes of the stream: number of tasks in each.
GROUPS: dict[str, int] = {"I": 5, "II": 6, "III": 7, "IV": 8}

SCENARIOS: tuple[str, ...] = tuple(t.scenario for t in TASKS)


def task_by_scenario(scenario: str) -> Task:
    for t in TASKS:
        if t.scenario == scenario:
            return t
    raise KeyError(f"unknown scenario {scenario!r}; expected one of {', '.join(SCENARIOS)}")


def check_scenarios(values: object, source: str = "params.yaml") -> list[str]:
    """params ``scenarios``: a list of known scenario names (:data:`SCENARIOS`), each once."""
    from pipeline.errors import clip
    from pipeline.params import ParamsError

    if not isinstance(values, list) or not values:
        raise ParamsError(f"{source}: scenarios is {clip(values)}; expected a list of scenario names")
    for v in values:
        if v not in SCENARIOS:
            raise ParamsError(f"{source}: scenarios: {clip(v)} is not a scenario of the stream; expected one of "
                              f"{', '.join(SCENARIOS)}")
    twice = sorted({v for v in values if values.count(v) > 1})
    if twice:
        raise ParamsError(f"{source}: scenarios lists {', '.join(twice)} twice")
    return list(values)
