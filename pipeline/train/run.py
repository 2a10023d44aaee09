"""One run: a (method, seed, buffer size) over the task stream T1..Tn, checkpointed after every task.

Protocol (paper): Adam, one pass per task (``epochs_per_task``), batches of ``batch_size``;
after task c the model is evaluated on the test sets (val split) of tasks 1..c, filling row c
of the result matrix of every declared metric (:mod:`pipeline.metric`: ``R_FDE``, ``R_MR``, the
paper's box miss rate, and ``R_MR2m``, the public code's 2 m miss rate). Groups I-IV are prefixes of the stream, so one sequential run yields all four.

Randomness, so that groups are prefixes of one run and a resumed run equals an uninterrupted
one: every stream is seeded from ``(seed, purpose, index)`` through numpy's ``SeedSequence``:

* model initialisation: ``(seed, MODEL)`` only (torch's global RNG is seeded, the model is
  built on the CPU, then moved to the device);
* the learner's generator (replay draws, buffer decisions): ``(seed, LEARNER)``;
* the order of task i: ``(seed, SHUFFLE, i)`` only; Joint's group of N tasks: ``(seed, JOINT, N)``.

Sample ids: train row r of task i gets ``i * ID_STRIDE + r``, test row r gets
``i * ID_STRIDE + TEST_OFFSET + r``; the run maps ids back to tasks (``id // ID_STRIDE``) to
report the buffer composition; learners never decode them and never see a task id (A-GEM's
``end_task`` receives the task's training data, not its index).

Joint (``method="joint"``) is a run mode: for each group size N (the groups of
run's groups (params ``groups``) that fit in the stream, plus the full stream), a fresh Vanilla
learner (same seeded initialisation) makes one pass over the shuffled union of tasks 1..N's
training sets and is evaluated on their N test sets; only row N of the matrices is filled
(other rows are ``null`` in metrics.json), and Joint's BWT is ``null`` (it learns each group's tasks at once; with
groups of one task each its rows would all be filled, and a BWT from them would mean nothing).

Run directory (``runs/<method>/bs<buffer>/seed<seed>/`` by default), all files atomic:

* ``metrics.json`` (at the start and after each task): the R matrices (``null`` where not evaluated) and the per-group summaries
  of :func:`pipeline.train.metrics.group_summary` for the groups completed so far;
* ``buffer.json``: after each task, how many memory slots hold samples of each task;
* ``run.json``: the params used and the environment the numbers depend on (:func:`environment`);
* ``timing.json``: wall time per task, the process's CPU times and page faults, the commit and the
  CPU it ran on (committed, but no stage
  declares it: it differs between identical runs, so DVC must not hash it);
* ``snapshots/model_T<k>.pt``: the model's weights after row k (1-based) of the matrices, for
  each k of the ``snapshots`` argument (params ``train.snapshots``; the case-study figure's);
* ``checkpoint.pt``: model, optimiser, learner buffers and generator, torch RNG states, R so
  far, the tasks done, the snapshot weights kept so far. A run restarted on the same directory
  resumes after its last checkpoint and ends with exactly the numbers of an uninterrupted run
  (on the CPU), its snapshots included: ``dvc repro`` deletes a stage's outputs (the
  ``snapshots/`` folder) before it reruns a killed run, so a resume rewrites the earlier
  snapshots from the checkpoint (the same bytes), and a run that starts from task 1 first
  clears ``snapshots/`` of another configuration's files.
"""
from __future__ import annotations

import contextlib
import io
import math
import os
import platform
import resource
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.progress import Progress
from torch import Tensor, nn

from h2c.interface import Batch, Learner, LossFn, batch_size, concat, select
from pipeline.metric import declared
from pipeline.train import metrics
from pipeline.errors import InputError, cut
from pipeline.io import atomic_path, write_json
from pipeline.train.learners import get_method, make_learner
from pipeline.data.loader import SampleFileError, load_samples
from pipeline.train.model import resolve_device, task_loss
from pipeline.params import Name, Number, ParamsError, PathStr, Section, get, parse
from pipeline.progress import progress_bar
from pipeline.runenv import pinned_settings
from pipeline.tasks import PAPER_STREAM, Stream, Task

