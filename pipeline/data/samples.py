"""Turning validated INTERACTION tracks into model samples, streamed into one Parquet file.

Timing: observation frames 1..10 (1 s at 10 Hz), current frame t_c = 10, future frames 11..40
(30 steps, 3 s); the label is the target's position at frame 40.

Targets (documented rules; both depend only on the file's content and the params, not on the
order of rows or on how cases are chunked):

- train: every ``car`` whose track covers all 40 frames. When a case has more than
  ``preprocess.max_targets_per_case`` of them, the ones kept are those with the smallest
  ``splitmix64(splitmix64(splitmix64(seed) ^ case_id) ^ track_id)`` (``seed`` =
  ``preprocess.seed``). Cars with incomplete tracks, complete cars over the cap and cases
  without any complete car are counted in :class:`SampleSummary`, never silently lost.
- val: one target per case, the complete-track car closest (Euclidean, at t_c) to the centroid
  of all agents present at t_c; ties go to the lowest track id.

Frame: everything is in the target frame at t_c (``pipeline.data.frames``): origin at the target's
position at frame 10, +y along its yaw ``psi_rad`` at frame 10, +x lateral to the right; local
headings are math angles in (x, y) (the target at t_c points along +pi/2).

Agents (``agents`` [A, T=10, F=9], ``agents_valid`` [A, T]): slot 0 is the target, then the
``max_agents - 1`` other agents (cars and pedestrians/bicycles) observed in frames 1..10,
nearest first. The distance of an agent is taken between its LAST observed position in frames
1..10 (its t_c position when present at t_c) and the target's position at t_c, so agents that
left before t_c are included by where they were last seen; agents first seen after t_c are
excluded. Ties go to the lower track id (cars before pedestrians). Unused slots and frames where
an agent is absent are invalid and all-zero. Features (:data:`FEATURES`): local x, y (m), local
vx, vy (m/s), cos and sin of the local heading, length, width (m), is_vehicle (1 car, 0
pedestrian/bicycle). Cars use ``psi_rad``; pedestrians/bicycles have no yaw: their heading is
the direction of (vx, vy) (``atan2(0, 0) = 0``, i.e. world east, when standing), length = width = 0.

Per-sample scalars: ``speed_now``/``speed_final`` = |(vx, vy)| of the target at frames 10/40
(m/s); ``heading_now``/``heading_final`` = its yaw ``psi_rad`` at frames 10/40 in the local frame
(rad; ``heading_now`` is pi/2 by construction). ``origin_x``, ``origin_y``, ``origin_psi``: the
target's world pose at t_c (m, rad) to map local results back with ``frames.local_to_world``.

Map: ``raster`` [C, H, W] uint8 from a patch function (``pipeline.data.raster.crop_patches`` bound to
the scenario's world raster), called once per chunk of cases on all of its samples.

Storage (:func:`arrow_schema`): the list-valued columns are ``fixed_size_list`` flattened
row-major (``agents`` [A, T, F] float32, ``agents_valid`` [A, T] bool, ``future`` [30, 2]
float32), except ``raster``, which is ``fixed_size_binary(C*H*W)`` holding the row-major
[C, H, W] uint8 bytes: Parquet writes/reads a list<uint8> of 28,014 values per sample element by
element (about 300 samples/s), a binary value as one blob (5-7x faster).

Implementation: the rows are sorted once; each chunk of cases is scattered into dense arrays
[cases, tracks, 40, ...] and all samples of the chunk are built with numpy indexing (no Python
loop over samples or rows). Each chunk becomes one Parquet row group written through
``pipeline.io.atomic_path``, so memory stays bounded by the chunk size (plus the file's tracks)
and a kill leaves no partial file.
"""
from __future__ import annotations

import json
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
from pydantic import AfterValidator

from pipeline.data.frames import heading_to_local, vector_to_local, world_to_local
from pipeline.data.interaction import CAR, N_FRAMES
from pipeline.errors import InputError
from pipeline.io import atomic_path
from pipeline.params import Number, Section, Seed, params_hash, parse_value, problem

