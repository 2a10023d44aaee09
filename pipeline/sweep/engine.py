"""The sweep's execution engine: stage commands on Dask workers, results committed by the driver alone.

Worker side, :func:`run_stage` (one Dask task per training stage): runs the stage's exact command in
its working directory, stdout and stderr appended to ``<run dir>/sweep.log``; ``<run dir>/sweep.pid``
names the process while it runs. The command runs in its own session (process group), under a
parent-death signal (Linux ``PR_SET_PDEATHSIG``: SIGKILL when the worker dies, SIGKILL included),
and the task kills its group when its worker closes or the scheduler cancels the task (its driver died); a retry of the run on the same host first kills
a process group that ``sweep.pid`` still names (an orphan of an earlier attempt). A run without a
checkpoint starts clean (its non-persistent outputs removed, as ``dvc repro`` does); a run with one
resumes from it (the stage's ``--restart-stale`` starts over when the checkpoint is of another
configuration). The command gets :func:`pipeline.runenv.stage_env` of the worker's environment:
Dask's allocator setting (``MALLOC_TRIM_THRESHOLD_``) is dropped, threads and numeric code paths
pinned. CPU runs see no GPU (``CUDA_VISIBLE_DEVICES=""``); on a worker that advertises a
``GPU`` resource, up to ``GPU × runs_per_gpu`` runs at a time each take a share of a GPU and see only it.

Driver side, :class:`Driver`: submits every stale stage at once (``retries=0``: a run that fails for
its own reasons fails once; a run whose worker died is rescheduled by the scheduler, up to
``distributed.scheduler.allowed-failures`` times), and ``dvc commit -f`` of each finished stage, one
at a time, so that dvc.lock records it and a later ``dvc repro`` finds it up to date.
"""
from __future__ import annotations

import json
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from pipeline.params import Number, Section, load_params, parse_value
from pipeline.runenv import stage_env
from pipeline.sweep.stale import StageSpec, SweepError, commit

LOG = "sweep.log"
PIDFILE = "sweep.pid"
CHECKPOINT = "checkpoint.pt"   # pipeline.train.run.CHECKPOINT (not imported: workers need no torch here)
TAIL_LINES = 8

# The command, exec'd by a small launcher that first asks the kernel to SIGKILL it when its parent
# (the worker thread waiting on it) dies, and exits at once when that parent is already gone.
_LAUNCHER = (
    "import ctypes, os, sys\n"
    "ctypes.CDLL(None, use_errno=True).prctl(1, 9)\n"   # PR_SET_PDEATHSIG, SIGKILL
    "os.getppid() == int(sys.argv[1]) or os._exit(137)\n"
    "os.execvp(sys.argv[2], sys.argv[2:])\n"
)