#: Sample-id stride per task (train row r of task i: ``i * ID_STRIDE + r``).
ID_STRIDE = 10_000_000
#: Offset of the test rows inside a task's id range.
TEST_OFFSET = ID_STRIDE // 2
CHECKPOINT = "checkpoint.pt"
#: Per-run wall times and provenance: committed, not a DVC output (it varies between identical runs).
TIMING = "timing.json"
_CHECKPOINT_KEYS = ("identity", "units", "learner", "torch_rng", "cuda_rng", "R", "wall_time_s", "composition")
#: Model weights after row k (1-based) is filled: ``snapshots/model_T<k>.pt`` (state dict, weights_only loadable).
SNAPSHOT_DIR = "snapshots"


class StaleCheckpointError(InputError):
    """The run directory's checkpoint was written by a different run configuration."""

# Purposes of the derived seeds.
_MODEL, _LEARNER, _SHUFFLE, _JOINT = 0, 1, 2, 3


class TrainParams(Section):
    """params.yaml ``train:``: the protocol, the run directory root, the snapshot rows."""

    runs_dir: PathStr  # <runs_dir>/<method>/bs<buffer>/seed<seed>/ (inside the project: check_runs_dir)
    lr: Number(low=0.0, low_open=True, high=1.0)  # Adam's learning rate
    batch_size: Number(integer=True, low=1)  # samples per step
    epochs_per_task: Number(integer=True, low=1)
    device: Name  # auto | cpu | cuda[:i] (checked usable: check_device)
    eval_batch_size: Number(integer=True, low=1)
    snapshots: list[Number(integer=True, low=1)] = []  # task counts after which the weights are kept (<= the stream's; none when absent)
    # more threads than CPUs: spin-waits, or a MemoryError for thousands
    threads: Number(integer=True, low=1, high=os.cpu_count() or 1)


@dataclass(frozen=True)
class TrainConfig:
    """The training protocol (params.yaml ``train:``) and one method's settings (``methods.<method>:``).

    ``settings`` holds exactly the settings the method declares (:mod:`pipeline.train.learners.registry`),
    so that editing one method's entry changes only that method's runs.
    """

    lr: float
    batch_size: int
    epochs_per_task: int
    device: str
    eval_batch_size: int
    threads: int
    settings: dict[str, float | int] = field(default_factory=dict)

    @classmethod
    def from_params(cls, params: dict[str, Any], method: str, source: str = "params.yaml") -> TrainConfig:
        """The protocol from ``train.*`` and ``method``'s settings from ``methods.<method>.*``.

        A bad key is a :class:`ParamsError` naming ``source`` and the key (:class:`TrainParams`, the method's
        :attr:`~pipeline.train.learners.registry.Method.settings_model`; ``train.device`` must be a device this
        torch can use).
        """
        try:
            spec = get_method(method)
        except ValueError as exc:
            raise ParamsError(f"{source}: {exc}") from None
        train = parse(TrainParams, params, "train", source)
        check_device(train.device, source)
        methods = params.get("methods")
        entry = methods.get(method) if isinstance(methods, dict) else None
        if entry is None and spec.settings:
            get(params, f"methods.{method}", source)  # raises: missing key
        return cls(train.lr, train.batch_size, train.epochs_per_task, train.device, train.eval_batch_size,
                   train.threads, spec.parse_settings(entry, source))


def check_device(name: Any, source: str = "params.yaml") -> torch.device:
    """The torch device ``train.device`` names (auto, cpu, cuda[:i]), checked usable by this torch."""
    try:
        device = resolve_device(str(name))
    except (RuntimeError, ValueError, TypeError):
        raise ParamsError(f"{source}: train.device {name!r} is not a device (auto, cpu, cuda[:i])") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            why = "this torch is built without CUDA" if torch.version.cuda is None else "no CUDA GPU is visible"
            raise ParamsError(f"{source}: train.device is {name!r} but {why} (torch {torch.__version__}); "
                              "use 'auto' or 'cpu'")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ParamsError(f"{source}: train.device is {name!r} but only {torch.cuda.device_count()} CUDA "
                              f"device(s) are visible (cuda:0..cuda:{torch.cuda.device_count() - 1})")
    return device