SCHEMA_VERSION = "1"
META_SCHEMA_VERSION = b"h2c.schema_version"
META_PARAMS_HASH = b"h2c.params_hash"
META_PARAMS = b"h2c.params"
META_SHAPES = b"h2c.shapes"

T_CURRENT = 10  # frame id of t_c
T_OBS = T_CURRENT  # observed frames 1..10
T_FUTURE = N_FRAMES - T_CURRENT  # frames 11..40
FEATURES: tuple[str, ...] = ("x", "y", "vx", "vy", "cos_heading", "sin_heading", "length", "width", "is_vehicle")
N_FEATURES = len(FEATURES)
SPLITS = ("train", "val")

#: Raster extent in the target frame (m): lateral x, longitudinal y.
LATERAL_EXTENT = (-23.0, 23.0)
LONGITUDINAL_EXTENT = (-12.0, 75.0)

#: ``patches(origin_xy [N, 2] float64 m, origin_psi [N] float64 rad) -> uint8 [N, C, H, W]``.
PatchFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

DEFAULT_CHUNK_CASES = 256

#: Keys that only set a check (they do not change the samples), left out of the params hash.
CHECK_ONLY_KEYS: tuple[str, ...] = ("max_off_map_share",)
#: Default largest share of a split's targets allowed off the map's drivable area.
DEFAULT_MAX_OFF_MAP_SHARE = 0.05
MIN_RESOLUTION = 0.1  # m per pixel (870 x 460 pixels per channel)
MAX_RESOLUTION = 23.0  # m per pixel (2 columns)
MAX_AGENTS = 1000
_BULK_COLUMNS = ("agents", "agents_valid", "future", "raster")


@dataclass(frozen=True)
class Shapes:
    """Per-sample array shapes: agents [A, T, F], raster [C, H, W]."""

    A: int
    T: int
    F: int
    C: int
    H: int
    W: int

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str | bytes) -> Shapes:
        return cls(**json.loads(text))


def _whole_pixels(res: float) -> float:
    lateral = LATERAL_EXTENT[1] - LATERAL_EXTENT[0]
    if abs(lateral / res - round(lateral / res)) > 1e-6:
        raise problem(f"expected a resolution that divides the lateral raster extent ({lateral:g} m, centred on the "
                      "target) into whole pixels: 2.0, 1.0, 0.5, 0.25, ... (46 m / k)")
    return res


class PreprocessConfig(Section):
    """The ``preprocess:`` section of params.yaml, checked."""

    raster_resolution: Annotated[Number(low=MIN_RESOLUTION, high=MAX_RESOLUTION), AfterValidator(_whole_pixels)]  # m/pixel
    max_agents: Number(integer=True, low=1, high=MAX_AGENTS)  # agent slots per sample, target included
    max_targets_per_case: Number(integer=True, low=1, high=MAX_AGENTS)  # train split cap
    seed: Seed  # train target choice
    max_off_map_share: Number(low=0.0, high=1.0) = DEFAULT_MAX_OFF_MAP_SHARE  # a check, not a sample setting (not hashed)

    @classmethod
    def from_params(cls, section: dict[str, Any], source: str = "params.yaml") -> PreprocessConfig:
        """Build from the ``preprocess`` mapping; :class:`ParamsError` names a missing/bad/unknown key."""
        return parse_value(cls, section, "preprocess", source)

    def raster_hw(self) -> tuple[int, int]:
        """Raster rows (longitudinal) and columns (lateral) at this resolution."""
        h = round((LONGITUDINAL_EXTENT[1] - LONGITUDINAL_EXTENT[0]) / self.raster_resolution)
        w = round((LATERAL_EXTENT[1] - LATERAL_EXTENT[0]) / self.raster_resolution)
        return h, w

    def shapes(self, n_channels: int) -> Shapes:
        h, w = self.raster_hw()
        return Shapes(A=self.max_agents, T=T_OBS, F=N_FEATURES, C=n_channels, H=h, W=w)


