"""The sweep's live view in the driver: runs done / running / waiting / failed, each running run's task
reached (its own ``metrics.json``), and an ETA from the per-run wall times of ``timing.json``.

On a terminal a :class:`rich.live.Live` table, refreshed each poll; otherwise one line per event
(started, done, failed) and a status line at most every ``line_every_s`` seconds.
"""
from __future__ import annotations

import json
import math
import statistics
import time
from pathlib import Path
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from pipeline.sweep.engine import PIDFILE, Outcome
from pipeline.sweep.stale import StageSpec


def _read(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def run_seconds(run_dir: Path) -> tuple[float, float] | None:
    """Recorded (train, eval) wall seconds, summed over every unit, of a run from its timing.json; None when
    there is none or it is not of that shape."""
    info = _read(run_dir / "timing.json")
    units = info.get("wall_time_s") if isinstance(info, dict) else None
    try:
        train = sum(float(u.get("train_s", 0.0)) for u in units or [])
        evaluate = sum(float(u.get("eval_s", 0.0)) for u in units or [])
    except (AttributeError, TypeError, ValueError):  # a hand-edited or foreign file: no time shown, no crash
        return None
    return (train, evaluate) if units and math.isfinite(train + evaluate) else None


def run_wall_s(run_dir: Path) -> float | None:
    """Total recorded wall time (train + eval, every unit) of a finished run, from its timing.json."""
    seconds = run_seconds(run_dir)
    return None if seconds is None else sum(seconds)


def task_reached(run_dir: Path) -> tuple[int, int | None]:
    """(how many tasks of the stream the run's metrics.json has rows for (0: none yet), the stream's length)."""
    data = _read(run_dir / "metrics.json") or {}
    rows, tasks = data.get("rows_done") or [], data.get("tasks")
    return (max(rows) + 1 if rows else 0), (len(tasks) if isinstance(tasks, list) else None)


class SweepView:
    """The driver's progress display; ``refresh`` each poll, ``event`` per finished run."""

    def __init__(self, root: Path, specs: list[StageSpec], slots: int, console: Console | None = None,
                 line_every_s: float = 30.0) -> None:
        self.root, self.specs, self.slots = root, {s.name: s for s in specs}, max(slots, 1)
        self.console = console or Console()
        self.live_mode = self.console.is_terminal
        self.line_every_s, self._last_line = line_every_s, 0.0
        self.t0 = time.time()
        self.sweep_id: str | None = None
        self._started: set[str] = set()
        # estimates: mean recorded wall time per method of the run directories as they are now (earlier results)
        by_method: dict[str, list[float]] = {}
        for s in specs:
            wall = run_wall_s(root / s.run_dir)
            if wall is not None:
                by_method.setdefault(s.method, []).append(wall)
        self.estimates = by_method
        self._live: Live | None = None

    # -- lifecycle --
    def __enter__(self) -> SweepView:
        if self.live_mode:
            self._live = Live(console=self.console, refresh_per_second=2, transient=False)
            self._live.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._live is not None:
            self._live.__exit__(*exc)
            self._live = None

    # -- estimates --
    def _estimate(self, method: str) -> float | None:
        values = self.estimates.get(method) or [v for vs in self.estimates.values() for v in vs]
        return statistics.fmean(values) if values else None

    def estimate(self, spec: StageSpec) -> float | None:
        """Estimated wall time of a run (seconds): the mean recorded one of its method's runs, else of all."""
        return self._estimate(spec.method)

    def eta_s(self, outcomes: dict[str, Outcome], running: dict[str, float]) -> float | None:
        left = 0.0
        for name, out in outcomes.items():
            if out.state in ("done", "failed"):
                continue
            est = self._estimate(self.specs[name].method)
            if est is None:
                return None
            left += max(est - (time.time() - running[name]), 0.0) if name in running else est
        return left / self.slots

    def _running(self, outcomes: dict[str, Outcome]) -> dict[str, float]:
        """Runs in progress (their sweep.pid names this sweep): name -> start time."""
        running = {}
        for name, out in outcomes.items():
            if out.state != "waiting":
                continue
            info = _read(self.root / self.specs[name].run_dir / PIDFILE)
            if info and (self.sweep_id is None or info.get("sweep") == self.sweep_id):
                running[name] = float(info.get("started", time.time()))
        return running

    # -- output --
    def event(self, out: Outcome, what: str) -> None:
        if out.state == "done":
            wall = run_wall_s(self.root / self.specs[out.name].run_dir)
            if wall is not None:
                self.estimates.setdefault(self.specs[out.name].method, []).append(wall)
        if not self.live_mode:
            extra = f" ({out.wall_s:.0f} s, {out.device})" if out.wall_s is not None else ""
            self.console.print(f"{what}: {out.name}{extra}" + (f" — {out.error[0]}" if out.error else ""),
                               highlight=False)
        elif what == "failed" and self._live is not None:
            self._live.console.print(f"[red]failed[/red]: {out.name} — {out.error[0] if out.error else ''}")

    def refresh(self, outcomes: dict[str, Outcome]) -> None:
        running = self._running(outcomes)
        counts = {k: sum(o.state == k for o in outcomes.values()) for k in ("done", "failed")}
        waiting = len(outcomes) - counts["done"] - counts["failed"] - len(running)
        eta = self.eta_s(outcomes, running)
        eta_text = f"ETA {_duration(eta)}" if eta is not None else "ETA unknown (no timing.json yet)"
        head = (f"sweep: {counts['done']} done, {len(running)} running, {waiting} waiting, {counts['failed']} failed "
                f"of {len(outcomes)}; elapsed {_duration(time.time() - self.t0)}, {eta_text}")
        if not self.live_mode:
            for name in sorted(set(running) - self._started):
                self.console.print(f"started: {name}", highlight=False)
            self._started |= set(running)
            if time.time() - self._last_line >= self.line_every_s:
                self.console.print(head, highlight=False)
                self._last_line = time.time()
            return
        table = Table(box=None, pad_edge=False)
        for column in ("running", "task", "elapsed", "device"):
            table.add_column(column)
        for name, started in sorted(running.items(), key=lambda kv: kv[1]):
            run_dir = self.root / self.specs[name].run_dir
            info = _read(run_dir / PIDFILE) or {}
            done, total = task_reached(run_dir)
            table.add_row(name, f"T{done}/{total or '?'}", _duration(time.time() - started),
                          str(info.get("device", "")))
        if self._live is not None:
            self._live.update(Group(Text(head), table))


def failure_table(outcomes: dict[str, Outcome]) -> Table | None:
    """The failed runs: stage, log file, the last lines of its error."""
    failed = [o for o in outcomes.values() if o.state == "failed"]
    if not failed:
        return None
    table = Table(title=f"{len(failed)} failed run(s)", show_lines=True)
    for column in ("stage", "log", "last lines"):
        table.add_column(column, overflow="fold")
    for o in failed:
        table.add_row(o.name, o.log, "\n".join(o.error))
    return table


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else (f"{m}m{s:02d}s" if m else f"{s}s")