def save_tensors(obj: Any, path: Path) -> None:
    """``torch.save`` of ``obj`` to ``path``, atomically. Serialised in memory first: ``torch.save`` names
    the archive after the file it writes, and the temporary name is random (the bytes would differ)."""
    data = io.BytesIO()
    torch.save(obj, data)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data.getvalue())


@dataclass
class TaskData:
    """One task of the stream: its training set and its test set (val split), CPU tensors with sample ids."""

    task: Task
    train: Batch
    test: Batch
    sources: tuple[dict[str, Any], ...] = ()  # fingerprints of the sample files read (pipeline.data.loader.fingerprint)


def check_method(method: str, buffer_size: int) -> None:
    """Clear errors before any data is loaded: unknown method, or no memory for a replay method."""
    if get_method(method).memory and buffer_size <= 0:
        raise ValueError(f"method {method!r} replays a memory: buffer size must be positive, got {buffer_size}")


def with_sample_ids(tensors: Batch, task_index: int, offset: int = 0) -> Batch:
    """``tensors`` with ``sample_id`` = ``task_index * ID_STRIDE + offset + row``."""
    n = batch_size(tensors)
    if n > TEST_OFFSET:
        raise InputError(f"task T{task_index + 1}: {n} samples exceed the id range of a task")
    ids = task_index * ID_STRIDE + offset + torch.arange(n, dtype=torch.long)
    return {**tensors, "sample_id": ids}


def task_of(sample_ids: Tensor) -> Tensor:
    """The task index of each sample id (the run's id -> task mapping)."""
    return sample_ids // ID_STRIDE


def load_stream(samples_dir: Path, tasks: Stream, n_tasks: int | None = None) -> list[TaskData]:
    """Tasks T1..T``n_tasks`` (default: all) of ``tasks``: ``<samples_dir>/{train,val}/<SCENARIO>.parquet``."""
    n_tasks = len(tasks) if n_tasks is None else n_tasks
    if not 1 <= n_tasks <= len(tasks):
        raise ValueError(f"number of tasks must be in 1..{len(tasks)}, got {n_tasks}")
    stream = []
    first = None  # (path, shapes) of the first file: every task's samples must have the same shapes
    for task in tasks.tasks[:n_tasks]:
        splits, sources = {}, []
        for split in ("train", "val"):
            path = Path(samples_dir) / split / f"{task.scenario}.parquet"
            loaded = load_samples(path, scenario=task.scenario, split=split)
            if first is None:
                first = (path, loaded.shapes)
            elif loaded.shapes != first[1]:
                raise SampleFileError(
                    f"{path}: shapes {loaded.shapes.to_json()} differ from {first[0]}'s {first[1].to_json()} "
                    "(preprocessed with other preprocess params?); re-run `dvc repro preprocess` for every scenario"
                )
            splits[split] = loaded.tensors
            sources.extend(loaded.sources)
        stream.append(
            TaskData(task, with_sample_ids(splits["train"], task.index), with_sample_ids(splits["val"], task.index, TEST_OFFSET),
                     tuple(sources))
        )
    return stream