@dataclass
class SampleSummary:
    """What one file produced and what was skipped on purpose (counts)."""

    scenario: str
    split: str
    rows: int = 0
    cases: int = 0
    tracks: int = 0  # agents (cars + pedestrians/bicycles), counted per case
    cars: int = 0
    complete_cars: int = 0  # cars present in all 40 frames
    samples: int = 0
    incomplete_cars: int = 0  # cars never used as targets: track misses frames of 1..40
    complete_cars_unused: int = 0  # complete cars not chosen (train: over the cap; val: one per case)
    cases_without_target: int = 0  # cases with no complete car (no sample)
    off_map: int = 0  # targets whose position at t_c lies off the map's drivable area

    def lines(self) -> list[str]:
        """Human-readable report of the counts."""
        return [
            f"{self.scenario} {self.split}: {self.samples} samples from {self.cases} cases "
            f"({self.rows} rows, {self.tracks} agents, {self.cars} cars, {self.complete_cars} with complete tracks)",
            f"  skipped on purpose: {self.incomplete_cars} cars with incomplete tracks (not targets), "
            f"{self.complete_cars_unused} complete cars not chosen as targets, "
            f"{self.cases_without_target} cases without a complete car"
            + (f"; {self.off_map} targets off the drivable area" if self.off_map else ""),
        ]


def stage_params(preprocess: dict[str, Any], scenario: str) -> dict[str, Any]:
    """The parameters that determine one scenario's samples (hashed into the file): the ``preprocess``
    section without its check-only keys (:data:`CHECK_ONLY_KEYS`), and the scenario."""
    return {"preprocess": {k: v for k, v in preprocess.items() if k not in CHECK_ONLY_KEYS}, "scenario": scenario}


def arrow_schema(shapes: Shapes) -> pa.Schema:
    """Parquet schema of a samples file (one row per sample; lists flattened row-major)."""
    a_t = shapes.A * shapes.T
    return pa.schema(
        [
            ("scenario", pa.string()),
            ("split", pa.string()),
            ("case_id", pa.int64()),
            ("track_id", pa.int64()),
            ("origin_x", pa.float64()),
            ("origin_y", pa.float64()),
            ("origin_psi", pa.float64()),
            ("speed_now", pa.float32()),
            ("speed_final", pa.float32()),
            ("heading_now", pa.float32()),
            ("heading_final", pa.float32()),
            ("agents", pa.list_(pa.float32(), a_t * shapes.F)),
            ("agents_valid", pa.list_(pa.bool_(), a_t)),
            ("future", pa.list_(pa.float32(), T_FUTURE * 2)),
            ("raster", pa.binary(shapes.C * shapes.H * shapes.W)),
        ]
    )


# --------------------------------------------------------------------------- target choice

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


def splitmix64(x: np.ndarray) -> np.ndarray:
    """The splitmix64 finaliser on uint64 arrays (wrapping arithmetic)."""
    x = np.asarray(x, dtype=np.uint64) + _GOLDEN
    x = (x ^ (x >> np.uint64(30))) * _MIX1
    x = (x ^ (x >> np.uint64(27))) * _MIX2
    return x ^ (x >> np.uint64(31))


def target_priority(seed: int, case_id: np.ndarray, track_id: np.ndarray) -> np.ndarray:
    """Train-target priority (uint64, smaller is chosen first) of cars ``track_id`` in cases ``case_id``."""
    case_u = np.asarray(case_id, dtype=np.int64).view(np.uint64)
    track_u = np.asarray(track_id, dtype=np.int64).view(np.uint64)
    base = splitmix64(np.full(np.shape(case_u), seed, dtype=np.uint64))
    return splitmix64(splitmix64(base ^ case_u) ^ track_u)


# --------------------------------------------------------------------------- dense chunks


