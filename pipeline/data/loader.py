"""Loading samples files (``data/samples/<split>/<SCENARIO>.parquet``) into CPU tensors.

Batch keys (:data:`BATCH_KEYS`, per-sample shapes in :func:`batch_shapes`), all in the target
frame at t_c (see ``pipeline.data.samples``):

=============  =======  =============  ==============================================
key            dtype    shape          meaning
=============  =======  =============  ==============================================
raster         uint8    [N, C, H, W]   map patch (``pipeline.data.raster`` channel table)
agents         float32  [N, A, T, F]   histories, frames 1..10, target in slot 0
agents_valid   bool     [N, A, T]      slot/frame holds an observed agent
target         float32  [N, 2]         local x, y (m) at frame 40 (= future[:, -1])
future         float32  [N, 30, 2]     local x, y (m), frames 11..40
speed_final    float32  [N]            |v| at frame 40 (m/s)
heading_final  float32  [N]            local heading at frame 40 (rad)
sample_id      int64    [N]            ``arange(N)`` over the loaded files, in order
=============  =======  =============  ==============================================

``sample_id`` here is the row number within one :func:`load_samples` call; the run makes it
unique over the whole stream by adding a per-task offset (learners must not decode it).

Checks (each a :class:`SampleFileError` naming the file): schema version, shapes and columns; every
row's ``scenario`` and ``split`` equal what was asked for (by default what the path says:
``<samples_dir>/<split>/<SCENARIO>.parquet``), so a val file copied over a train file, or one
scenario's file under another's name, is refused; at least one sample; finite, plausible float
values; unreadable (corrupt, truncated) data. :attr:`SampleSet.sources` fingerprints each file
(producing params hash, size, content digest) so that a resumed run can tell a changed file.
Reshaping works on the Parquet files' flat buffers with numpy (the list columns' flattened
child arrays, the raster's fixed-size-binary data buffer), one row group at a time, into
preallocated arrays (no per-sample Python).
"""
from __future__ import annotations

import hashlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from pipeline.errors import InputError, clip, cut
from pipeline.data.samples import (
    META_PARAMS_HASH,
    META_SCHEMA_VERSION,
    META_SHAPES,
    SCHEMA_VERSION,
    SPLITS,
    T_FUTURE,
    Shapes,
    arrow_schema,
)
from pipeline.tasks import INTERACTION_SCENARIOS

BATCH_KEYS: tuple[str, ...] = (
    "raster", "agents", "agents_valid", "target", "future", "speed_final", "heading_final", "sample_id",
)
META_COLUMNS: tuple[str, ...] = ("scenario", "split", "case_id", "track_id", "origin_x", "origin_y", "origin_psi")

_LIST_COLUMNS = {"agents": np.float32, "agents_valid": np.bool_, "future": np.float32}
_SCALAR_COLUMNS = {"speed_final": np.float32, "heading_final": np.float32}
#: Largest magnitude of a stored float (local m, m/s, rad): beyond it a file is not plausible samples.
MAX_ABS_VALUE = 1e5
_MAX_DIM = 100_000  # any one Shapes dimension
_REMEDY = "re-create it with `dvc repro preprocess` (or `dvc checkout`)"


class SampleFileError(InputError):
    """A missing samples file, or one with the wrong schema version, shapes or columns."""


@dataclass
class SampleSet:
    """Samples of one or more files: ``tensors`` (the batch keys, CPU) and ``meta`` (one row per sample)."""

    tensors: dict[str, torch.Tensor]
    meta: pl.DataFrame
    shapes: Shapes
    sources: list[dict[str, Any]] = field(default_factory=list)  # per file: see :func:`fingerprint`

    def __len__(self) -> int:
        return self.meta.height


def batch_shapes(shapes: Shapes) -> dict[str, tuple[int, ...]]:
    """Per-sample shape of each batch key."""
    return {
        "raster": (shapes.C, shapes.H, shapes.W),
        "agents": (shapes.A, shapes.T, shapes.F),
        "agents_valid": (shapes.A, shapes.T),
        "target": (2,),
        "future": (T_FUTURE, 2),
        "speed_final": (),
        "heading_final": (),
        "sample_id": (),
    }