def derive_seed(seed: int, purpose: int, index: int = 0) -> int:
    """A 63-bit seed that depends only on ``(seed, purpose, index)``."""
    return int(np.random.SeedSequence([seed, purpose, index]).generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def _set_deterministic_algorithms(mode: bool, warn_only: bool) -> None:
    """``torch.use_deterministic_algorithms(mode, warn_only=warn_only)`` without its import of Inductor's config, a
    compiler that no run uses: 0.7 s of a training process and 3.5 s of ``aggregate`` (neither loads TorchDynamo:
    the learners' Adam is ``h2c.optim.Adam``). The flag it sets is the same; Inductor's copy is set too when a
    caller has already imported Inductor."""
    inductor = sys.modules.get("torch._inductor.config")
    if inductor is not None:
        inductor.deterministic = mode
    torch._C._set_deterministic_algorithms(mode, warn_only=warn_only)


@contextlib.contextmanager
def deterministic(threads: int) -> Iterator[None]:
    """Deterministic kernels where torch has them, a fixed CPU thread count (float reductions depend on it)
    and no oneDNN on the CPU for the duration of the block; the previous settings are restored afterwards.

    oneDNN's convolutions choose their blocking from the CPU's cache sizes, so their sums may run in another
    order on another CPU at the same ISA; without oneDNN, torch convolves by im2col and MKL's GEMM, which
    :mod:`pipeline.runenv` pins to MKL's cross-vendor branch (``MKL_CBWR=COMPATIBLE``)."""
    previous = (torch.get_num_threads(), torch.are_deterministic_algorithms_enabled(),
                torch.is_deterministic_algorithms_warn_only_enabled(), torch.backends.mkldnn.enabled)
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    _set_deterministic_algorithms(True, warn_only=True)
    torch.set_num_threads(threads)
    torch.backends.mkldnn.enabled = False  # (torch.backends.mkldnn.flags() warns about TF32 on Intel GPUs)
    try:
        yield
    finally:
        torch.backends.mkldnn.enabled = previous[3]
        torch.set_num_threads(previous[0])
        _set_deterministic_algorithms(previous[1], warn_only=previous[2])


@dataclass(frozen=True)
class _Unit:
    """One train-then-evaluate step of a run: train on ``train_tasks``, fill row ``row``."""

    row: int
    train_tasks: tuple[int, ...]
    shuffle_seed: int
    fresh: bool  # Joint: start from a freshly initialised model
    label: str  # "T3 LN" (a task) or "T1-T5" (Joint's group)


def _units(method: str, seed: int, stream: list[TaskData], groups: dict[str, int]) -> list[_Unit]:
    n_tasks = len(stream)
    if not get_method(method).joint:
        return [_Unit(i, (i,), derive_seed(seed, _SHUFFLE, i), False, f"T{i + 1} {stream[i].task.short}")
                for i in range(n_tasks)]
    sizes = sorted({n for n in groups.values() if n <= n_tasks} | {n_tasks})
    return [_Unit(n - 1, tuple(range(n)), derive_seed(seed, _JOINT, n), True, f"T1-T{n}") for n in sizes]


def environment(device: torch.device) -> dict[str, Any]:
    """What the numbers depend on (recorded in ``run.json``, hashed by DVC): versions, device, threads,
    the pinned numeric settings of :mod:`pipeline.runenv` and the code path torch's CPU kernels take.
    Nothing that varies between identical runs or machines of one kind (no host, CPU model, commit, time)."""
    versions = {}
    for package in ("torch", "numpy", "polars", "pyarrow", "lanelet2"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = None
    return {
        "python": platform.python_version(),
        **versions,
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
        "torch_threads": torch.get_num_threads(),
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "onednn": bool(torch.backends.mkldnn.enabled),  # False inside deterministic()
        "pinned": pinned_settings(),
    }


def provenance() -> dict[str, Any]:
    """Where and from which commit a run ran (``timing.json``, not hashed: it differs between machines)."""
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True, cwd=Path(__file__).parent
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = None
    cpu = None
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), None)
    return {"git_commit": commit, "machine": platform.machine(), "cpu": cpu or platform.processor() or None}