# -- worker side ------------------------------------------------------------------------------------
class _GpuSlots:
    """Shares of this worker process's GPUs: ``n_gpus × per_gpu`` slots, slot i on GPU ``i % n_gpus``."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._free: deque[int] | None = None

    def acquire(self, n_gpus: int, per_gpu: int) -> int | None:
        with self._lock:
            if self._free is None:
                self._free = deque(range(int(n_gpus) * max(int(per_gpu), 1)))
            return self._free.popleft() if self._free else None

    def release(self, slot: int | None) -> None:
        if slot is not None:
            with self._lock:
                assert self._free is not None
                self._free.append(slot)


_GPU_SLOTS = _GpuSlots()


def _worker() -> Any:
    try:
        from distributed import get_worker

        return get_worker()
    except (ImportError, ValueError):
        return None


def _worker_gpus(worker: Any) -> int:
    if worker is None:
        return 0
    resources = getattr(getattr(worker, "state", None), "total_resources", None) or getattr(worker, "total_resources", {})
    return int(resources.get("GPU", 0) or 0)


def _current_key(worker: Any) -> Any:
    try:
        return worker.get_current_task() if worker is not None else None
    except Exception:  # noqa: BLE001 (no task context: run outside Dask)
        return None


def _abandoned(worker: Any, key: Any) -> bool:
    """The worker is closing, or the scheduler no longer wants this task (its driver is gone: cancelled)."""
    if worker is None:
        return False
    status = str(getattr(worker, "status", ""))
    if "closing" in status or "closed" in status:
        return True
    if key is None:
        return False
    ts = getattr(getattr(worker, "state", None), "tasks", {}).get(key)
    return ts is None or getattr(ts, "state", "executing") in ("cancelled", "released", "forgotten")


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, dead but not yet reaped by its new parent, does not)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False
    except OSError:
        pass
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _kill_orphan(run_dir: Path) -> str | None:
    """Kill the process group an earlier attempt's ``sweep.pid`` names, when it is on this host and alive."""
    try:
        info = json.loads((run_dir / PIDFILE).read_text())
    except (OSError, ValueError):
        return None
    if info.get("host") != socket.gethostname() or not _alive(int(info.get("pgid", 0)) or 0):
        return None
    try:
        os.killpg(int(info["pgid"]), signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        return None
    for _ in range(100):
        if not _alive(int(info["pid"])):
            break
        time.sleep(0.05)
    return f"killed the orphaned process group {info['pgid']} of an earlier attempt"


def _argv(cmd: str) -> list[str]:
    """The command as argv: split when it is a simple command, else through ``sh -c``."""
    if any(ch in cmd for ch in ";&|<>$`(){}*?~\n"):
        return ["/bin/sh", "-c", cmd]
    return shlex.split(cmd)


def run_stage(spec: dict[str, Any], root: str, sweep_id: str, runs_per_gpu: int = 1, use_gpu: bool = True) -> dict[str, Any]:
    """Run one stage command (a Dask task); returns ``{name, rc, wall_s, host, device, log, tail}``.

    ``spec`` is a :class:`StageSpec` as a dict; ``root`` the repository on the worker's filesystem.
    """
    s = StageSpec(**{**spec, "outs": tuple(spec["outs"])})
    base = Path(root)
    run_dir = base / s.run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    worker = _worker()
    key = _current_key(worker)
    n_gpus = _worker_gpus(worker) if use_gpu else 0
    slot = _GPU_SLOTS.acquire(n_gpus, runs_per_gpu) if n_gpus else None
    env = {**stage_env(os.environ), "PYTHONUNBUFFERED": "1"}  # not the worker's allocator settings
    env.pop("PYTHONPATH", None)
    if slot is None:
        env["CUDA_VISIBLE_DEVICES"] = ""
        device = "cpu"
    else:
        gpu = slot % n_gpus
        visible = [v for v in os.environ.get("CUDA_VISIBLE_DEVICES", "").split(",") if v.strip()]
        env["CUDA_VISIBLE_DEVICES"] = visible[gpu] if gpu < len(visible) else str(gpu)
        device = f"cuda (GPU {env['CUDA_VISIBLE_DEVICES']}, share {slot // n_gpus + 1}/{runs_per_gpu})"
    log_path = run_dir / LOG
    t0 = time.time()
    try:
        with open(log_path, "a", encoding="utf-8") as log:
            note = _kill_orphan(run_dir)
            fresh = not (run_dir / CHECKPOINT).exists()
            if fresh:  # as dvc repro does before running a stage: its outputs go
                for out in s.outs:
                    path = base / out
                    if path.is_dir() and not path.is_symlink():
                        shutil.rmtree(path, ignore_errors=True)
                    elif path.exists() or path.is_symlink():
                        path.unlink()
            log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} sweep {sweep_id}: {s.name} on {socket.gethostname()} "
                      f"(worker {getattr(worker, 'address', 'local')}, pid {os.getpid()}), device {device}, "
                      f"{'fresh start' if fresh else 'resuming from ' + CHECKPOINT}"
                      f"{'; ' + note if note else ''}\n$ {s.cmd}\n")
            log.flush()
            argv = [sys.executable, "-c", _LAUNCHER, str(os.getpid()), *_argv(s.cmd)]
            proc = subprocess.Popen(argv, cwd=base / s.wdir, env=env, stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, start_new_session=True)
            (run_dir / PIDFILE).write_text(json.dumps({
                "pid": proc.pid, "pgid": proc.pid, "host": socket.gethostname(), "worker_pid": os.getpid(),
                "worker": getattr(worker, "address", None), "sweep": sweep_id, "started": t0, "device": device,
            }))
            try:
                while True:
                    try:
                        rc = proc.wait(timeout=1.0)
                        break
                    except subprocess.TimeoutExpired:
                        if _abandoned(worker, key):
                            os.killpg(proc.pid, signal.SIGKILL)
            finally:
                if proc.poll() is None:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
            log.write(f"=== exit {rc} after {time.time() - t0:.1f} s\n")
    finally:
        _GPU_SLOTS.release(slot)
        try:
            info = json.loads((run_dir / PIDFILE).read_text())
            if info.get("worker_pid") == os.getpid() and info.get("host") == socket.gethostname():
                (run_dir / PIDFILE).unlink()
        except (OSError, ValueError):
            pass
    return {"name": s.name, "rc": rc, "wall_s": time.time() - t0, "host": socket.gethostname(), "device": device,
            "log": str(log_path), "tail": log_tail(log_path)}


