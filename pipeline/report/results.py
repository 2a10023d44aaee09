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
from typing import Any

import numpy as np
import polars as pl

from pipeline.errors import InputError, clip
from pipeline.params import ParamsError, check_keys, get
from pipeline.tasks import GROUPS, TASKS

#: Methods without memory: one run per seed, run directory ``bs0``.
MEMORY_FREE_RUNS: tuple[str, ...] = ("vanilla", "joint")
#: Names in tables and figures.
LABELS: dict[str, str] = {
    "vanilla": "Vanilla", "er": "ER", "der": "DER", "derpp": "DER++", "gss": "GSS", "agem": "A-GEM", "h2c": "H2C",
    "h2c_sp_only": "H2C (M_sp only)", "h2c_cp_only": "H2C (M_cp only)", "joint": "Joint", "cv": "CV", "ctra": "CTRA",
}
METRICS: tuple[str, ...] = ("fde_avg", "fde_bwt", "mr_avg", "mr_bwt", "mr_2m_avg", "mr_2m_bwt")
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

    @property
    def stage(self) -> str:
        """The DVC stage that makes this run (dvc.yaml's matrix names)."""
        if self.method in MEMORY_FREE_RUNS:
            return f"train-nomem@{self.method}-{self.seed}"
        return f"train@{self.method}-{self.buffer}-{self.seed}"

    def describe(self) -> str:
        return f"method {self.method}, seed {self.seed}, buffer {self.buffer}"


@dataclass(frozen=True)
class Sweep:
    """params.yaml ``sweep``: which runs exist and which rows each table has."""

    seeds: tuple[int, ...]
    main_buffer: int
    methods: tuple[str, ...]
    buffer_sizes: tuple[int, ...]
    extra_methods: tuple[str, ...]
    runs_dir: Path

    @classmethod
    def from_params(cls, params: dict[str, Any]) -> Sweep:
        check_keys(get(params, "sweep"), ("seeds", "main_buffer", "methods", "buffer_sizes", "extra_methods"), "sweep")
        seeds = tuple(get(params, "sweep.seeds"))
        sizes = tuple(get(params, "sweep.buffer_sizes"))
        main = get(params, "sweep.main_buffer")
        for name, values in (("seeds", seeds), ("buffer_sizes", sizes)):
            if not values or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in values):
                raise ParamsError(f"params.yaml: sweep.{name} must be a non-empty list of non-negative integers, got {list(values)!r}")
            if len(set(values)) != len(values):
                raise ParamsError(f"params.yaml: sweep.{name} lists a value twice: {list(values)!r}")
        if main not in sizes:
            raise ParamsError(f"params.yaml: sweep.main_buffer ({main!r}) must be one of sweep.buffer_sizes {list(sizes)}")
        from pipeline.train.learners import SETTINGS  # torch: imported only when params are checked

        methods, extra = tuple(get(params, "sweep.methods")), tuple(get(params, "sweep.extra_methods") or ())
        for name, values in (("methods", methods), ("extra_methods", extra)):
            if len(set(values)) != len(values):
                twice = sorted({m for m in values if values.count(m) > 1})
                raise ParamsError(f"params.yaml: sweep.{name} lists {', '.join(map(str, twice))} twice: {list(values)!r}")
            for m in values:
                if m not in SETTINGS or m in MEMORY_FREE_RUNS:
                    replay = [k for k in SETTINGS if k not in MEMORY_FREE_RUNS]
                    raise ParamsError(
                        f"params.yaml: sweep.{name}: {m!r} is not a replay method (one of {', '.join(replay)}; "
                        "vanilla and joint always run)"
                    )
        if set(methods) & set(extra):
            raise ParamsError(f"params.yaml: sweep.methods and sweep.extra_methods share {sorted(set(methods) & set(extra))}")
        from pipeline.params import check_runs_dir

        return cls(seeds, main, methods, sizes, extra, check_runs_dir(params))

    def to_json(self) -> dict[str, Any]:
        """The sweep as ``reports/sweep.json`` records it (read back by :meth:`from_json`)."""
        return {"seeds": list(self.seeds), "main_buffer": self.main_buffer, "methods": list(self.methods),
                "buffer_sizes": list(self.buffer_sizes), "extra_methods": list(self.extra_methods),
                "runs_dir": str(self.runs_dir)}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Sweep:
        return cls(tuple(data["seeds"]), data["main_buffer"], tuple(data["methods"]), tuple(data["buffer_sizes"]),
                   tuple(data["extra_methods"]), Path(data["runs_dir"]))

    @property
    def table_methods(self) -> tuple[str, ...]:
        """Rows of Tables II-III above the rule, in order: Vanilla, the replay methods, Joint."""
        return ("vanilla", *self.methods, "joint")

    def buffer_of(self, method: str) -> int:
        return 0 if method in MEMORY_FREE_RUNS else self.main_buffer

    def runs(self) -> list[RunKey]:
        """Every run the reports need, in a stable order."""
        keys = [RunKey(m, 0, s) for m in MEMORY_FREE_RUNS for s in self.seeds]
        keys += [RunKey(m, b, s) for m in self.methods for b in self.buffer_sizes for s in self.seeds]
        keys += [RunKey(m, self.main_buffer, s) for m in self.extra_methods for s in self.seeds]
        return keys

    def run_dir(self, key: RunKey) -> Path:
        return self.runs_dir / key.method / f"bs{key.buffer}" / f"seed{key.seed}"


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