def process_times() -> dict[str, float]:
    """This process's CPU time so far (user, system, s), minor page faults and peak memory (MiB); a
    resumed run counts from its resume. The sweep's benchmark reads them: system time above ~10 % of
    the CPU time means the allocator returns memory to the kernel after every step."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return {"user_s": round(usage.ru_utime, 2), "system_s": round(usage.ru_stime, 2),
            "minor_faults": usage.ru_minflt, "max_rss_mib": round(usage.ru_maxrss / 1024, 1)}


def _to_device(obj: Any, device: torch.device) -> Any:
    """Tensors of a loaded checkpoint onto ``device``, except generator states (CPU byte tensors)."""
    if isinstance(obj, Tensor):
        return obj.to(device)
    if isinstance(obj, dict):
        return {k: v if k in ("generator", "torch_rng", "cuda_rng") else _to_device(v, device) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_to_device(v, device) for v in obj]
    return obj


def _number(value: float) -> float | None:
    """JSON has no NaN: not-evaluated entries (and Joint's BWT) become ``null``."""
    return None if np.isnan(value) else float(value)


def _matrix_json(matrix: Tensor) -> list[list[float | None]]:
    return [[_number(v) for v in row] for row in matrix.tolist()]


class NonFiniteError(ValueError):
    """A NaN/inf loss or metric: the run stops (naming task, step and samples) instead of writing it."""


def _ids_text(ids: Tensor, limit: int = 8) -> str:
    values = [int(v) for v in ids.reshape(-1)[:limit].tolist()]
    more = f" and {ids.numel() - limit} more" if ids.numel() > limit else ""
    return ", ".join(map(str, values)) + more


def _non_finite_samples(model: nn.Module, test: Batch, eval_batch: int, device: torch.device) -> Tensor:
    """Sample ids of ``test`` whose predicted endpoints or FDE are not finite (error path only)."""
    found = []
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            for s in range(0, batch_size(test), eval_batch):
                batch = {k: v[s : s + eval_batch].to(device) for k, v in test.items()}
                err = metrics.fde(metrics.decode_endpoints(model(batch)), batch["target"])
                found.append(batch["sample_id"][~torch.isfinite(err)].cpu())
    finally:
        model.train(was_training)
    return torch.cat(found) if found else torch.zeros(0, dtype=torch.long)


class Run:
    """A run of ``method`` with ``seed`` and ``buffer_size`` over ``stream``, written to ``out_dir``.

    ``model_factory`` builds the (untrained) predictor on the CPU; it is called after torch's
    global RNG has been seeded from ``seed``. ``params`` is recorded in run.json and, with the
    rest of the configuration, identifies the run: resuming from a checkpoint written with a
    different configuration is an error. ``groups`` (params ``groups``; default: the paper's I-IV)
    are the prefixes summarised in metrics.json (and Joint's training sets).
    """

    def __init__(
        self,
        method: str,
        seed: int,
        buffer_size: int,
        stream: list[TaskData],
        cfg: TrainConfig,
        out_dir: Path,
        model_factory: Callable[[], nn.Module],
        *,
        loss_fn: LossFn = task_loss,
        params: dict[str, Any] | None = None,
        progress: bool = True,
        snapshots: tuple[int, ...] = (),
        groups: dict[str, int] | None = None,
    ) -> None:
        check_method(method, buffer_size)
        if not stream:
            raise ValueError("empty task stream")
        self.method, self.seed, self.buffer_size = method, seed, buffer_size
        self.stream, self.cfg, self.out_dir = stream, cfg, Path(out_dir)
        self.model_factory, self.loss_fn = model_factory, loss_fn
        self.params = params or {}
        self.show_progress = progress
        self.snapshots = frozenset(snapshots)
        self.groups = dict(groups if groups is not None else PAPER_STREAM.groups)
        self.device = check_device(cfg.device)
        #: result matrix name in metrics.json -> metric key of :func:`pipeline.train.metrics.evaluate`
        self.matrices = {m.matrix: m.key for m in declared()}
        self.n = len(stream)
        self.units = _units(method, seed, stream, self.groups)
        self.identity = {
            "method": method,
            "seed": seed,
            "buffer_size": buffer_size,
            "train": asdict(cfg),
            "params": self.params,
            "groups": self.groups,
            # what the run reads, per task: each sample file's producing params hash, size and content digest
            "data": [[dict(src) for src in t.sources] for t in stream],
        }

    # -- state ----------------------------------------------------------------------------------
    def _fresh_learner(self) -> Learner:
        torch.manual_seed(derive_seed(self.seed, _MODEL))
        model = self.model_factory().to(self.device)
        generator = torch.Generator().manual_seed(derive_seed(self.seed, _LEARNER))
        return make_learner(self.method, model, self.loss_fn, lr=self.cfg.lr, generator=generator,
                            buffer_size=self.buffer_size, settings=dict(self.cfg.settings))

    def _checkpoint_state(self, learner: Learner, done: int) -> dict[str, Any]:
        return {
            "identity": self.identity,
            "units": [u.row for u in self.units[:done]],  # rows done; the next unit is units[done]
            "learner": learner.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
            "R": {name: m.clone() for name, m in self.R.items()},
            "wall_time_s": list(self.wall),
            "composition": list(self.composition),
            "snapshots": dict(self.snapshot_weights),
        }

    def _resume(self, learner: Learner) -> int:
        """Restore the last checkpoint of ``out_dir`` (if any); returns the number of units already done."""
        path = self.out_dir / CHECKPOINT
        if not path.is_file():
            return 0
        state = self._load_checkpoint(path)
        self._check_data(path, state["identity"], state["units"])
        if {k: v for k, v in state["identity"].items() if k != "data"} != {k: v for k, v in self.identity.items() if k != "data"}:
            keys = sorted(k for k in self.identity if k != "data" and state["identity"].get(k) != self.identity[k])
            raise StaleCheckpointError(
                f"{path}: checkpoint of a different run configuration (differs in: {', '.join(keys)}); "
                "remove the run directory or choose another --out"
            )
        rows = state["units"]
        if rows != [u.row for u in self.units[: len(rows)]]:
            raise InputError(f"{path}: checkpoint covers tasks {rows}, not a prefix of this run's {self.n} tasks")
        try:
            learner.load_state_dict(_to_device(state["learner"], self.device))
        except (RuntimeError, KeyError, ValueError, TypeError, IndexError) as exc:
            raise InputError(
                f"{path}: checkpoint does not fit this run's learner ({cut(' '.join(str(exc).split()), 120)}); "
                f"remove the run directory {self.out_dir} to start over"
            ) from None
        torch.set_rng_state(state["torch_rng"])
        if state["cuda_rng"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["cuda_rng"])
        for name, old in state["R"].items():
            for row in rows:
                self.R[name][row, : row + 1] = old[row, : row + 1]
        self.wall, self.composition = list(state["wall_time_s"]), list(state["composition"])
        for name, weights in state.get("snapshots", {}).items():
            self.snapshot_weights[name] = weights
            if not (self.out_dir / SNAPSHOT_DIR / name).is_file():  # removed by dvc repro before the rerun
                save_tensors(weights, self.out_dir / SNAPSHOT_DIR / name)
        return len(rows)

    def _load_checkpoint(self, path: Path) -> dict[str, Any]:
        """``torch.load`` with ``weights_only=True`` (tensors and plain data only: a crafted pickle
        cannot run code). A file that does not load, or is not a checkpoint of a run, is moved aside
        to ``checkpoint.pt.corrupt`` and reported; rerunning then starts the run over."""
        reason = None
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except OSError:
            raise
        except Exception as exc:  # noqa: BLE001 (torch/pickle/zip raise many types for a bad file)
            reason = f"unreadable: truncated, corrupt or holding objects other than tensors and plain data: {type(exc).__name__}: {cut(' '.join(str(exc).split()), 100)}"
        else:
            missing = [k for k in _CHECKPOINT_KEYS if not isinstance(state, dict) or k not in state]
            if missing or not isinstance(state.get("identity"), dict):
                reason = f"not a run checkpoint (missing {', '.join(missing) or 'identity'})"
            else:
                reason = self._inconsistency(state)
        if reason is None:
            return state
        aside = path.with_name(path.name + ".corrupt")
        os.replace(path, aside)
        raise InputError(
            f"{path}: {reason}; moved it to {aside.name}. Rerun the same command to start this run over from "
            f"task 1, or remove the run directory {self.out_dir}"
        )

    def _inconsistency(self, state: dict[str, Any]) -> str | None:
        """Why a checkpoint's parts disagree (None when they agree): the rows done (``units``) against the filled
        rows of every R matrix, the wall times, the memory composition and the snapshots, and their types."""
        rows = state["units"]
        if not isinstance(rows, list) or not all(isinstance(r, int) and not isinstance(r, bool) and r >= 0
                                                 for r in rows) or len(set(rows)) != len(rows):
            return f"not a consistent checkpoint: units {cut(repr(rows), 60)} is not a list of distinct task rows"
        R = state["R"]
        if not isinstance(R, dict) or set(R) != set(self.matrices):
            return f"not a consistent checkpoint: R must hold the matrices {', '.join(sorted(self.matrices))}"
        for name, m in R.items():
            k = m.shape[0] if isinstance(m, torch.Tensor) and m.ndim == 2 else 0
            if not k or m.shape != (k, k) or not m.is_floating_point() or any(r >= k for r in rows):
                return (f"not a consistent checkpoint: R[{name!r}] is not a square float tensor covering the rows "
                        f"done {rows}")
            filled = [r for r in range(k) if bool(torch.isfinite(m[r, : r + 1]).all())]
            if sorted(filled) != sorted(rows):
                return (f"not a consistent checkpoint: units says rows {rows} are done, but R[{name!r}] has rows "
                        f"{filled} filled")
        for key in ("wall_time_s", "composition"):
            if not isinstance(state[key], list) or len(state[key]) != len(rows):
                return f"not a consistent checkpoint: {key} must hold one entry per unit done ({len(rows)})"
        names = set(state.get("snapshots") or {})
        allowed = {f"model_T{r + 1}.pt" for r in rows}
        if not isinstance(state.get("snapshots", {}), dict) or names - allowed:
            return f"not a consistent checkpoint: snapshots {sorted(names - allowed)} of tasks not done"
        return None

    def _check_data(self, path: Path, identity: dict[str, Any], rows: Any) -> None:
        """The sample files of the tasks the checkpoint has trained or evaluated (tasks 1..max row + 1)
        must be those it read: same params hash, size and content digest. A mismatch is a
        :class:`StaleCheckpointError` naming the file (``--restart-stale`` starts over)."""
        old, new = identity.get("data"), self.identity["data"]
        how = f"remove the run directory {self.out_dir} to start over (or choose another --out)"
        if not isinstance(old, list) or not all(isinstance(t, list) for t in old):
            raise StaleCheckpointError(
                f"{path}: checkpoint does not record the sample files it was trained on (written by an older "
                f"version); resuming could mix data sets: {how}"
            )
        used = max((r for r in rows if isinstance(r, int)), default=-1) + 1 if isinstance(rows, list) else len(old)
        keys = ("params_hash", "bytes", "digest")
        for i in range(min(used, len(new))):
            before = old[i] if i < len(old) else []
            for j, src in enumerate(new[i]):
                prev = before[j] if j < len(before) and isinstance(before[j], dict) else None
                what = [k for k in keys if prev is None or prev.get(k) != src.get(k)]
                if what:
                    raise StaleCheckpointError(
                        f"{path}: sample file {src['path']} changed since the checkpoint was written "
                        f"(different {', '.join(what)}); resuming would mix data sets: {how}"
                    )

    # -- the loop -------------------------------------------------------------------------------
    def execute(self) -> dict[str, Any]:
        """Train and evaluate the remaining tasks; returns the content of metrics.json."""
        with deterministic(self.cfg.threads):
            return self._execute()

    def _execute(self) -> dict[str, Any]:
        self.R = {name: torch.full((self.n, self.n), float("nan"), dtype=torch.float64) for name in self.matrices}
        self.wall: list[dict[str, float]] = []
        self.composition: list[dict[str, Any]] = []
        self.snapshot_weights: dict[str, dict[str, Tensor]] = {}  # file name -> weights, kept in the checkpoint
        learner = self._fresh_learner()
        start = self._resume(learner)
        if start == 0:
            shutil.rmtree(self.out_dir / SNAPSHOT_DIR, ignore_errors=True)
        env = environment(self.device)
        summary = self._write_outputs(start, env)
        with progress_bar(disable=not self.show_progress) as progress:
            for k in range(start, len(self.units)):
                unit = self.units[k]
                t0 = time.perf_counter()
                if unit.fresh:
                    learner = self._fresh_learner()
                self._train(learner, unit, progress)
                if learner.task_based:
                    learner.end_task(self.stream[unit.row].train)
                t1 = time.perf_counter()
                self._evaluate(learner.model, unit.row)
                self.wall.append({"train_s": t1 - t0, "eval_s": time.perf_counter() - t1})
                self.composition.append(self._composition(learner, unit.row))
                if unit.row + 1 in self.snapshots:
                    name = f"model_T{unit.row + 1}.pt"
                    # a copy: on the CPU .cpu() is the live parameter, which later tasks train in place (the
                    # checkpoint keeps these weights for a resumed run to write the snapshot again)
                    self.snapshot_weights[name] = {k: t.detach().cpu().clone() for k, t in learner.model.state_dict().items()}
                    save_tensors(self.snapshot_weights[name], self.out_dir / SNAPSHOT_DIR / name)
                save_tensors(self._checkpoint_state(learner, k + 1), self.out_dir / CHECKPOINT)
                summary = self._write_outputs(k + 1, env)
        return summary

    def _train(self, learner: Learner, unit: _Unit, progress: Progress) -> None:
        parts = [self.stream[i].train for i in unit.train_tasks]
        data = {k: v.to(self.device) for k, v in (concat(*parts) if len(parts) > 1 else parts[0]).items()}
        n, bs = batch_size(data), self.cfg.batch_size
        steps = self.cfg.epochs_per_task * -(-n // bs)
        bar = progress.add_task(f"{self.method} {unit.label}", total=steps)
        generator = torch.Generator().manual_seed(unit.shuffle_seed)
        learner.model.train()
        step = 0
        for _ in range(self.cfg.epochs_per_task):
            order = torch.randperm(n, generator=generator).to(self.device)
            for s in range(0, n, bs):
                batch = select(data, order[s : s + bs])
                loss = learner.observe(batch)
                step += 1
                if not math.isfinite(float(loss)):
                    raise NonFiniteError(
                        f"{self.method} {unit.label}: non-finite loss {float(loss)} at step {step} of {steps} "
                        f"(sample ids {_ids_text(batch['sample_id'])}); the run stops, its last checkpoint is kept. "
                        "Check those samples for implausible values, or lower train.lr"
                    )
                progress.advance(bar)

    def _evaluate(self, model: nn.Module, row: int) -> None:
        """Row ``row`` of the R matrices: the model on the test sets of tasks 1..row+1."""
        for i in range(row + 1):
            result = metrics.evaluate(model, self.stream[i].test, batch_size=self.cfg.eval_batch_size, device=self.device)
            bad = [key for key in self.matrices.values() if not math.isfinite(float(result[key]))]
            if bad:
                ids = _non_finite_samples(model, self.stream[i].test, self.cfg.eval_batch_size, self.device)
                raise NonFiniteError(
                    f"{self.method} after T{row + 1} {self.stream[row].task.short}: non-finite "
                    f"{', '.join(bad)} on the test set of T{i + 1} {self.stream[i].task.short} (sample ids "
                    f"{_ids_text(ids) if len(ids) else 'none found'}); the run stops, its last checkpoint is kept"
                )
            for name, key in self.matrices.items():
                self.R[name][row, i] = float(result[key])

    def _composition(self, learner: Learner, row: int) -> dict[str, Any]:
        counts = torch.bincount(task_of(learner.memory_sample_ids()), minlength=self.n).tolist()
        return {"after": self.stream[row].task.short, "slots": {t.task.short: c for t, c in zip(self.stream, counts)}}

    def _write_outputs(self, done: int, env: dict[str, Any]) -> dict[str, Any]:
        shorts = [t.task.short for t in self.stream]
        rows = {u.row for u in self.units[:done]}
        done_groups = {name: size for name, size in self.groups.items() if size - 1 in rows}
        R = {name: m.numpy() for name, m in self.R.items()}
        groups = metrics.group_summary(R, done_groups) if done_groups else {}
        if get_method(self.method).joint:  # Joint learns each group's tasks at once: it has no backward transfer
            groups = {g: {k: (float("nan") if k.endswith("_bwt") else v) for k, v in s.items()} for g, s in groups.items()}
        summary = {
            "method": self.method,
            "seed": self.seed,
            "buffer_size": self.buffer_size,
            "tasks": shorts,
            "rows_done": sorted(rows),
            **{name: _matrix_json(m) for name, m in self.R.items()},
            "groups": {g: {k: _number(v) for k, v in values.items()} for g, values in groups.items()},
        }
        write_json(self.out_dir / "metrics.json", summary)
        write_json(self.out_dir / "buffer.json", {"tasks": shorts, "after_each_task": self.composition})
        write_json(self.out_dir / "run.json", {"config": self.identity, "environment": env})
        write_json(
            self.out_dir / TIMING,
            {**provenance(), "process": process_times(),
             "wall_time_s": [{"unit": u.label, **w} for u, w in zip(self.units, self.wall)]},
        )
        return summary
