"""The runs a report needs, read from their run directories into one tidy table.

:class:`Sweep` is params.yaml ``sweep`` (plus ``train.runs_dir``): it lists every expected run
(method, buffer size, seed) — the report never globs run directories, so a missing run is a named
error with the command that makes it. :func:`load_results` reads each run's ``metrics.json`` and
``buffer.json`` and the reference predictors' metrics into :class:`Results`:

* ``values``: polars DataFrame, one row per (method, buffer, seed, group, metric) with ``value``
  (FDE in m, MR in %; metric ``fde_avg``, ``fde_bwt``, ``mr_avg``, ``mr_bwt``, ``mr_2m_avg``,
  ``mr_2m_bwt``); Joint has no BWT (no row); reference predictors are methods ``cv``/``ctra`` with
  buffer 0, seed -1 and BWT 0 (they do not learn);
* ``matrices``: (method, buffer, seed) -> {"R_FDE", "R_MR", "R_MR2m"} numpy ``[n, n]`` (NaN where not
  evaluated; MR as fractions);
* ``composition``: polars DataFrame (method, buffer, seed, after, task, slots).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import polars as pl
from pydantic import AfterValidator, BeforeValidator, model_validator

from pipeline.errors import InputError, clip
from pipeline.metric import Metric, summary_names
from pipeline.params import Name, Number, ParamsError, Section, distinct, non_empty, parse, run_dir
from pipeline.tasks import PAPER_STREAM, Stream

#: The memory-free methods that frame Tables II-III (the lower and the upper bound), always run.
BOUNDS: tuple[str, ...] = ("vanilla", "joint")
#: Names in tables and figures of the reference predictors (the methods' come from the registry).
REFERENCE_LABELS: dict[str, str] = {"cv": "CV", "ctra": "CTRA"}
REFERENCE_FILE = Path("reference") / "metrics.json"
#: reports/memory.csv: per run, memory slots per task after each task.
MEMORY_FILE = "memory.csv"
#: Columns of :attr:`Results.values` (reports/runs.csv) and of :attr:`Results.composition` (reports/memory.csv).
VALUES_SCHEMA = {"method": pl.String, "buffer": pl.Int64, "seed": pl.Int64, "group": pl.String, "metric": pl.String,
                 "value": pl.Float64}
MEMORY_SCHEMA = {"method": pl.String, "buffer": pl.Int64, "seed": pl.Int64, "after": pl.String, "task": pl.String,
                 "slots": pl.Int64}
#: The paper's published tables, Table I's counts and headline numbers (ships with the project).
PAPER_FILE = Path("data/paper_results.json")


def load_paper(path: Path = PAPER_FILE) -> dict[str, Any]:
    """data/paper_results.json, checked for the keys the reports read."""
    if not path.is_file():
        raise InputError(f"{path}: the paper's tables are missing (they ship with the project)")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not valid JSON ({str(exc)[:60]})") from None
    missing = [k for k in ("source", "tables", "headline", "table_I_train_samples", "val_cases") if k not in data]
    if missing:
        raise InputError(f"{path}: lacks {', '.join(missing)} (expected the file that ships with the project)")
    return data


class MissingRunError(InputError):
    """An expected run directory is missing or incomplete."""


@dataclass(frozen=True)
class RunKey:
    method: str
    buffer: int
    seed: int

    def describe(self) -> str:
        return f"method {self.method}, seed {self.seed}, buffer {self.buffer}"


_Sizes = Annotated[list[Number(integer=True, low=0)], AfterValidator(non_empty), AfterValidator(distinct)]
_Methods = Annotated[list[Name], BeforeValidator(lambda v: [] if v is None else v), AfterValidator(distinct)]


class SweepParams(Section):
    """params.yaml ``sweep:`` (the registry checks of the method lists are :meth:`Sweep.from_params`'s)."""

    seeds: _Sizes
    main_buffer: Number(integer=True, low=0)  # one of buffer_sizes
    methods: _Methods  # with memory, at every buffer size
    buffer_sizes: _Sizes
    extra_methods: _Methods = []  # with memory, at main_buffer
    memory_free: _Methods  # once per seed (bs0); must hold BOUNDS

    @model_validator(mode="after")
    def _main_in_sizes(self) -> SweepParams:
        if self.main_buffer not in self.buffer_sizes:
            raise ValueError(f"main_buffer ({self.main_buffer}) must be one of buffer_sizes {self.buffer_sizes}")
        return self


@dataclass(frozen=True)
class Sweep:
    """params.yaml ``sweep``: which runs exist and which rows each table has.

    ``methods`` (with memory) run at every buffer size, ``extra_methods`` (with memory) at the main
    one, ``memory_free`` once per seed (run directory ``bs0``): :data:`BOUNDS` frame the tables, any
    other memory-free method is an extra row. ``labels`` names every method (from the registry).
    """

    seeds: tuple[int, ...]
    main_buffer: int
    methods: tuple[str, ...]
    buffer_sizes: tuple[int, ...]
    extra_methods: tuple[str, ...]
    runs_dir: Path
    memory_free: tuple[str, ...] = BOUNDS
    labels: dict[str, str] = field(default_factory=dict)
    metrics: tuple[Metric, ...] = ()  # the declared metrics (pipeline.metric), in order
    stream: Stream = PAPER_STREAM  # params.yaml stream and groups

    @classmethod
    def from_params(cls, params: dict[str, Any], source: str = "params.yaml") -> Sweep:
        sweep = parse(SweepParams, params, "sweep", source)
        seeds, sizes, main = tuple(sweep.seeds), tuple(sweep.buffer_sizes), sweep.main_buffer
        from pipeline.metric import declared
        from pipeline.train.learners import methods as registered  # torch: imported only when params are checked

        known = registered()
        lists = {name: tuple(getattr(sweep, name)) for name in ("methods", "extra_methods", "memory_free")}
        for name, values in lists.items():
            want_memory = name != "memory_free"
            for m in values:
                if m not in known:
                    raise ParamsError(f"{source}: sweep.{name}: {clip(m)} is not a registered method; known: {', '.join(known)}")
                if known[m].memory != want_memory:
                    other = [k for k, spec in known.items() if spec.memory == want_memory]
                    raise ParamsError(
                        f"{source}: sweep.{name}: {m!r} "
                        + ("has no memory: list it in sweep.memory_free (one run per seed; an extra row)" if want_memory
                           else "keeps a memory: list it in sweep.methods or sweep.extra_methods")
                        + f"; sweep.{name} takes: {', '.join(other)}")
        missing = [m for m in BOUNDS if m not in lists["memory_free"]]
        if missing:
            raise ParamsError(f"{source}: sweep.memory_free lacks {', '.join(missing)}: the bounds that frame the tables "
                              f"always run (expected {', '.join(BOUNDS)} and any other memory-free method)")
        if set(lists["methods"]) & set(lists["extra_methods"]):
            raise ParamsError(f"{source}: sweep.methods and sweep.extra_methods share "
                              f"{sorted(set(lists['methods']) & set(lists['extra_methods']))}")
        from pipeline.params import check_runs_dir

        return cls(seeds, main, lists["methods"], sizes, lists["extra_methods"], check_runs_dir(params, source),
                   lists["memory_free"], {name: spec.label for name, spec in known.items()} | REFERENCE_LABELS,
                   declared(), Stream.from_params(params, source))

    def to_json(self) -> dict[str, Any]:
        """The sweep as ``reports/sweep.json`` records it (read back by :meth:`from_json`)."""
        return {"seeds": list(self.seeds), "main_buffer": self.main_buffer, "methods": list(self.methods),
                "buffer_sizes": list(self.buffer_sizes), "extra_methods": list(self.extra_methods),
                "memory_free": list(self.memory_free), "runs_dir": str(self.runs_dir), "labels": dict(self.labels),
                "metrics": [m.to_json() for m in self.metrics], **self.stream.to_json()}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Sweep:
        return cls(tuple(data["seeds"]), data["main_buffer"], tuple(data["methods"]), tuple(data["buffer_sizes"]),
                   tuple(data["extra_methods"]), Path(data["runs_dir"]), tuple(data["memory_free"]),
                   dict(data["labels"]), tuple(Metric.from_json(m) for m in data["metrics"]), Stream.from_json(data))

    @property
    def summary_names(self) -> tuple[str, ...]:
        """Every group summary of the runs (fde_avg, fde_bwt, mr_avg, ...), in declaration order."""
        return summary_names(self.metrics)

    def metric(self, key: str) -> Metric:
        """The declared metric ``key`` (fde, mr, ...)."""
        for m in self.metrics:
            if m.key == key:
                return m
        raise KeyError(f"no metric {key!r}; declared: {', '.join(m.key for m in self.metrics)}")

    def label(self, method: str) -> str:
        """The method's name in tables and figures."""
        return self.labels.get(method, method)

    @property
    def table_methods(self) -> tuple[str, ...]:
        """Rows of Tables II-III above the rule, in order: Vanilla, the replay methods, Joint."""
        return (BOUNDS[0], *self.methods, BOUNDS[1])

    @property
    def extra_rows(self) -> tuple[str, ...]:
        """Rows below the rule: the extra methods with memory, then the memory-free ones other than the bounds."""
        return (*self.extra_methods, *(m for m in self.memory_free if m not in BOUNDS))

    def buffer_of(self, method: str) -> int:
        return 0 if method in self.memory_free else self.main_buffer

    def runs(self) -> list[RunKey]:
        """Every run the reports need, in a stable order."""
        keys = [RunKey(m, 0, s) for m in self.memory_free for s in self.seeds]
        keys += [RunKey(m, b, s) for m in self.methods for b in self.buffer_sizes for s in self.seeds]
        keys += [RunKey(m, self.main_buffer, s) for m in self.extra_methods for s in self.seeds]
        return keys

    def run_dir(self, key: RunKey) -> Path:
        return run_dir(self.runs_dir, key.method, key.buffer, key.seed)


@dataclass
class Results:
    sweep: Sweep
    values: pl.DataFrame
    matrices: dict[RunKey, dict[str, np.ndarray]] = field(default_factory=dict)
    composition: pl.DataFrame | None = None
    reference: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    train_samples: dict[str, int] = field(default_factory=dict)

    def stack(self, method: str, buffer: int, name: str) -> np.ndarray:
        """Matrix ``name`` of every seed of (``method``, ``buffer``): ``[seeds, n, n]`` (NaN where not evaluated)."""
        return np.stack([R[name] for key, R in self.matrices.items() if key.method == method and key.buffer == buffer])


def make_command(run_dir: Path) -> str:
    """How to make the run in ``run_dir``: ``dvc repro <its stage>``, the stage found in DVC's own index
    (the training stage whose outputs lie in that directory)."""
    from pipeline.sweep.stale import SweepError, load_stages

    try:
        specs, _ = load_stages(Path.cwd())
    except (SweepError, ImportError, OSError, ValueError) as exc:
        return f"`dvc repro` (no DVC pipeline found here: {str(exc).splitlines()[0][:80]})"
    except Exception as exc:  # DVC's own errors (a broken dvc.yaml) have no common base we can name lightly
        return f"`dvc repro` (DVC could not read the pipeline: {type(exc).__name__})"
    wanted = Path(run_dir).resolve()
    for spec in specs:
        if (Path.cwd() / spec.run_dir).resolve() == wanted:
            return f"`dvc repro {spec.name}`"
    return (f"a train stage whose outputs are {run_dir}, but dvc.yaml has none (is the method in params.yaml "
            "sweep, and the run directory that of train.runs_dir?)")


def _read_json(path: Path, key: RunKey | None, sweep: Sweep | None = None) -> dict[str, Any]:
    def how() -> str:  # asks DVC's index: only on the error path
        return (f"; make it with {make_command(sweep.run_dir(key))}" if key and sweep else
                "; make it with `dvc repro reference`")

    if not path.is_file():
        what = f"missing run ({key.describe()})" if key else "missing reference predictors' metrics"
        raise MissingRunError(f"{path}: {what}{how()}")
    try:
        data = json.loads(path.read_text(), object_pairs_hook=_unique_keys)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise MissingRunError(f"{path}: not valid JSON ({str(exc)[:60]}){how()}") from None
    except _DuplicateKey as exc:
        raise MissingRunError(f"{path}: key {exc.args[0]!r} appears twice in one object (which one counts?){how()}") from None
    if not isinstance(data, dict):
        raise MissingRunError(f"{path}: expected a JSON object{how()}")
    return data


class _DuplicateKey(ValueError):
    pass


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """A JSON object whose keys are all different (``json`` keeps the last of a repeated key silently)."""
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(k)
        out[k] = v
    return out


def _number(value: Any) -> bool:
    """A JSON number (not a bool, not a string such as "1e3") and finite (not NaN or Infinity)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _matrix(data: dict[str, Any], metric: Metric, path: Path, n: int) -> np.ndarray:
    name = metric.matrix
    rows = data.get(name)
    if not isinstance(rows, list) or len(rows) != n or any(not isinstance(r, list) or len(r) != n for r in rows):
        raise MissingRunError(f"{path}: {name} must be a {n} x {n} matrix")
    for r, row in enumerate(rows):
        for c, v in enumerate(row):
            if v is not None and not _number(v):
                raise MissingRunError(f"{path}: {name}[{r}][{c}] is {clip(v)}; expected a finite number or null "
                                      "(not evaluated)")
            if v is not None and (v < 0 or (metric.upper is not None and v > metric.upper)):
                bound = f"in [0, {metric.upper:g}]" if metric.upper is not None else ">= 0"
                raise MissingRunError(f"{path}: {name}[{r}][{c}] is {v!r}; expected {metric.label} {bound} "
                                      f"({metric.description})")
    return np.array([[np.nan if v is None else float(v) for v in r] for r in rows])


def _check_groups(groups: Any, matrices: dict[str, np.ndarray], path: Path, method: str, names: tuple[str, ...],
                  known: dict[str, int]) -> None:
    """Every group summary is a finite number (or null where undefined) and equals what the run's R matrices
    give (:func:`pipeline.train.metrics.group_summary`): a hand-edited summary or matrix is named. The BWT is
    null for a run mode that learns every task at once (the registry's ``joint``: it has no backward transfer)."""
    from pipeline.train.learners import get_method
    from pipeline.train.metrics import group_summary  # torch: only when runs are read (aggregate)

    joint = get_method(method).joint

    if not isinstance(groups, dict):
        raise MissingRunError(f"{path}: 'groups' is {clip(groups)}; expected a mapping of group summaries")
    with np.errstate(all="ignore"):
        expected = group_summary(matrices, {g: known[g] for g in groups if g in known})
    for group, values in groups.items():
        if group not in known:
            raise MissingRunError(f"{path}: groups.{clip(group)}: not a group (expected {', '.join(known)})")
        if not isinstance(values, dict):
            raise MissingRunError(f"{path}: groups.{group} is {clip(values)}; expected a mapping of metrics")
        for metric, value in values.items():
            where = f"{path}: groups.{group}.{metric}"
            if metric not in names:
                raise MissingRunError(f"{where}: not a metric (expected {', '.join(names)})")
            if value is None:
                if not (joint and metric.endswith("_bwt")) and math.isfinite(expected[group][metric]):
                    raise MissingRunError(f"{where} is null, but the R matrices give {expected[group][metric]:.6g}")
                continue
            if not _number(value):
                raise MissingRunError(f"{where} is {clip(value)}; expected a finite number")
            want = expected[group][metric]
            if not math.isclose(value, want, rel_tol=1e-9, abs_tol=1e-9):
                raise MissingRunError(f"{where} is {value!r}, but the run's R matrices give {want:.6g}: the file was "
                                      "edited or is corrupt; rerun the run")


def _check_buffer(buffer: Any, key: RunKey, path: Path, stream: Stream) -> list[dict]:
    """``after_each_task``: per task, non-negative integer slots summing to at most the buffer size."""
    shorts = set(stream.shorts)
    if not isinstance(buffer, list):
        raise MissingRunError(f"{path}: after_each_task is {clip(buffer)}; expected a list, one entry per task")
    for i, entry in enumerate(buffer):
        slots = entry.get("slots") if isinstance(entry, dict) else None
        if not isinstance(slots, dict) or entry.get("after") not in shorts or set(slots) - shorts:
            raise MissingRunError(f"{path}: after_each_task[{i}] must hold 'after' (a task) and 'slots' "
                                  f"{{task: count}} over the tasks {', '.join(stream.shorts)}")
        bad = [t for t, v in slots.items() if not isinstance(v, int) or isinstance(v, bool) or v < 0]
        if bad:
            raise MissingRunError(f"{path}: after_each_task[{i}].slots.{bad[0]} is {clip(slots[bad[0]])}; expected "
                                  "a count >= 0")
        if key.buffer and sum(slots.values()) > key.buffer:
            raise MissingRunError(f"{path}: after_each_task[{i}] holds {sum(slots.values())} slots, more than the "
                                  f"buffer size {key.buffer}")
    return buffer


def load_run(sweep: Sweep, key: RunKey) -> tuple[dict[str, np.ndarray], dict[str, dict[str, float | None]], list[dict]]:
    """R matrices, group summaries and buffer composition of one complete run (error if incomplete)."""
    path = sweep.run_dir(key) / "metrics.json"
    data = _read_json(path, key, sweep)
    for name, expected in (("method", key.method), ("seed", key.seed)):
        if data.get(name) != expected:
            raise MissingRunError(f"{path}: holds {name} {data.get(name)!r}, expected {expected!r} ({key.describe()})")
    stream = sweep.stream
    if data.get("tasks") != list(stream.shorts):
        raise MissingRunError(f"{path}: trained on the tasks {clip(data.get('tasks'))}, but the stream is "
                              f"{', '.join(stream.shorts)} (params.yaml stream); rerun it with "
                              f"{make_command(sweep.run_dir(key))}")
    missing = sorted(set(stream.groups) - set(data.get("groups", {})))
    if missing:
        done = len(data.get("rows_done", []))
        raise MissingRunError(
            f"{path}: incomplete run ({key.describe()}): {done} of {len(stream)} tasks done, groups {', '.join(missing)} "
            f"missing; finish it with {make_command(sweep.run_dir(key))}"
        )
    matrices = {m.matrix: _matrix(data, m, path, len(stream)) for m in sweep.metrics}
    _check_groups(data["groups"], matrices, path, key.method, sweep.summary_names, stream.groups)
    buffer_path = sweep.run_dir(key) / "buffer.json"
    buffer = _check_buffer(_read_json(buffer_path, key, sweep).get("after_each_task", []), key, buffer_path, stream)
    return matrices, data["groups"], buffer


def load_results(sweep: Sweep) -> Results:
    """Every run of ``sweep`` and the reference predictors (``<runs_dir>/reference/metrics.json``)."""
    rows: list[dict[str, Any]] = []
    comp: list[dict[str, Any]] = []
    matrices: dict[RunKey, dict[str, np.ndarray]] = {}
    for key in sweep.runs():
        R, groups, buffer = load_run(sweep, key)
        matrices[key] = R
        for group, values in groups.items():
            for metric in sweep.summary_names:
                value = values.get(metric)
                if value is not None:
                    rows.append({"method": key.method, "buffer": key.buffer, "seed": key.seed, "group": group,
                                 "metric": metric, "value": float(value)})
        for entry in buffer:
            for task, slots in entry["slots"].items():
                comp.append({"method": key.method, "buffer": key.buffer, "seed": key.seed,
                             "after": entry["after"], "task": task, "slots": int(slots)})
    ref_path = sweep.runs_dir / REFERENCE_FILE
    ref = _read_json(ref_path, None)
    reference = ref.get("predictors", {})
    if not isinstance(reference, dict):
        raise MissingRunError(f"{ref_path}: 'predictors' is {clip(reference)}; expected a mapping")
    for name, per_task in reference.items():
        shorts = list(sweep.stream.shorts)
        if not isinstance(per_task, dict) or set(per_task) != set(shorts):
            raise MissingRunError(f"{ref_path}: predictor {name} must hold the tasks {', '.join(shorts)}")
        for t in shorts:
            for k in (m.key for m in sweep.metrics):
                v = per_task[t].get(k) if isinstance(per_task[t], dict) else None
                if not _number(v) or v < 0:
                    raise MissingRunError(f"{ref_path}: predictors.{name}.{t}.{k} is {clip(v)}; expected a finite "
                                          "number >= 0")
        for group, n in sweep.stream.groups.items():
            tasks = shorts[:n]
            for m in sweep.metrics:
                avg = float(np.mean([per_task[t][m.key] for t in tasks])) * m.scale
                for summary, value in zip(m.summaries, (avg, 0.0)):
                    rows.append({"method": name, "buffer": 0, "seed": -1, "group": group, "metric": summary,
                                 "value": value})
    counts = ref.get("train_samples", {})
    if not isinstance(counts, dict) or any(not isinstance(v, int) or isinstance(v, bool) or v < 0 for v in counts.values()):
        raise MissingRunError(f"{ref_path}: 'train_samples' must map each task to a count >= 0")
    return Results(sweep, pl.DataFrame(rows, schema=VALUES_SCHEMA), matrices, pl.DataFrame(comp, schema=MEMORY_SCHEMA), reference,
                   counts)
