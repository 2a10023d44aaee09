"""The task stream and its groups, as params.yaml ``stream`` and ``groups`` give them.

``stream`` maps each scenario to its position in the stream (``task``: 1 for T1, 2 for T2, ...), its
short name and its kind; DVC makes one simulate/tracks/preprocess stage per entry (``foreach``). The
order is the ``task`` numbers, not the mapping's order: DVC compares params as unordered mappings, so a
reorder must change values to rerun the stages that depend on the order. ``groups`` maps each group name to the
number of tasks it spans from the start of the stream (a prefix length) or to the list of its tasks'
short names, which must then be a prefix of the stream: the groups are prefixes, so that one
sequential run yields every group's summaries. :data:`PAPER_STREAM` is the paper's (Table I, Groups
I-IV), the default of params.yaml.
"""
from __future__ import annotations

import difflib
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import BeforeValidator

from pipeline.errors import clip
from pipeline.params import Number, Section

#: Scenario kinds of the INTERACTION dataset's maps.
KINDS: tuple[str, ...] = ("intersection", "roundabout", "merging")
#: Every INTERACTION scenario whose lanelet2 map ships in data/maps (NOTICE.md there): the 12 of the dataset's
#: train/val splits, then the 6 of its generalisation test set only.
INTERACTION_SCENARIOS: tuple[str, ...] = (
    "DR_CHN_Merging_ZS0", "DR_CHN_Merging_ZS2", "DR_CHN_Roundabout_LN", "DR_DEU_Merging_MT", "DR_DEU_Roundabout_OF",
    "DR_USA_Intersection_EP0", "DR_USA_Intersection_EP1", "DR_USA_Intersection_GL", "DR_USA_Intersection_MA",
    "DR_USA_Roundabout_EP", "DR_USA_Roundabout_FT", "DR_USA_Roundabout_SR",
    "DR_Intersection_CM", "DR_LaneChange_ET0", "DR_LaneChange_ET1", "DR_Merging_TR0", "DR_Merging_TR1", "DR_Roundabout_RW",
)


def _short_name(value: Any) -> str:
    from pipeline.params import problem

    if not isinstance(value, str) or not value.isalnum():
        raise problem("expected a short name (letters and digits)")
    return value


class StreamEntry(Section):
    """``stream.<SCENARIO>``: the scenario's position in the stream (T<task>), its short name and its kind."""

    task: Number(integer=True, low=1)  # 1 for T1, ...; at most the stream's length
    short: Annotated[str, BeforeValidator(_short_name)]  # MA, FT, ... (tables, params keyed by task)
    kind: Literal[KINDS]  # type: ignore[valid-type]


@dataclass(frozen=True)
class Task:
    index: int  # 0-based position in the stream (T1 -> 0)
    short: str
    scenario: str
    kind: str


@dataclass(frozen=True)
class Stream:
    """An ordered stream of tasks and its groups (name -> number of leading tasks)."""

    tasks: tuple[Task, ...]
    groups: dict[str, int]

    @property
    def scenarios(self) -> tuple[str, ...]:
        return tuple(t.scenario for t in self.tasks)

    @property
    def shorts(self) -> tuple[str, ...]:
        return tuple(t.short for t in self.tasks)

    def __len__(self) -> int:
        return len(self.tasks)

    def by_scenario(self, scenario: str) -> Task:
        for t in self.tasks:
            if t.scenario == scenario:
                return t
        hint = difflib.get_close_matches(str(scenario), self.scenarios, n=1, cutoff=0.6)
        raise KeyError(f"scenario {scenario!r} is not in the stream" + (f" (did you mean {hint[0]}?)" if hint else "")
                       + f"; the stream: {', '.join(self.scenarios)}")

    def by_short(self, short: str) -> Task:
        for t in self.tasks:
            if t.short == short:
                return t
        raise KeyError(f"task {short!r} is not in the stream; its tasks: {', '.join(self.shorts)}")

    @property
    def bwt_groups(self) -> dict[str, int]:
        """The groups of at least two tasks: those with a backward transfer (a single task has none)."""
        return {name: size for name, size in self.groups.items() if size >= 2}

    @property
    def last_group(self) -> str:
        """The group of the most tasks (Table IV's; the paper: IV, the whole stream)."""
        return max(self.groups, key=self.groups.__getitem__)

    def to_json(self) -> dict[str, Any]:
        return {"stream": {t.scenario: {"task": t.index + 1, "short": t.short, "kind": t.kind} for t in self.tasks},
                "groups": dict(self.groups)}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Stream:
        return cls.from_params(data, "reports/sweep.json")

    @classmethod
    def from_params(cls, params: dict[str, Any], source: str = "params.yaml", *, groups: bool = True) -> Stream:
        """params ``stream`` (and ``groups``, unless ``groups`` is False: a stage that declares only ``stream``),
        checked: each scenario once with its position ``task`` (the positions are 1..n), a unique short name and
        a known kind (:class:`StreamEntry`); each group a prefix (a length in 1..n, or the short names of the first
        tasks), the sizes distinct."""
        from pipeline.params import ParamsError, get, key_part, parse_value

        section = get(params, "stream", source)
        if not isinstance(section, dict) or not section:
            raise ParamsError(f"{source}: stream is {clip(section)}; expected a mapping of scenario -> "
                              "{task: <position 1..n>, short: <name>, kind: <intersection|roundabout|merging>}")
        tasks = []
        for scenario, entry in section.items():
            where = f"stream.{key_part(scenario)}"
            if not isinstance(scenario, str) or not scenario.replace("_", "").isalnum():
                raise ParamsError(f"{source}: {where}: expected a scenario name (letters, digits and _), the stem of its "
                                  "map <data.maps_dir>/<scenario>.osm")
            checked = parse_value(StreamEntry, entry, where, source)
            if checked.task > len(section):
                raise ParamsError(f"{source}: {where}.task is {checked.task}; expected the scenario's position in the "
                                  f"stream, 1..{len(section)}")
            tasks.append((checked.task, checked.short, scenario, checked.kind))
        positions = [t[0] for t in tasks]
        twice = sorted({p for p in positions if positions.count(p) > 1})
        if twice:
            raise ParamsError(f"{source}: stream: two scenarios are task {twice[0]}; expected positions 1..{len(section)}, "
                              "each once")
        ordered = tuple(Task(p - 1, short, scenario, kind) for p, short, scenario, kind in sorted(tasks))
        shorts = [t.short for t in ordered]
        twice = sorted({s for s in shorts if shorts.count(s) > 1})
        if twice:
            raise ParamsError(f"{source}: stream: the short name {twice[0]} is given to two scenarios; each needs its own")
        return cls(ordered, _groups(get(params, "groups", source), shorts, source) if groups else {})