def _read_json(path: Path, key: RunKey | None) -> dict[str, Any]:
    how = f"; make it with `dvc repro {key.stage}`" if key else "; make it with `dvc repro reference`"
    if not path.is_file():
        what = f"missing run ({key.describe()})" if key else "missing reference predictors' metrics"
        raise MissingRunError(f"{path}: {what}{how}")
    try:
        data = json.loads(path.read_text(), object_pairs_hook=_unique_keys)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise MissingRunError(f"{path}: not valid JSON ({str(exc)[:60]}){how}") from None
    except _DuplicateKey as exc:
        raise MissingRunError(f"{path}: key {exc.args[0]!r} appears twice in one object (which one counts?){how}") from None
    if not isinstance(data, dict):
        raise MissingRunError(f"{path}: expected a JSON object{how}")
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


def _matrix(data: dict[str, Any], name: str, path: Path) -> np.ndarray:
    rows = data.get(name)
    n = len(TASKS)
    if not isinstance(rows, list) or len(rows) != n or any(not isinstance(r, list) or len(r) != n for r in rows):
        raise MissingRunError(f"{path}: {name} must be a {n} x {n} matrix")
    for r, row in enumerate(rows):
        for c, v in enumerate(row):
            if v is not None and not _number(v):
                raise MissingRunError(f"{path}: {name}[{r}][{c}] is {clip(v)}; expected a finite number or null "
                                      "(not evaluated)")
            if v is not None and (v < 0 or (name != "R_FDE" and v > 1)):
                expected = "an error (>= 0, m)" if name == "R_FDE" else "a miss rate (a fraction in [0, 1])"
                raise MissingRunError(f"{path}: {name}[{r}][{c}] is {v!r}; expected {expected}")
    return np.array([[np.nan if v is None else float(v) for v in r] for r in rows])


def _check_groups(groups: Any, matrices: dict[str, np.ndarray], path: Path, method: str) -> None:
    """Every group summary is a finite number (or null where undefined) and equals what the run's R matrices
    give (:func:`pipeline.train.metrics.group_summary`): a hand-edited summary or matrix is named. Joint's BWT is
    null (Joint learns every task at once: it has no backward transfer)."""
    from pipeline.train.metrics import group_summary  # torch: only when runs are read (aggregate)

    if not isinstance(groups, dict):
        raise MissingRunError(f"{path}: 'groups' is {clip(groups)}; expected a mapping of group summaries")
    with np.errstate(all="ignore"):
        expected = group_summary(matrices["R_FDE"], matrices["R_MR"], {g: GROUPS[g] for g in groups if g in GROUPS},
                                 matrices["R_MR2m"])
    for group, values in groups.items():
        if group not in GROUPS:
            raise MissingRunError(f"{path}: groups.{clip(group)}: not a group (expected {', '.join(GROUPS)})")
        if not isinstance(values, dict):
            raise MissingRunError(f"{path}: groups.{group} is {clip(values)}; expected a mapping of metrics")
        for metric, value in values.items():
            where = f"{path}: groups.{group}.{metric}"
            if metric not in METRICS:
                raise MissingRunError(f"{where}: not a metric (expected {', '.join(METRICS)})")
            if value is None:
                if not (method == "joint" and metric.endswith("_bwt")) and math.isfinite(expected[group][metric]):
                    raise MissingRunError(f"{where} is null, but the R matrices give {expected[group][metric]:.6g}")
                continue
            if not _number(value):
                raise MissingRunError(f"{where} is {clip(value)}; expected a finite number")
            want = expected[group][metric]
            if not math.isclose(value, want, rel_tol=1e-9, abs_tol=1e-9):
                raise MissingRunError(f"{where} is {value!r}, but the run's R matrices give {want:.6g}: the file was "
                                      "edited or is corrupt; rerun the run")