@dataclass
class _Dense:
    """One chunk of cases as dense arrays; K tracks per case (padding never present)."""

    case_id: np.ndarray  # [n] int64
    track_id: np.ndarray  # [n, K] int64 (number part; pedestrians 'P12' -> 12)
    is_car: np.ndarray  # [n, K] bool
    present: np.ndarray  # [n, K, 40] bool
    xy: np.ndarray  # [n, K, 40, 2] float64, world m
    v: np.ndarray  # [n, K, 40, 2] float64, world m/s
    psi: np.ndarray  # [n, K, 40] float64, world rad (pedestrians: velocity direction)
    size: np.ndarray  # [n, K, 40, 2] float32, length/width m (pedestrians 0)

    @property
    def complete(self) -> np.ndarray:
        """[n, K] bool: cars present in all 40 frames (the possible targets)."""
        return self.is_car & self.present.all(axis=-1)


def _new_case(case: np.ndarray) -> np.ndarray:
    """Per row of case-sorted ``case`` ids: True where a case starts."""
    new = np.empty(len(case), dtype=bool)
    new[:1] = True
    new[1:] = case[1:] != case[:-1]
    return new


def _sorted_tracks(tracks: pl.DataFrame) -> tuple[pl.DataFrame, np.ndarray, np.ndarray]:
    """The columns used, rows sorted by case, (cars first, track number), frame; plus each case's
    first row (and the end) and, per sorted row, the track's index within its case."""
    df = tracks.select(
        "case_id",
        pl.col("track_id").str.strip_prefix("P").cast(pl.Int64).alias("track_num"),
        (pl.col("agent_type") == CAR).alias("is_car"),
        (pl.col("frame_id") - 1).cast(pl.Int32).alias("frame"),
        "x", "y", "vx", "vy", "psi_rad", "length", "width",
    ).sort("case_id", "is_car", "track_num", "frame", descending=[False, True, False, False])
    case = df["case_id"].to_numpy()
    new_case = _new_case(case)
    track_key = df.select(pl.struct("case_id", "is_car", "track_num").rle_id()).to_series().to_numpy()
    case_start = np.flatnonzero(new_case)
    case_of_row = np.cumsum(new_case) - 1
    track_in_case = (track_key - track_key[case_start][case_of_row]).astype(np.int32)
    return df, np.append(case_start, len(case)), track_in_case


def _dense_chunk(rows: pl.DataFrame, track_in_case: np.ndarray, min_tracks: int) -> _Dense:
    """Sorted rows of whole cases (:func:`_sorted_tracks`) as dense arrays."""
    case = rows["case_id"].to_numpy()
    new_case = _new_case(case)
    ci = np.cumsum(new_case) - 1
    n, k = int(ci[-1]) + 1, max(int(track_in_case.max()) + 1, min_tracks)
    fi = rows["frame"].to_numpy()
    is_car_row = rows["is_car"].to_numpy()
    vx, vy = rows["vx"].to_numpy(), rows["vy"].to_numpy()
    psi_row = np.where(is_car_row, rows["psi_rad"].fill_null(0.0).to_numpy(), np.arctan2(vy, vx))
    idx = (ci, track_in_case, fi)
    present = np.zeros((n, k, N_FRAMES), dtype=bool)
    present[idx] = True
    xy = np.zeros((n, k, N_FRAMES, 2))
    xy[idx] = np.stack([rows["x"].to_numpy(), rows["y"].to_numpy()], axis=-1)
    v = np.zeros((n, k, N_FRAMES, 2))
    v[idx] = np.stack([vx, vy], axis=-1)
    psi = np.zeros((n, k, N_FRAMES))
    psi[idx] = psi_row
    size = np.zeros((n, k, N_FRAMES, 2), dtype=np.float32)
    size[idx] = np.where(
        is_car_row[:, None],
        np.stack([rows["length"].fill_null(0.0).to_numpy(), rows["width"].fill_null(0.0).to_numpy()], axis=-1),
        0.0,
    )
    track_id = np.full((n, k), -1, dtype=np.int64)
    track_id[ci, track_in_case] = rows["track_num"].to_numpy()
    is_car = np.zeros((n, k), dtype=bool)
    is_car[ci, track_in_case] = is_car_row
    return _Dense(case[new_case], track_id, is_car, present, xy, v, psi, size)


