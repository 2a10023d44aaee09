"""The simulator's output directory: it writes only into a directory that holds nothing but its own files.

``simulate.out_dir`` could point at the licensed INTERACTION data (``data.raw_root``); the simulator
must never replace those files. It keeps a marker, :data:`MARKER` (JSON, the files it wrote,
relative to the directory), and refuses a directory holding any other file, except DVC's
``.gitignore`` files, hidden ``.tmp`` leftovers of its atomic writes, and files that ``dvc.lock``
records as outputs of a ``simulate`` stage with the same md5 (simulator outputs written before the
marker existed, or checked out by DVC); those are adopted into the marker.
"""
from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

from pipeline.errors import InputError, cut
from pipeline.io import TMP_SUFFIX, atomic_path

MARKER = ".h2c-simulator.json"
_LISTED = 3


def _read_marker(out_dir: Path) -> set[str]:
    path = out_dir / MARKER
    if not path.is_file():
        return set()
    try:
        data = json.loads(path.read_text())
        files = data["files"]
        if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
            raise TypeError
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        raise InputError(
            f"{path}: the simulator's marker is not valid JSON with a 'files' list; remove it only if every "
            f"file under {out_dir} is simulator output, then rerun"
        ) from None
    return set(files)


def _dvc_outputs(lock: Path) -> dict[str, str]:
    """Paths (normalised, relative to the working directory) -> md5 of the ``simulate`` stages' outs in dvc.lock."""
    try:
        stages = (yaml.safe_load(lock.read_text()) or {}).get("stages") or {}
    except (OSError, yaml.YAMLError, UnicodeDecodeError, AttributeError):
        return {}
    outs: dict[str, str] = {}
    for name, stage in stages.items() if isinstance(stages, dict) else ():
        if not str(name).startswith("simulate") or not isinstance(stage, dict):
            continue
        for out in stage.get("outs") or []:
            if isinstance(out, dict) and isinstance(out.get("path"), str) and isinstance(out.get("md5"), str):
                outs[os.path.normpath(out["path"])] = out["md5"]
    return outs


def _md5(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "md5").hexdigest()


def _ignored(rel: str) -> bool:
    name = rel.rsplit("/", 1)[-1]
    return name == ".gitignore" or rel == MARKER or (name.startswith(".") and name.endswith(TMP_SUFFIX))


def _check_no_link_out(out_dir: Path, to_write: Iterable[str]) -> None:
    """No symlink inside ``out_dir`` (a folder or a file), and no path to write, may lead out of it: the
    guard checks the files under ``out_dir`` itself, so a ``train/`` linked to another dataset's folder
    would otherwise be written through. (``out_dir`` itself may be a link, e.g. to a larger disk.)"""
    root = Path(os.path.realpath(out_dir))

    def outside(path: Path) -> bool:
        real = Path(os.path.realpath(path))
        return real != root and root not in real.parents

    for top, dirs, files in os.walk(out_dir):
        for name in sorted(dirs + files):
            path = Path(top) / name
            if path.is_symlink() and outside(path):
                raise InputError(
                    f"{path}: a symlink out of simulate.out_dir {out_dir} (to {os.path.realpath(path)}); the simulator "
                    "never writes through a link to another directory: remove the link or point simulate.out_dir "
                    "at a directory of its own"
                )
    for rel in to_write:
        if outside(out_dir / rel):
            raise InputError(f"{out_dir / rel}: leads out of simulate.out_dir {out_dir} (to "
                             f"{os.path.realpath(out_dir / rel)}); refusing to write there")


def claim_out_dir(out_dir: str | Path, to_write: Iterable[str], lock: str | Path = "dvc.lock") -> None:
    """Check that ``out_dir`` holds only the simulator's files, then record ``to_write`` (paths relative
    to ``out_dir``) in its marker *before* they are written. :class:`InputError` otherwise, naming the
    directory and the first foreign files."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: simulate.out_dir exists and is not a directory")
    _check_no_link_out(out_dir, to_write)
    owned = _read_marker(out_dir)
    lock_outs: dict[str, str] | None = None
    adopted: set[str] = set()
    foreign: list[str] = []
    for root, dirs, files in os.walk(out_dir):
        dirs.sort()
        for name in sorted(files):
            path = Path(root) / name
            rel = path.relative_to(out_dir).as_posix()
            if rel in owned or _ignored(rel) or not path.is_file():
                continue
            if lock_outs is None:
                lock_outs = _dvc_outputs(Path(lock))
            recorded = lock_outs.get(os.path.normpath(os.path.relpath(path)))
            if recorded is not None and recorded == _md5(path):
                adopted.add(rel)
                continue
            foreign.append(rel)
            if len(foreign) > _LISTED:
                break
        if len(foreign) > _LISTED:
            break
    if foreign:
        listed = ", ".join(cut(f, 80) for f in foreign[:_LISTED]) + (", ..." if len(foreign) > _LISTED else "")
        raise InputError(
            f"{out_dir}: simulate.out_dir holds files the simulator did not write ({listed}); refusing to "
            f"overwrite them (is it the licensed data's root?). Point simulate.out_dir at a directory of its own "
            f"(default data/raw/simulated), or delete those files if they are old simulator output. "
            f"(The simulator lists the files it writes in {MARKER}.)"
        )
    new = owned | adopted | set(to_write)
    if new != owned or not (out_dir / MARKER).is_file():
        write_marker(out_dir, new)


def write_marker(out_dir: Path, files: Iterable[str]) -> None:
    data: dict[str, Any] = {
        "written_by": "pipeline.stages.simulate",
        "note": "files of this directory written by the H2C simulator; it refuses to overwrite any other file",
        "files": sorted(files),
    }
    with atomic_path(Path(out_dir) / MARKER) as tmp:
        tmp.write_text(json.dumps(data, indent=2) + "\n")
