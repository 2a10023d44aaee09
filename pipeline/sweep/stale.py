"""The stages of the DVC pipeline, from DVC itself: which are stale, what each one runs and where.

The training stages are the stages whose command runs ``pipeline.stages.train`` (``train@…``,
``train-extra@…``, ``train-nomem@…`` of dvc.yaml); the upstream stages are the other stages none of
whose dependencies is (transitively) a training stage (simulate, preprocess, reference: the driver runs
them first, by ``dvc repro`` of those stages); the rest (aggregate) is left to ``dvc repro``. Staleness is
DVC's own status (``Repo.status``, what ``dvc status`` prints): no second list of runs. The driver reads the
pipeline, its status and commits through DVC's API, in its own process.
"""
from __future__ import annotations

import contextlib
import fnmatch
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

TRAIN_MODULE = "pipeline.stages.train"


class SweepError(RuntimeError):
    """A DVC operation of the driver failed (the message names the command and its error)."""


@dataclass(frozen=True)
class StageSpec:
    """One DVC stage as the sweep runs it: its name, command, working directory, run directory, outputs."""

    name: str
    cmd: str
    wdir: str
    run_dir: str
    outs: tuple[str, ...]           # non-persistent outputs (removed before a fresh run, as dvc repro does)

    @property
    def method(self) -> str:
        words = self.cmd.split()
        return words[words.index("--method") + 1] if "--method" in words else self.name


@contextlib.contextmanager
def open_repo(root: Path, what: str) -> Iterator[Any]:
    """DVC's ``Repo`` of ``root`` in this process, as ``dvc`` run in ``root`` opens it: one DVC start-up for all the
    driver's operations, not one per command (1-2 s of CPU each). A DVC error becomes a :class:`SweepError` that
    names ``what`` and DVC's message."""
    from dvc.exceptions import DvcException
    from dvc.repo import Repo

    try:
        with contextlib.chdir(root), Repo(str(root)) as repo:
            yield repo
    except DvcException as exc:
        raise SweepError(f"{what} failed: {_message(exc)}") from exc


def _message(exc: BaseException) -> str:
    """``exc``'s message and those of its causes (DVC chains the reason, e.g. a validation error, as the cause)."""
    parts = [str(exc)]
    while exc.__cause__ is not None:
        exc = exc.__cause__
        parts += [str(exc)] if str(exc) else []
    return ": ".join(parts)


def stale_names(root: Path) -> set[str]:
    """Names of the stages ``dvc status`` reports as changed (or never run): DVC's own status, in this process."""
    from dvc.repo import lock_repo

    with open_repo(root, "dvc status") as repo, lock_repo(repo):  # locked, as `dvc status` locks it
        return set(repo.status())


def commit(root: Path, names: list[str]) -> dict[str, str | None]:
    """``dvc commit -f NAME`` of each stage, in this process: per name, None when committed, else DVC's error."""
    from dvc.exceptions import DvcException

    errors: dict[str, str | None] = {}
    with open_repo(root, "dvc commit") as repo:
        for name in names:  # each commit takes and releases DVC's lock, as `dvc commit` does per target
            try:
                repo.commit(name, force=True)
                errors[name] = None
            except DvcException as exc:
                errors[name] = _message(exc)
    return errors


def load_stages(root: Path) -> tuple[list[StageSpec], list[str]]:
    """(training stages, upstream stage names) of the pipeline in ``root``, in dvc.yaml order."""
    import networkx as nx

    root = Path(root).resolve()
    with open_repo(root, "reading the pipeline (dvc.yaml)") as repo:  # stage names relative to root's dvc.yaml
        index = repo.index
        stages = list(index.stages)
        graph = index.graph  # edges: stage -> the stages it depends on
        train = [s for s in stages if s.cmd and TRAIN_MODULE in (s.cmd if isinstance(s.cmd, str) else " ".join(s.cmd))]
        train_set = set(train)
        specs = []
        for s in train:
            outs = [os.path.relpath(o.fs_path, str(root)) for o in s.outs]
            run_dir = os.path.commonpath(outs) if len(outs) > 1 else os.path.dirname(outs[0])
            specs.append(StageSpec(
                name=s.addressing, cmd=s.cmd if isinstance(s.cmd, str) else " && ".join(s.cmd),
                wdir=os.path.relpath(s.wdir, str(root)), run_dir=run_dir,
                outs=tuple(os.path.relpath(o.fs_path, str(root)) for o in s.outs if not o.persist),
            ))
        upstream = [s.addressing for s in stages
                    if s not in train_set and s.cmd and not (set(nx.descendants(graph, s)) & train_set)]
    return specs, upstream


def select(specs: list[StageSpec], patterns: list[str] | None) -> list[StageSpec]:
    """The specs whose stage name matches one of the glob ``patterns`` (all when none are given)."""
    if not patterns:
        return specs
    for p in patterns:  # a typo ('trian*') must not read as "every stage is up to date"
        if not any(fnmatch.fnmatchcase(s.name, p) for s in specs):
            names = ", ".join(s.name for s in specs[:3]) + (", ..." if len(specs) > 3 else "")
            raise SweepError(f"--stages {p!r} matches no training stage of dvc.yaml (they are named like {names})")
    return [s for s in specs if any(fnmatch.fnmatchcase(s.name, p) for p in patterns)]