def _choose_targets(d: _Dense, split: str, cfg: PreprocessConfig) -> np.ndarray:
    """Boolean [n, K]: which tracks of each case are targets (see the module docstring)."""
    complete = d.complete
    n, k = complete.shape
    chosen = np.zeros_like(complete)
    rows = np.arange(n)[:, None]
    if split == "train":
        priority = target_priority(cfg.seed, np.broadcast_to(d.case_id[:, None], (n, k)), d.track_id)
        priority[~complete] = np.iinfo(np.uint64).max
        order = np.argsort(priority, axis=1, kind="stable")[:, : cfg.max_targets_per_case]
        chosen[rows, order] = np.take_along_axis(complete, order, axis=1)
    else:
        now = T_CURRENT - 1
        here = d.present[:, :, now]
        centroid = (d.xy[:, :, now] * here[..., None]).sum(axis=1) / np.maximum(here.sum(axis=1), 1)[:, None]
        dist = np.linalg.norm(d.xy[:, :, now] - centroid[:, None], axis=-1)
        dist[~complete] = np.inf
        best = np.argmin(dist, axis=1)
        chosen[np.arange(n), best] = complete[np.arange(n), best]
    return chosen


def _build(d: _Dense, chosen: np.ndarray, cfg: PreprocessConfig) -> dict[str, np.ndarray]:
    """Arrays of all samples of a chunk, in (case, track) order, target frame at t_c."""
    cs, ks = np.nonzero(chosen)
    s = len(cs)
    now = T_CURRENT - 1
    origin = d.xy[cs, ks, now]  # [S, 2]
    psi_c = d.psi[cs, ks, now]  # [S]

    observed = d.present[:, :, :T_OBS]  # [n, K, 10]
    seen = observed.any(axis=-1)
    last = T_OBS - 1 - np.argmax(observed[..., ::-1], axis=-1)  # last observed frame index
    last_xy = np.take_along_axis(d.xy[:, :, :T_OBS], last[..., None, None], axis=2)[:, :, 0]  # [n, K, 2]
    dist = np.linalg.norm(last_xy[cs] - origin[:, None], axis=-1)  # [S, K]
    dist[~seen[cs]] = np.inf
    dist[np.arange(s), ks] = -1.0  # the target takes slot 0
    slots = np.argsort(dist, axis=1, kind="stable")[:, : cfg.max_agents]  # [S, A]
    slot_ok = np.isfinite(np.take_along_axis(dist, slots, axis=1))
    c2 = cs[:, None]
    sel = (c2, slots, slice(0, T_OBS))
    valid = d.present[sel] & slot_ok[..., None]  # [S, A, 10]
    o3, p3 = origin[:, None, None], psi_c[:, None, None]
    heading = heading_to_local(d.psi[sel], p3)
    feats = np.concatenate(
        [
            world_to_local(d.xy[sel], o3, p3),
            vector_to_local(d.v[sel], p3),
            np.cos(heading)[..., None],
            np.sin(heading)[..., None],
            d.size[sel],
            np.broadcast_to(d.is_car[c2, slots][..., None, None], valid.shape + (1,)),
        ],
        axis=-1,
    ).astype(np.float32)
    feats[~valid] = 0.0

    future = world_to_local(d.xy[cs, ks, T_CURRENT:], origin[:, None], psi_c[:, None])
    last_frame = N_FRAMES - 1
    return {
        "case_id": d.case_id[cs],
        "track_id": d.track_id[cs, ks],
        "origin_x": origin[:, 0],
        "origin_y": origin[:, 1],
        "origin_psi": psi_c,
        "speed_now": np.linalg.norm(d.v[cs, ks, now], axis=-1).astype(np.float32),
        "speed_final": np.linalg.norm(d.v[cs, ks, last_frame], axis=-1).astype(np.float32),
        "heading_now": heading_to_local(psi_c, psi_c).astype(np.float32),
        "heading_final": heading_to_local(d.psi[cs, ks, last_frame], psi_c).astype(np.float32),
        "agents": feats,
        "agents_valid": valid,
        "future": future.astype(np.float32),
    }