def fingerprint(path: str | Path, pf: pq.ParquetFile | None = None) -> dict[str, Any]:
    """What identifies a samples file's content: ``path`` (as given), the producing ``params_hash``
    (Parquet metadata; None if absent), its size in ``bytes`` and a ``digest`` (blake2b of the bytes)."""
    path = Path(path)
    if pf is None:
        pf = pq.ParquetFile(path)
    meta = pf.schema_arrow.metadata or {}
    params = meta.get(META_PARAMS_HASH)
    with open(path, "rb") as f:
        digest = hashlib.file_digest(f, lambda: hashlib.blake2b(digest_size=16)).hexdigest()
    return {
        "path": str(path),
        "params_hash": params.decode(errors="replace") if params else None,
        "bytes": path.stat().st_size,
        "digest": digest,
    }


def expected_labels(path: Path) -> tuple[str | None, str | None]:
    """(scenario, split) that the layout ``<samples_dir>/<split>/<SCENARIO>.parquet`` implies, None where
    the path does not follow it."""
    scenario = path.stem if path.stem in INTERACTION_SCENARIOS else None
    split = path.parent.name if path.parent.name in SPLITS else None
    return scenario, split


def _shapes(path: Path, text: bytes) -> Shapes:
    try:
        shapes = Shapes.from_json(text)
    except (TypeError, ValueError):
        raise SampleFileError(f"{path}: metadata {META_SHAPES.decode()!r} is not valid shapes json; {_REMEDY}") from None
    for f in fields(Shapes):
        value = getattr(shapes, f.name)
        if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= _MAX_DIM:
            raise SampleFileError(
                f"{path}: metadata {META_SHAPES.decode()!r}: {f.name} is {clip(value)}; expected an integer in 1..{_MAX_DIM}"
            )
    return shapes


def _open(path: Path) -> tuple[pq.ParquetFile, Shapes]:
    """Open one file and check its schema version, shapes and columns."""
    if not path.is_file():
        raise SampleFileError(f"{path}: sample file not found; run `dvc repro preprocess` to create it")
    try:
        pf = pq.ParquetFile(path)
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise SampleFileError(
            f"{path}: not a readable Parquet file ({cut(' '.join(str(exc).split()), 120)}); {_REMEDY}"
        ) from None
    meta = pf.schema_arrow.metadata or {}
    version = meta.get(META_SCHEMA_VERSION)
    if version != SCHEMA_VERSION.encode():
        found = cut(version.decode(errors="replace")) if version else "none"
        raise SampleFileError(
            f"{path}: samples schema version {found}, expected {SCHEMA_VERSION} (re-run the preprocess stage)"
        )
    if META_SHAPES not in meta:
        raise SampleFileError(f"{path}: metadata {META_SHAPES.decode()!r} missing; {_REMEDY}")
    shapes = _shapes(path, meta[META_SHAPES])
    expected = arrow_schema(shapes)
    if not pf.schema_arrow.remove_metadata().equals(expected):
        raise SampleFileError(
            f"{path}: columns do not match schema version {SCHEMA_VERSION} with shapes {shapes.to_json()}"
        )
    if pf.metadata.num_rows == 0:
        raise SampleFileError(f"{path}: 0 samples; expected at least one (the preprocess stage never writes an empty file)")
    return pf, shapes


def _check_labels(path: Path, meta: pl.DataFrame, scenario: str | None, split: str | None) -> None:
    """Every row's ``scenario``/``split`` equals the one asked for."""
    for column, want in (("scenario", scenario), ("split", split)):
        if want is None:
            continue
        found = meta[column].unique().sort().to_list()
        if found != [want]:
            other = [v for v in found if v != want]
            raise SampleFileError(
                f"{path}: column {column!r} holds {', '.join(clip(v) for v in other[:3])}; expected {want!r} "
                f"only (a file of another {column} under this name?); {_REMEDY}"
            )


def _check_values(path: Path, arrays: dict[str, np.ndarray], meta: pl.DataFrame, start: int, n: int) -> None:
    """Float columns of rows ``start..start+n`` finite and within :data:`MAX_ABS_VALUE`."""
    for name in (*_LIST_COLUMNS, *_SCALAR_COLUMNS):
        a = arrays[name][start : start + n]
        if a.dtype.kind != "f":
            continue
        flat = a.reshape(n, -1)
        bad = ~(np.abs(flat) <= MAX_ABS_VALUE).all(axis=1)  # NaN compares False
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            row = meta.row(i, named=True)
            raise SampleFileError(
                f"{path}: row {i} (case {row['case_id']}, track {row['track_id']}), column {name!r}: non-finite or "
                f"implausible value (|x| > {MAX_ABS_VALUE:g}); {_REMEDY}"
            )