def _check_buffer(buffer: Any, key: RunKey, path: Path) -> list[dict]:
    """``after_each_task``: per task, non-negative integer slots summing to at most the buffer size."""
    shorts = {t.short for t in TASKS}
    if not isinstance(buffer, list):
        raise MissingRunError(f"{path}: after_each_task is {clip(buffer)}; expected a list, one entry per task")
    for i, entry in enumerate(buffer):
        slots = entry.get("slots") if isinstance(entry, dict) else None
        if not isinstance(slots, dict) or entry.get("after") not in shorts or set(slots) - shorts:
            raise MissingRunError(f"{path}: after_each_task[{i}] must hold 'after' (a task) and 'slots' "
                                  f"{{task: count}} over the tasks {', '.join(t.short for t in TASKS)}")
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
    data = _read_json(path, key)
    for name, expected in (("method", key.method), ("seed", key.seed)):
        if data.get(name) != expected:
            raise MissingRunError(f"{path}: holds {name} {data.get(name)!r}, expected {expected!r} ({key.describe()})")
    missing = sorted(set(GROUPS) - set(data.get("groups", {})))
    if missing:
        done = len(data.get("rows_done", []))
        raise MissingRunError(
            f"{path}: incomplete run ({key.describe()}): {done} of {len(TASKS)} tasks done, groups {', '.join(missing)} "
            f"missing; finish it with `dvc repro {key.stage}`"
        )
    matrices = {name: _matrix(data, name, path) for name in ("R_FDE", "R_MR", "R_MR2m")}
    _check_groups(data["groups"], matrices, path, key.method)
    buffer_path = sweep.run_dir(key) / "buffer.json"
    buffer = _check_buffer(_read_json(buffer_path, key).get("after_each_task", []), key, buffer_path)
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
            for metric in METRICS:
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
        shorts = [t.short for t in TASKS]
        if not isinstance(per_task, dict) or set(per_task) != set(shorts):
            raise MissingRunError(f"{ref_path}: predictor {name} must hold the tasks {', '.join(shorts)}")
        for t in shorts:
            for k in ("fde", "mr", "mr_2m"):
                v = per_task[t].get(k) if isinstance(per_task[t], dict) else None
                if not _number(v) or v < 0:
                    raise MissingRunError(f"{ref_path}: predictors.{name}.{t}.{k} is {clip(v)}; expected a finite "
                                          "number >= 0")
        for group, n in GROUPS.items():
            tasks = shorts[:n]
            for metric, key, scale in (("fde", "fde", 1.0), ("mr", "mr", 100.0), ("mr_2m", "mr_2m", 100.0)):
                avg = float(np.mean([per_task[t][key] for t in tasks])) * scale
                for suffix, value in (("avg", avg), ("bwt", 0.0)):
                    rows.append({"method": name, "buffer": 0, "seed": -1, "group": group,
                                 "metric": f"{metric}_{suffix}", "value": value})
    counts = ref.get("train_samples", {})
    if not isinstance(counts, dict) or any(not isinstance(v, int) or isinstance(v, bool) or v < 0 for v in counts.values()):
        raise MissingRunError(f"{ref_path}: 'train_samples' must map each task to a count >= 0")
    return Results(sweep, pl.DataFrame(rows, schema=VALUES_SCHEMA), matrices, pl.DataFrame(comp, schema=MEMORY_SCHEMA), reference,
                   counts)