def _count(summary: SampleSummary, d: _Dense, chosen: np.ndarray) -> None:
    exists = d.present.any(axis=-1)
    complete = d.complete
    cars = d.is_car & exists
    summary.cases += len(d.case_id)
    summary.tracks += int(exists.sum())
    summary.cars += int(cars.sum())
    summary.complete_cars += int(complete.sum())
    summary.samples += int(chosen.sum())
    summary.incomplete_cars += int((cars & ~complete).sum())
    summary.complete_cars_unused += int((complete & ~chosen).sum())
    summary.cases_without_target += int((~complete.any(axis=1)).sum())


def _table(arrays: dict[str, np.ndarray], raster: np.ndarray, scenario: str, split: str, schema: pa.Schema) -> pa.Table:
    s = len(arrays["case_id"])

    def fixed(a: np.ndarray, name: str) -> pa.FixedSizeListArray:
        flat = pa.array(np.ascontiguousarray(a).reshape(-1), type=schema.field(name).type.value_type)
        return pa.FixedSizeListArray.from_arrays(flat, schema.field(name).type.list_size)

    columns: dict[str, pa.Array] = {
        "scenario": pa.repeat(pa.scalar(scenario, pa.string()), s),
        "split": pa.repeat(pa.scalar(split, pa.string()), s),
    }
    for name in ("case_id", "track_id", "origin_x", "origin_y", "origin_psi",
                 "speed_now", "speed_final", "heading_now", "heading_final"):
        columns[name] = pa.array(arrays[name], schema.field(name).type)
    for name in ("agents", "agents_valid", "future"):
        columns[name] = fixed(arrays[name], name)
    raster = np.ascontiguousarray(raster)
    columns["raster"] = pa.FixedSizeBinaryArray.from_buffers(schema.field("raster").type, s, [None, pa.py_buffer(raster)])
    return pa.Table.from_pydict(columns, schema=schema)