def _groups(raw: Any, shorts: list[str], source: str) -> dict[str, int]:
    """params ``groups``: name -> number of leading tasks (a length, or the short names of a prefix)."""
    from pipeline.params import ParamsError

    if not isinstance(raw, dict) or not raw:
        raise ParamsError(f"{source}: groups is {clip(raw)}; expected a mapping of group name -> number of leading "
                          "tasks (or their short names), e.g. {I: 5, II: 6}")
    groups: dict[str, int] = {}
    for name, value in raw.items():
        where = f"groups.{clip(name)}"
        if isinstance(value, list):
            if value != shorts[: len(value)] or not value:
                raise ParamsError(f"{source}: {where} is {clip(value)}; a group is a prefix of the stream (one run "
                                  f"yields every group), e.g. {shorts[: min(len(shorts), 3)]}")
            size = len(value)
        elif isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= len(shorts):
            size = value
        else:
            raise ParamsError(f"{source}: {where} is {clip(value)}; expected a number of leading tasks in "
                              f"1..{len(shorts)} or their short names")
        groups[str(name)] = size
    sizes = list(groups.values())
    if len(set(sizes)) != len(sizes):
        raise ParamsError(f"{source}: groups: two groups span the same tasks ({sizes}); expected distinct prefixes")
    return dict(sorted(groups.items(), key=lambda kv: kv[1]))


def _stream_names(section: object, source: str) -> str:
    """The scenarios of the stream, for an error message: ``section``'s, or where a stage was given only its own
    scenario's keys (none of them, for an unknown scenario), those of the ``stream`` section of the file ``source``."""
    from pipeline.params import ParamsError, load_params

    if not (isinstance(section, dict) and section):
        try:
            section = load_params(source).get("stream")
        except ParamsError:
            section = None
    return ", ".join(map(str, section)) if isinstance(section, dict) and section else "none (the stream is empty)"


def stream_short(params: dict[str, Any], scenario: str, source: str = "params.yaml") -> str:
    """The short name of ``scenario``, from ``stream.<scenario>.short`` only (what a per-scenario stage declares: its
    data do not depend on the scenario's position). An absent scenario is named with the stream's scenarios."""
    from pipeline.params import ParamsError

    section = params.get("stream")
    if not isinstance(section, dict) or scenario not in section:
        raise ParamsError(f"{source}: scenario {scenario!r} is not in stream; expected one of: {_stream_names(section, source)}")
    entry = section[scenario]
    short = entry.get("short") if isinstance(entry, dict) else None
    if not isinstance(short, str) or not short.isalnum():
        raise ParamsError(f"{source}: stream.{scenario}.short is {clip(short)}; expected a short name (letters and "
                          "digits)")
    return short


#: The paper's stream T1..T8 (Table I order) and its Groups I-IV: params.yaml's default.
PAPER_STREAM = Stream(
    (
        Task(0, "MA", "DR_USA_Intersection_MA", "intersection"),
        Task(1, "FT", "DR_USA_Roundabout_FT", "roundabout"),
        Task(2, "LN", "DR_CHN_Roundabout_LN", "roundabout"),
        Task(3, "ZS2", "DR_CHN_Merging_ZS2", "merging"),
        Task(4, "OF", "DR_DEU_Roundabout_OF", "roundabout"),
        Task(5, "EP0", "DR_USA_Intersection_EP0", "intersection"),
        Task(6, "GL", "DR_USA_Intersection_GL", "intersection"),
        Task(7, "ZS0", "DR_CHN_Merging_ZS0", "merging"),
    ),
    {"I": 5, "II": 6, "III": 7, "IV": 8},
)
