"""``h2c-stage verify``: does this machine reproduce the committed numbers?

Clones the repository's committed HEAD into a temporary directory (nothing of the working tree, no
DVC cache), runs ``dvc repro`` of the given targets there (by default one short run,
``train-nomem@vanilla-0``, which pulls in every simulate and preprocess stage upstream of it), and
compares the md5 of every output of every stage that ran with the committed ``dvc.lock``. Directory
outputs (a run's ``snapshots/``) compare by DVC's directory hash, which covers every file in them.
"""
from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import yaml

DEFAULT_TARGETS = ("train-nomem@vanilla-0",)


class VerifyError(RuntimeError):
    """The clone or its ``dvc repro`` failed."""


@dataclass(frozen=True)
class OutputCheck:
    stage: str
    path: str
    committed: str | None  #: md5 in the committed dvc.lock (None: the lock has no such output)
    reproduced: str | None  #: md5 after the reproduction

    @property
    def matches(self) -> bool:
        return self.committed is not None and self.committed == self.reproduced


def _outs(lock: dict, stage: str) -> dict[str, str | None]:
    entry = (lock.get("stages") or {}).get(stage) or {}
    return {o["path"]: o.get("md5") for o in entry.get("outs") or []}


def _git(args: list[str], cwd: Path) -> str:
    proc = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise VerifyError(f"git {' '.join(args)} failed in {cwd}: {(proc.stderr or proc.stdout).strip()}")
    return proc.stdout.strip()


def verify(root: Path, targets: tuple[str, ...] = DEFAULT_TARGETS, keep: bool = False,
           echo=print) -> tuple[str, list[OutputCheck]]:
    """(the commit verified, one check per output of every stage the reproduction ran)."""
    commit = _git(["rev-parse", "HEAD"], root)
    committed = yaml.safe_load(_git(["show", "HEAD:dvc.lock"], root)) or {}
    work = Path(tempfile.mkdtemp(prefix="h2c-verify-"))
    clone = work / "repo"
    try:
        _git(["clone", "-q", "--no-hardlinks", str(root.resolve()), str(clone)], work)
        echo(f"verifying {commit[:12]} in {clone}: dvc repro {' '.join(targets)}")
        proc = subprocess.run(["dvc", "repro", *targets], cwd=clone, capture_output=True, text=True)
        if proc.returncode != 0:
            raise VerifyError(f"dvc repro {' '.join(targets)} failed in the clone (exit {proc.returncode}):\n"
                              f"{(proc.stderr or proc.stdout).strip()[-3000:]}")
        ran = re.findall(r"Running stage '([^']+)'", proc.stdout)
        reproduced = yaml.safe_load((clone / "dvc.lock").read_text()) or {}
        checks = [OutputCheck(stage, path, _outs(committed, stage).get(path), md5)
                  for stage in ran for path, md5 in _outs(reproduced, stage).items()]
        return commit, checks
    finally:
        if keep:
            echo(f"kept {clone}")
        else:
            shutil.rmtree(work, ignore_errors=True)