def write_samples(
    tracks: pl.DataFrame,
    out_path: str | Path,
    *,
    scenario: str,
    split: str,
    preprocess: dict[str, Any],
    patches: PatchFn,
    n_channels: int,
    chunk_cases: int = DEFAULT_CHUNK_CASES,
    on_cases: Callable[[int], None] | None = None,
    drivable: Callable[[np.ndarray], np.ndarray] | None = None,
    source: str | Path | None = None,
) -> SampleSummary:
    """Build all samples of one validated track file (:func:`pipeline.data.interaction.read_tracks`) and
    write them to ``out_path`` (Parquet, zstd, one row group per chunk of ``chunk_cases`` cases),
    atomically. ``preprocess`` is the params section (hashed into the file metadata with the
    scenario); ``patches`` crops the map raster (uint8 [N, n_channels, H, W]); ``on_cases(k)`` is
    called after each chunk with its number of cases (progress). Returns the counts.

    Refused, leaving no file (:class:`~pipeline.errors.InputError` naming ``source``, the track file,
    when given): a split that yields 0 samples; a derived value (features, future, speeds) that is not
    finite; and, when ``drivable(world_xy [N, 2]) -> bool [N]`` is given, more than
    ``preprocess.max_off_map_share`` of the targets off the map's drivable area at t_c.
    """
    if split not in SPLITS:
        raise ValueError(f"split {split!r}: expected one of {', '.join(SPLITS)}")
    cfg = PreprocessConfig.from_params(preprocess)
    where = f"{source}: " if source is not None else ""
    shapes = cfg.shapes(n_channels)
    schema = arrow_schema(shapes)
    stage = stage_params(preprocess, scenario)
    schema = schema.with_metadata(
        {
            META_SCHEMA_VERSION: SCHEMA_VERSION.encode(),
            META_PARAMS_HASH: params_hash(stage).encode(),
            META_PARAMS: json.dumps(stage, sort_keys=True).encode(),
            META_SHAPES: shapes.to_json().encode(),
        }
    )
    summary = SampleSummary(scenario=scenario, split=split, rows=tracks.height)
    df, case_start, track_in_case = _sorted_tracks(tracks)
    n_cases = len(case_start) - 1
    # Dictionary encoding and statistics on the list/binary columns cost most of the write time
    # and buy nothing (the columns are read whole): only the small columns get them.
    small = [f.name for f in schema if f.name not in _BULK_COLUMNS]
    # Row groups are written by one background thread (pyarrow releases the GIL) while the next
    # chunk is built: at most two chunks are in memory.
    with (
        atomic_path(out_path) as tmp,
        pq.ParquetWriter(tmp, schema, compression="zstd", use_dictionary=["scenario", "split"],
                         write_statistics=small) as writer,
        ThreadPoolExecutor(max_workers=1, thread_name_prefix="parquet-writer") as pool,
    ):
        pending: Future[None] | None = None
        for c0 in range(0, n_cases, chunk_cases):
            c1 = min(c0 + chunk_cases, n_cases)
            r0, r1 = int(case_start[c0]), int(case_start[c1])
            dense = _dense_chunk(df.slice(r0, r1 - r0), track_in_case[r0:r1], cfg.max_agents)
            chosen = _choose_targets(dense, split, cfg)
            _count(summary, dense, chosen)
            if chosen.any():
                with np.errstate(over="ignore", invalid="ignore"):  # absurd values: refused just below
                    arrays = _build(dense, chosen, cfg)
                _check_finite(arrays, where, scenario, split)
                if drivable is not None:
                    origin_xy = np.stack([arrays["origin_x"], arrays["origin_y"]], axis=-1)
                    summary.off_map += int((~np.asarray(drivable(origin_xy), dtype=bool)).sum())
                raster = patches(np.stack([arrays["origin_x"], arrays["origin_y"]], axis=-1), arrays["origin_psi"])
                expected = (len(arrays["case_id"]), shapes.C, shapes.H, shapes.W)
                if raster.shape != expected or raster.dtype != np.uint8:
                    raise ValueError(f"patch function returned {raster.dtype} {raster.shape}; expected uint8 {expected}")
                table = _table(arrays, raster, scenario, split, schema)
                if pending is not None:
                    pending.result()
                pending = pool.submit(writer.write_table, table)
            if on_cases is not None:
                on_cases(c1 - c0)
        if pending is not None:
            pending.result()
        _check_summary(summary, cfg, where, drivable is not None)
    return summary


def _check_finite(arrays: dict[str, np.ndarray], where: str, scenario: str, split: str) -> None:
    """Every derived value must be finite (the reader's ranges make this hold; a last guard)."""
    for name, a in arrays.items():
        if a.dtype.kind != "f":
            continue
        bad = ~np.isfinite(a.reshape(len(a), -1)).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InputError(
                f"{where}{scenario} {split}: case {arrays['case_id'][i]}, track {arrays['track_id'][i]}: "
                f"derived {name!r} is not finite ({int(bad.sum())} samples); expected plausible positions, "
                "velocities and sizes"
            )


def _check_summary(summary: SampleSummary, cfg: PreprocessConfig, where: str, checked_map: bool) -> None:
    """No empty split; at most ``cfg.max_off_map_share`` of the targets off the drivable area."""
    if summary.samples == 0:
        raise InputError(
            f"{where}0 samples for {summary.scenario} {summary.split} ({summary.cases} cases, {summary.cars} cars, "
            f"{summary.complete_cars} with complete tracks); expected at least one 'car' present in all "
            f"{N_FRAMES} frames of a case"
        )
    share = summary.off_map / summary.samples
    if checked_map and share > cfg.max_off_map_share:
        raise InputError(
            f"{where}{summary.scenario} {summary.split}: {share:.1%} of the targets ({summary.off_map} of "
            f"{summary.samples}) lie off the map's drivable area, more than preprocess.max_off_map_share = "
            f"{cfg.max_off_map_share:g}; are these tracks of another scenario or in another coordinate frame? "
            "(raise preprocess.max_off_map_share to accept them)"
        )
