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
Reshaping works on the Parquet files' flat buffers with numpy (the list columns' flattened
child arrays, the raster's fixed-size-binary data buffer), one row group at a time, into
preallocated arrays (no per-sample Python).
"""
from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from pipeline.errors import InputError
from pipeline.data.samples import (
    META_SCHEMA_VERSION,
    META_SHAPES,
    SCHEMA_VERSION,
    T_FUTURE,
    Shapes,
    arrow_schema,
)

BATCH_KEYS: tuple[str, ...] = (
    "raster", "agents", "agents_valid", "target", "future", "speed_final", "heading_final", "sample_id",
)
META_COLUMNS: tuple[str, ...] = ("scenario", "split", "case_id", "track_id", "origin_x", "origin_y", "origin_psi")

_LIST_COLUMNS = {"agents": np.float32, "agents_valid": np.bool_, "future": np.float32}
_SCALAR_COLUMNS = {"speed_final": np.float32, "heading_final": np.float32}


class SampleFileError(InputError):
    """A missing samples file, or one with the wrong schema version, shapes or columns."""


@dataclass
class SampleSet:
    """Samples of one or more files: ``tensors`` (the batch keys, CPU) and ``meta`` (one row per sample)."""

    tensors: dict[str, torch.Tensor]
    meta: pl.DataFrame
    shapes: Shapes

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


def _open(path: Path) -> tuple[pq.ParquetFile, Shapes]:
    """Open one file and check its schema version, shapes and columns."""
    if not path.is_file():
        raise SampleFileError(f"{path}: sample file not found; run `dvc repro preprocess` to create it")
    try:
        pf = pq.ParquetFile(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise SampleFileError(f"{path}: not a readable Parquet file ({exc})") from None
    meta = pf.schema_arrow.metadata or {}
    version = meta.get(META_SCHEMA_VERSION)
    if version != SCHEMA_VERSION.encode():
        found = version.decode() if version else "none"
        raise SampleFileError(
            f"{path}: samples schema version {found}, expected {SCHEMA_VERSION} (re-run the preprocess stage)"
        )
    try:
        shapes = Shapes.from_json(meta[META_SHAPES])
    except (KeyError, TypeError, ValueError):
        raise SampleFileError(f"{path}: metadata {META_SHAPES.decode()!r} missing or not valid shapes json") from None
    expected = arrow_schema(shapes)
    if not pf.schema_arrow.remove_metadata().equals(expected):
        raise SampleFileError(
            f"{path}: columns do not match schema version {SCHEMA_VERSION} with shapes {shapes.to_json()}"
        )
    return pf, shapes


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


def load_samples(paths: str | Path | Sequence[str | Path]) -> SampleSet:
    """Load one or more samples files (same shapes) in the given order; see the module docstring."""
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
    for pf, _ in opened:
        _fill(pf, arrays, start)
        start += pf.metadata.num_rows
    meta = pl.concat([pl.from_arrow(pq.read_table(p, columns=list(META_COLUMNS))) for p in paths])
    tensors = {name: torch.from_numpy(a) for name, a in arrays.items()}
    tensors["target"] = tensors["future"][:, -1].clone()
    tensors["sample_id"] = torch.arange(n, dtype=torch.int64)
    return SampleSet(tensors={k: tensors[k] for k in BATCH_KEYS}, meta=meta, shapes=shapes)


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