def _fill(pf: pq.ParquetFile, out: dict[str, np.ndarray], start: int) -> None:
    """Copy every row group of ``pf`` into the preallocated arrays ``out`` from row ``start``."""
    columns = ["raster", *_LIST_COLUMNS, *_SCALAR_COLUMNS]
    row = start
    for g in range(pf.num_row_groups):
        table = pf.read_row_group(g, columns=columns)
        n = table.num_rows
        for name in _LIST_COLUMNS:
            dst = out[name][row : row + n].reshape(n, -1)
            at = 0
            for chunk in table.column(name).chunks:
                flat = chunk.flatten().to_numpy(zero_copy_only=False)
                dst[at : at + len(chunk)] = flat.reshape(len(chunk), -1)
                at += len(chunk)
        raster = out["raster"][row : row + n].reshape(n, -1)
        at = 0
        for chunk in table.column("raster").chunks:
            width = chunk.type.byte_width
            data = np.frombuffer(chunk.buffers()[1], dtype=np.uint8)[chunk.offset * width : (chunk.offset + len(chunk)) * width]
            raster[at : at + len(chunk)] = data.reshape(len(chunk), width)
            at += len(chunk)
        for name in _SCALAR_COLUMNS:
            out[name][row : row + n] = table.column(name).to_numpy()
        row += n


def load_samples(paths: str | Path | Sequence[str | Path], *, scenario: str | None = None,
                 split: str | None = None) -> SampleSet:
    """Load one or more samples files (same shapes) in the given order; see the module docstring.

    ``scenario`` / ``split``: what every row must hold; by default what each path implies
    (:func:`expected_labels`), unchecked where a path does not follow the layout.
    """
    paths = [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
    if not paths:
        raise SampleFileError("no samples files given")
    opened = [_open(p) for p in paths]
    shapes = opened[0][1]
    for path, (_, s) in zip(paths, opened):
        if s != shapes:
            raise SampleFileError(f"{path}: shapes {s.to_json()} differ from {paths[0]}'s {shapes.to_json()}")
    n = sum(pf.metadata.num_rows for pf, _ in opened)
    per = batch_shapes(shapes)
    dtypes = {"raster": np.uint8, **_LIST_COLUMNS, **_SCALAR_COLUMNS}
    arrays = {name: np.empty((n, *per[name]), dtype=dtype) for name, dtype in dtypes.items()}
    start = 0
    metas, sources = [], []
    for path, (pf, _) in zip(paths, opened):
        rows = pf.metadata.num_rows
        try:
            meta = pl.from_arrow(pf.read(columns=list(META_COLUMNS)))
            _fill(pf, arrays, start)
            sources.append(fingerprint(path, pf))
        except (pa.ArrowException, OSError, ValueError) as exc:
            raise SampleFileError(
                f"{path}: corrupt or truncated Parquet data ({cut(' '.join(str(exc).split()), 120)}); {_REMEDY}"
            ) from None
        want_scenario, want_split = expected_labels(path)
        _check_labels(path, meta, scenario or want_scenario, split or want_split)
        _check_values(path, arrays, meta, start, rows)
        metas.append(meta)
        start += rows
    meta = pl.concat(metas)
    tensors = {name: torch.from_numpy(a) for name, a in arrays.items()}
    tensors["target"] = tensors["future"][:, -1].clone()
    tensors["sample_id"] = torch.arange(n, dtype=torch.int64)
    return SampleSet(tensors={k: tensors[k] for k in BATCH_KEYS}, meta=meta, shapes=shapes, sources=sources)


def iterate_batches(tensors: dict[str, torch.Tensor], batch_size: int,
                    generator: torch.Generator | None = None) -> Iterator[dict[str, torch.Tensor]]:
    """Batches of ``batch_size`` rows (the last may be smaller) over a permutation drawn from
    ``generator`` (``None``: in stored order). Each batch is a dict of the same keys."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    n = len(next(iter(tensors.values())))
    order = torch.randperm(n, generator=generator) if generator is not None else torch.arange(n)
    for start in range(0, n, batch_size):
        idx = order[start : start + batch_size]
        yield {k: v[idx] for k, v in tensors.items()}