def log_tail(path: Path, lines: int = TAIL_LINES) -> list[str]:
    """The last non-empty lines of a run's log before the sweep's own closing line."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return []
    body = [ln for ln in text if ln.strip() and not ln.startswith("=== exit")]
    if body and body[-1].startswith("=== "):
        body = body[:-1]
    return body[-lines:]


# -- driver side ------------------------------------------------------------------------------------
@dataclass
class Outcome:
    name: str
    state: str = "waiting"            # waiting | running | done | failed
    log: str = ""
    error: list[str] = field(default_factory=list)
    wall_s: float | None = None
    device: str = ""


class DaskParams(Section):
    """params.yaml ``dask:`` (``h2c-stage sweep`` only; no stage reads it)."""

    runs_per_gpu: Number(integer=True, low=1) = 1  # runs sharing one GPU at a time


def read_gpu_settings(params: Path) -> tuple[int, bool]:
    """(params ``dask.runs_per_gpu``, default 1: runs sharing one GPU at a time; whether runs may use a
    GPU at all: ``train.device`` is not ``cpu``). A bad value is a ParamsError naming the file and key."""
    p = load_params(params)
    per_gpu = parse_value(DaskParams, p.get("dask", {}), "dask", str(params)).runs_per_gpu
    device = str((p.get("train") if isinstance(p.get("train"), dict) else {}).get("device", "auto"))
    return per_gpu, not device.startswith("cpu")


class Driver:
    """Submits the stale training stages to a Dask client and commits each finished one to dvc.lock."""

    def __init__(self, client: Any, root: Path, specs: list[StageSpec], *, runs_per_gpu: int = 1,
                 use_gpu: bool = True, view: Any = None, worker_root: str | None = None) -> None:
        self.client, self.root, self.specs = client, root, specs
        self.runs_per_gpu, self.use_gpu, self.view = runs_per_gpu, use_gpu, view
        self.worker_root = worker_root or str(root.resolve())
        self.sweep_id = uuid.uuid4().hex[:12]
        self.outcomes = {s.name: Outcome(s.name, log=str(Path(s.run_dir) / LOG)) for s in specs}
        self.estimate = getattr(view, "estimate", None)  # StageSpec -> seconds (from timing.json), or None

    def run(self, poll_s: float = 1.0) -> dict[str, Outcome]:
        from distributed import wait

        futures = {}
        # the longest runs first, so that the last ones to finish are short: submitted in that order (the
        # scheduler hands a task to an idle worker as it arrives) and with that priority (for the queue)
        def priority(s: StageSpec) -> int:
            return int(self.estimate(s) or 0) if self.estimate is not None else 0

        for s in sorted(self.specs, key=priority, reverse=True):
            future = self.client.submit(run_stage, asdict(s), self.worker_root, self.sweep_id, self.runs_per_gpu,
                                        self.use_gpu, key=f"sweep-{s.name}-{self.sweep_id}", pure=False, retries=0,
                                        priority=priority(s))
            futures[future] = s
        pending = set(futures)
        while pending:
            # block until a run ends, or poll_s passes (the view's refresh): no busy polling beside the runs
            try:
                done = set(wait(list(pending), timeout=poll_s, return_when="FIRST_COMPLETED").done)
            except TimeoutError:
                done = set()
            pending -= done
            finished = [s for s in (self._result(futures[f], f) for f in done) if s is not None]
            if finished:
                self._commit(finished)
            if self.view is not None:
                self.view.refresh(self.outcomes)
        return self.outcomes

    def _result(self, s: StageSpec, future: Any) -> StageSpec | None:
        """The spec when its run succeeded (to commit); else the outcome becomes failed and None."""
        out = self.outcomes[s.name]
        try:
            result = future.result()
        except Exception as exc:  # KilledWorker (its workers died too often), a lost scheduler, ...
            out.state, out.error = "failed", [f"{type(exc).__name__}: {exc}"] + log_tail(self.root / out.log, 4)
            self._event(out, "failed")
            return None
        out.wall_s, out.device = result["wall_s"], result["device"]
        if result["rc"] != 0:
            out.state, out.error = "failed", [f"exit {result['rc']}"] + list(result["tail"])
            self._event(out, "failed")
            return None
        return s

    def _commit(self, specs: list[StageSpec]) -> None:
        """``dvc commit -f`` of each finished stage (DVC's API, in the driver: one DVC start-up for all of them)."""
        try:
            errors = commit(self.root, [s.name for s in specs])
        except SweepError as exc:  # DVC could not open the repository: no stage is committed
            errors = {s.name: str(exc) for s in specs}
        for name, error in errors.items():
            out = self.outcomes[name]
            if error is not None:
                out.state = "failed"
                out.error = [f"dvc commit -f {name} failed", *error.strip().splitlines()[-4:]]
                self._event(out, "failed")
            else:
                out.state = "done"
                self._event(out, "done")

    def _event(self, out: Outcome, what: str) -> None:
        if self.view is not None:
            self.view.event(out, what)


def run_upstream(root: Path, names: list[str], stale: set[str], echo: Any = print) -> None:
    """``dvc repro`` of the upstream stages (simulate, preprocess, reference) when any is stale, in the driver.

    All of them are named, not only those stale now: ``dvc status`` compares each stage's deps with
    the files on disk, so a stage downstream of a stale one (preprocess after simulate) looks up to
    date until its upstream has run; ``dvc repro`` skips the stages that stay unchanged.
    """
    stale_now = [n for n in names if n in stale]
    if not stale_now:
        return
    targets = list(names)
    echo(f"dvc repro of the upstream stages ({len(stale_now)} stale now: "
         f"{', '.join(stale_now[:6])}{' …' if len(stale_now) > 6 else ''})")
    proc = subprocess.run(["dvc", "repro", *targets], cwd=root)  # its own output and progress bars, as they come
    if proc.returncode != 0:
        raise SweepError(f"dvc repro of the upstream stages failed (exit {proc.returncode}); its error is above")
