"""Atomic file output: write to a temporary sibling, then rename into place."""
from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import stat
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from pipeline.errors import InputError

#: Hidden temporary siblings are named ``.<name>.<random>.tmp`` (ignored by git, see .gitignore).
TMP_SUFFIX = ".tmp"


def _special(path: Path) -> bool:
    """``path`` exists and is not a regular file or directory (a character device such as /dev/null or a
    terminal, a FIFO, a socket), or lies under /dev or /proc (/dev/stdout redirected to the shell's file)."""
    try:
        mode = os.stat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        return False
    if stat.S_ISDIR(mode):
        return False
    return not stat.S_ISREG(mode) or str(path.absolute()).startswith(("/dev/", "/proc/"))


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it is renamed onto ``path``.

    A failure or a kill leaves no partial file at ``path`` (only, at worst, a hidden
    ``.<name>.*.tmp`` sibling; the next successful write of ``path`` removes such leftovers).
    A parent that exists but is not a directory, or a ``path`` that is a directory, is an
    :class:`~pipeline.errors.InputError` naming it. Only regular files and new paths are
    replaced: a symlink to a regular file is followed (the file is replaced, the link stays),
    and a character device, FIFO or socket (``/dev/null``, ``/dev/stdout``, a named pipe) is
    written straight into, once the output is complete, never renamed over.
    """
    path = Path(path)
    if _special(path):
        with tempfile.TemporaryDirectory(prefix="h2c-out-") as tmp_dir:
            tmp_path = Path(tmp_dir) / path.name
            yield tmp_path
            with open(tmp_path, "rb") as src, open(path, "wb") as dst:
                shutil.copyfileobj(src, dst)
        return
    if path.is_symlink() and path.is_file():
        path = Path(os.path.realpath(path))
    for parent in (path.parent, *path.parent.parents):
        if parent.exists() or parent.is_symlink():
            if not parent.is_dir():
                raise InputError(f"{parent}: exists and is not a directory; expected a directory to write {path.name} into")
            break
    if path.is_dir():
        raise InputError(f"{path}: is a directory; expected a file path to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    started = time.time()
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TMP_SUFFIX, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual mode of a new file
        os.replace(tmp_path, path)
    finally:
        tmp_path.unlink(missing_ok=True)
    _remove_stale_tmp(path, started)


def _remove_stale_tmp(path: Path, before: float) -> None:
    """Remove leftovers ``.<name>.*.tmp`` of earlier, killed writes of ``path`` (untouched since ``before``)."""
    for leftover in path.parent.glob(f".{glob_escape(path.name)}.*{TMP_SUFFIX}"):
        try:
            if leftover.is_file() and leftover.stat().st_mtime < before:
                leftover.unlink()
        except OSError:
            pass  # a concurrent writer's file, or already gone


def glob_escape(name: str) -> str:
    """``name`` with glob metacharacters escaped."""
    return "".join(f"[{c}]" if c in "*?[" else c for c in name)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _first_non_finite(obj: Any, where: str = "") -> str | None:
    """Dotted/indexed location of the first NaN/inf float in ``obj`` (``None`` when all finite)."""
    if isinstance(obj, float):
        return None if math.isfinite(obj) else (where or "<top>")
    if isinstance(obj, dict):
        for k, v in obj.items():
            found = _first_non_finite(v, f"{where}.{k}" if where else str(k))
            if found:
                return found
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            found = _first_non_finite(v, f"{where}[{i}]")
            if found:
                return found
    return None


def write_json(path: str | os.PathLike[str], obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically. JSON has no NaN/Infinity: a non-finite number is a
    ``ValueError`` naming the file and the key (nothing is written)."""
    try:
        text = json.dumps(obj, indent=2, sort_keys=False, allow_nan=False)
    except ValueError:
        where = _first_non_finite(obj)
        raise ValueError(f"{path}: refusing to write a non-finite number (NaN/inf) at {where}; JSON has none") from None
    with atomic_path(path) as tmp:
        tmp.write_text(text + "\n")
