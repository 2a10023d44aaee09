"""Reading and validating INTERACTION v1.2 track files (``<SCENARIO>_train.csv`` / ``_val.csv``).

Layout (one row per agent and frame): ``case_id, track_id, frame_id, timestamp_ms, agent_type,
x, y, vx, vy, psi_rad, length, width``. Units: metres (x, y in the map's local frame, x east,
y north), m/s (vx, vy), rad (psi_rad, counter-clockwise from +x), milliseconds. 40 frames per
case (``frame_id`` 1..40, 10 Hz). ``case_id`` is written as a float (``1.0``). Vehicles have
``agent_type == "car"`` and an integer ``track_id``; pedestrians/bicycles have
``agent_type == "pedestrian/bicycle"``, ``track_id`` like ``P12`` and empty ``psi_rad``,
``length`` and ``width``.

:func:`read_tracks` reads a file with an explicit schema and checks it; every problem raises
:class:`InteractionFormatError` naming the file, the offending data rows (``data row N`` is the
N-th row after the header, i.e. CSV line N + 1; both are given) or case, the column and what was
expected. Nothing is dropped or repaired here.

Before parsing, the file's bytes are scanned in bounded chunks (:func:`_scan_bytes`): a NUL
byte, invalid UTF-8, a line longer than :data:`MAX_LINE_BYTES` or a row with another number of
fields than the header is reported with its CSV line, so a corrupt or huge non-CSV file never
reaches the parser (whose memory would grow with the longest line). Values are checked for
plausibility, not only finiteness (:data:`LIMITS`; positions also against the map's area when
the caller gives ``bounds``), and ``timestamp_ms`` must advance 100 ms per frame within a case.
"""
from __future__ import annotations

import codecs
from pathlib import Path

import numpy as np
import polars as pl

from pipeline.errors import InputError, clip, cut
from pipeline.io import atomic_path

N_FRAMES = 40
CAR = "car"
PEDESTRIAN = "pedestrian/bicycle"
AGENT_TYPES = (CAR, PEDESTRIAN)

#: Column name -> dtype as read from the CSV (``case_id`` is converted to Int64 after checking).
CSV_SCHEMA: dict[str, pl.DataType] = {
    "case_id": pl.Float64(),
    "track_id": pl.String(),
    "frame_id": pl.Int64(),
    "timestamp_ms": pl.Int64(),
    "agent_type": pl.String(),
    "x": pl.Float64(),
    "y": pl.Float64(),
    "vx": pl.Float64(),
    "vy": pl.Float64(),
    "psi_rad": pl.Float64(),
    "length": pl.Float64(),
    "width": pl.Float64(),
}
COLUMNS: tuple[str, ...] = tuple(CSV_SCHEMA)

#: Columns that must be finite in every row / additionally in every car row.
REQUIRED_ALL = ("x", "y", "vx", "vy")
REQUIRED_CAR = ("psi_rad", "length", "width")

#: Plausible ranges (inclusive; length/width exclude 0) of the measurements, checked per row:
#: |x|, |y| (m), |vx|, |vy| and the speed (m/s), |psi_rad| (rad), car length and width (m).
LIMITS: dict[str, float] = {
    "position": 1e7,  # absolute |x|, |y|: beyond any local or UTM map frame
    "speed": 100.0,  # 360 km/h
    "psi_rad": 2 * np.pi + 1e-6,
    "length": 30.0,
    "width": 6.0,
}
#: What a real vehicle's track cannot do between two consecutive frames (100 ms); each is an error naming the
#: file, case, track and frame (:func:`_check_motion`). The simulator's tracks stay far inside them (position
#: against velocity: at most 5 mm per frame; acceleration: at most 6.6 m/s^2).
MOTION_LIMITS: dict[str, float] = {
    "jump_m": 1.0,  # |displacement - 0.1 s x mean reported velocity| in one frame (a teleport, a swapped row)
    "accel": 20.0,  # |change of the reported velocity| / 0.1 s (m/s^2): 2 g, beyond any car's braking
    "velocity_mismatch": 0.5,  # median over a file's moving steps of that error / the step (vx/vy mislabelled)
    "moving_m": 0.2,  # steps shorter than this (2 m/s) do not count for the median
    "heading_rad": np.pi / 2,  # a car faster than heading_speed moving more than 90 deg off its heading
    "heading_speed": 5.0,
}
#: Most agents in one case: INTERACTION's cases hold at most a few dozen; 20,000 would need gigabytes per case.
MAX_AGENTS_PER_CASE = 1_000
#: Frame spacing of ``timestamp_ms`` (10 Hz).
FRAME_MS = 100
#: Longest CSV line accepted (bytes); INTERACTION rows are about 100 bytes.
MAX_LINE_BYTES = 1024
#: Largest ``case_id``/track number (exact in float64 / int64).
MAX_CASE_ID = 2**53
MAX_TRACK_DIGITS = 18

_SCAN_CHUNK = 1 << 23
_MAX_LISTED = 5
_ROW = "row"  # 1-based data-row index added while validating


class InteractionFormatError(InputError):
    """An INTERACTION track file that does not match the expected layout or content."""


def _rows_text(rows: list[int], total: int) -> str:
    """'data rows 3, 7 (CSV lines 4, 8)' for the first few offending rows, plus how many more."""
    shown = rows[:_MAX_LISTED]
    word = "data row" if total == 1 else "data rows"
    text = f"{word} {', '.join(map(str, shown))} (CSV line{'s' if total > 1 else ''} {', '.join(str(r + 1) for r in shown)})"
    if total > len(shown):
        text += f" and {total - len(shown)} more"
    return text


def _fail_rows(path: Path, bad: pl.DataFrame, column: str, expected: str) -> None:
    """Raise for the rows of ``bad`` (which carries the ``row`` column), if any."""
    if bad.height:
        rows = bad[_ROW].head(_MAX_LISTED).to_list()
        raise InteractionFormatError(
            f"{path}: {_rows_text(rows, bad.height)}, column {column!r}: expected {expected}"
        )


def _cases_text(cases: list[int], total: int) -> str:
    shown = ", ".join(map(str, cases[:_MAX_LISTED]))
    more = f" and {total - _MAX_LISTED} more" if total > _MAX_LISTED else ""
    return f"case{'s' if total > 1 else ''} {shown}{more}"


def _line_of(newlines: np.ndarray, first_line: int, index: int) -> int:
    """CSV line number of byte ``index`` of a chunk whose first byte is on line ``first_line``."""
    return first_line + int(np.searchsorted(newlines, index))


def _scan_bytes(path: Path) -> tuple[int, int] | None:
    """Scan the raw bytes in bounded chunks. Raises for a NUL byte, invalid UTF-8 or an over-long
    line (naming the CSV line); returns the first data line (line >= 2) whose number of fields
    differs from the header's, as ``(line, fields)``, or None (checked after the header)."""
    line = 1  # line number of the current chunk's first byte
    carry_len = carry_commas = 0  # the unfinished line at the end of the previous chunk
    header_fields: int | None = None
    bad_fields: tuple[int, int] | None = None
    quoted = False  # quoted fields may hold commas: leave field counting to the parser
    decoder = codecs.getincrementaldecoder("utf-8")()
    with open(path, "rb") as f:
        while True:
            chunk = f.read(_SCAN_CHUNK)
            final = not chunk
            a = np.frombuffer(chunk, dtype=np.uint8)
            nl = np.flatnonzero(a == 10)
            nul = np.flatnonzero(a == 0)
            if nul.size:
                at = _line_of(nl, line, int(nul[0]))
                raise InteractionFormatError(
                    f"{path}: CSV line {at}: NUL byte (binary data); expected a text CSV file"
                )
            try:
                if final or decoder.getstate()[0] or (a.size and a.max() >= 128):  # ASCII needs no decoding
                    decoder.decode(chunk, final=final)
            except UnicodeDecodeError as exc:
                at = _line_of(nl, line, max(int(exc.start) - 3, 0))
                raise InteractionFormatError(f"{path}: CSV line {at}: not valid UTF-8 text; expected a text CSV file") from None
            if final:
                if carry_len:  # last line without a newline
                    nl_len, nl_commas = np.array([carry_len]), np.array([carry_commas])
                else:
                    break
            else:
                quoted = quoted or bool((a == 34).any())
                comma_pos = np.flatnonzero(a == 44)
                if nl.size:
                    before = np.concatenate([[-1], nl[:-1]])
                    nl_len = nl - before - 1
                    nl_len[0] += carry_len
                    upto = np.searchsorted(comma_pos, nl)  # commas before each newline
                    nl_commas = np.diff(upto, prepend=0)
                    nl_commas[0] += carry_commas
                    carry_len = len(a) - int(nl[-1]) - 1
                    carry_commas = len(comma_pos) - int(upto[-1])
                else:
                    nl_len = nl_commas = np.zeros(0, dtype=np.int64)
                    carry_len += len(a)
                    carry_commas += len(comma_pos)
            too_long = np.flatnonzero(nl_len > MAX_LINE_BYTES)
            if too_long.size or carry_len > MAX_LINE_BYTES:
                at = line + int(too_long[0]) if too_long.size else line + len(nl_len)
                raise InteractionFormatError(
                    f"{path}: CSV line {at} is longer than {MAX_LINE_BYTES} bytes; expected INTERACTION rows "
                    f"({len(COLUMNS)} short fields)"
                )
            if nl_len.size and header_fields is None:
                header_fields = int(nl_commas[0]) + 1
            if not quoted and bad_fields is None and header_fields is not None:
                fields = nl_commas + 1
                wrong = np.flatnonzero(fields != header_fields)
                wrong = wrong[line + wrong >= 2]
                if wrong.size:
                    bad_fields = (line + int(wrong[0]), int(fields[wrong[0]]) if nl_len[wrong[0]] else 0)
            line += len(nl_len)
            if final:
                break
    return bad_fields


def _check_header(path: Path) -> None:
    try:
        header = pl.read_csv(path, n_rows=0, infer_schema=False).columns
    except (pl.exceptions.NoDataError, pl.exceptions.ComputeError) as exc:
        raise InteractionFormatError(f"{path}: not a readable CSV file ({cut(str(exc), 120)})") from None
    missing = [c for c in COLUMNS if c not in header]
    unexpected = [c for c in header if c not in CSV_SCHEMA]
    if missing or unexpected or len(header) != len(set(header)):
        parts = []
        if missing:
            parts.append(f"missing column(s) {', '.join(map(repr, missing))}")
        if unexpected:
            parts.append(f"unexpected column(s) {', '.join(map(clip, unexpected[:_MAX_LISTED]))}")
        if len(header) != len(set(header)):
            parts.append("duplicate column names")
        raise InteractionFormatError(
            f"{path}: header (CSV line 1): {'; '.join(parts)}; expected the columns {', '.join(COLUMNS)}"
        )


def _locate_parse_error(path: Path) -> None:
    """Re-read as text and raise for the first cell that does not parse as its column's dtype."""
    raw = pl.read_csv(path, infer_schema=False).with_row_index(_ROW, offset=1)
    for column, dtype in CSV_SCHEMA.items():
        if dtype == pl.String():
            continue
        text = pl.col(column)
        bad = raw.filter(
            text.is_not_null() & (text.str.strip_chars() != "") & text.cast(dtype, strict=False).is_null()
        )
        kind = "an integer" if dtype == pl.Int64() else "a number"
        if dtype == pl.Int64() and bad.height:
            kind += " in the int64 range"
        _fail_rows(path, bad, column, f"{kind}, found {clip(bad[column][0])}" if bad.height else kind)


def _read_typed(path: Path) -> pl.DataFrame:
    try:
        return pl.scan_csv(path, schema_overrides=CSV_SCHEMA).with_row_index(_ROW, offset=1).collect()
    except pl.exceptions.PolarsError as exc:
        try:
            _locate_parse_error(path)
        except pl.exceptions.PolarsError:
            pass
        raise InteractionFormatError(f"{path}: could not be parsed as CSV: {cut(' '.join(str(exc).split()), 160)}") from None


def _check_rows(path: Path, df: pl.DataFrame) -> None:
    """Per-row checks: identifiers, agent types, finite values, frame range."""
    for column in ("case_id", "track_id", "frame_id", "timestamp_ms", "agent_type"):
        _fail_rows(path, df.filter(pl.col(column).is_null()), column, "a value (found an empty cell)")
    _fail_rows(
        path,
        df.filter(pl.col("case_id").is_nan() | (pl.col("case_id") != pl.col("case_id").floor())),
        "case_id",
        "a whole number (e.g. 1.0)",
    )
    _fail_rows(
        path,
        df.filter((pl.col("case_id") < 0) | (pl.col("case_id") > MAX_CASE_ID)),
        "case_id",
        f"a whole number in 0..{MAX_CASE_ID}",
    )
    _fail_rows(
        path,
        df.filter(~pl.col("agent_type").is_in(AGENT_TYPES)),
        "agent_type",
        f"one of {', '.join(map(repr, AGENT_TYPES))}",
    )
    is_car = pl.col("agent_type") == CAR
    _fail_rows(
        path,
        df.filter(is_car & ~pl.col("track_id").str.contains(rf"^[0-9]{{1,{MAX_TRACK_DIGITS}}}$")),
        "track_id",
        f"an integer track id (at most {MAX_TRACK_DIGITS} digits) in a 'car' row",
    )
    _fail_rows(
        path,
        df.filter(~is_car & ~pl.col("track_id").str.contains(rf"^P[0-9]{{1,{MAX_TRACK_DIGITS}}}$")),
        "track_id",
        f"a track id like 'P12' (at most {MAX_TRACK_DIGITS} digits) in a {PEDESTRIAN!r} row",
    )
    for column in REQUIRED_ALL:
        value = pl.col(column)
        _fail_rows(path, df.filter(value.is_null() | ~value.is_finite()), column, "a finite number (found empty/NaN/inf)")
    for column in REQUIRED_CAR:
        value = pl.col(column)
        _fail_rows(
            path,
            df.filter(is_car & (value.is_null() | ~value.is_finite())),
            column,
            "a finite number in a 'car' row (found empty/NaN/inf)",
        )
    _fail_rows(
        path,
        df.filter((pl.col("frame_id") < 1) | (pl.col("frame_id") > N_FRAMES)),
        "frame_id",
        f"an integer in 1..{N_FRAMES}",
    )
    _check_plausible(path, df, is_car)


def _check_plausible(path: Path, df: pl.DataFrame, is_car: pl.Expr) -> None:
    """Finite values can still be absurd (1e308 overflows every derived feature): physical ranges."""
    lim = LIMITS
    for column in ("x", "y"):
        _fail_rows(path, df.filter(pl.col(column).abs() > lim["position"]), column,
                   f"a coordinate within +-{lim['position']:g} m (map frame)")
    for column in ("vx", "vy"):
        _fail_rows(path, df.filter(pl.col(column).abs() > lim["speed"]), column,
                   f"a velocity component within +-{lim['speed']:g} m/s")
    _fail_rows(path, df.filter((pl.col("vx") ** 2 + pl.col("vy") ** 2).sqrt() > lim["speed"]), "vx",
               f"a speed |(vx, vy)| of at most {lim['speed']:g} m/s")
    _fail_rows(path, df.filter(is_car & (pl.col("psi_rad").abs() > lim["psi_rad"])), "psi_rad",
               "a heading within +-2 pi rad in a 'car' row")
    for column in ("length", "width"):
        value = pl.col(column)
        _fail_rows(path, df.filter(is_car & ((value <= 0) | (value > lim[column]))), column,
                   f"a {column} in (0, {lim[column]:g}] m in a 'car' row")


def _check_bounds(path: Path, df: pl.DataFrame, bounds: tuple[float, float, float, float]) -> None:
    """Positions within the map's area ``bounds = (x_min, y_min, x_max, y_max)`` (m)."""
    x0, y0, x1, y1 = bounds
    area = f"within the map's area (x {x0:.0f}..{x1:.0f} m, y {y0:.0f}..{y1:.0f} m, margin included)"
    _fail_rows(path, df.filter((pl.col("x") < x0) | (pl.col("x") > x1)), "x", f"an x {area}")
    _fail_rows(path, df.filter((pl.col("y") < y0) | (pl.col("y") > y1)), "y", f"a y {area}")


def _check_timestamps(path: Path, df: pl.DataFrame) -> None:
    """Within a case, ``timestamp_ms`` advances :data:`FRAME_MS` per frame (the same offset on every row)."""
    offset = (pl.col("timestamp_ms") - FRAME_MS * pl.col("frame_id")).alias("offset")
    first = df.select("case_id", offset, _ROW).group_by("case_id").agg(pl.col("offset").sort_by(_ROW).first().alias("ref"))
    bad = df.with_columns(offset).join(first, on="case_id").filter(pl.col("offset") != pl.col("ref")).sort(_ROW)
    if bad.height:
        r = bad.row(0, named=True)
        expect = r["ref"] + FRAME_MS * r["frame_id"]
        _fail_rows(path, bad, "timestamp_ms",
                   f"{FRAME_MS} ms per frame within case {r['case_id']} (frame_id {r['frame_id']} -> {expect}, "
                   f"found {r['timestamp_ms']})")


def _check_structure(path: Path, df: pl.DataFrame, split: str | None) -> None:
    """Per-case/track checks: duplicates, consistent agent type, complete frame range, val targets."""
    per_track = df.group_by("case_id", "track_id").agg(
        pl.len().alias("n"),
        pl.col("frame_id").n_unique().alias("frames"),
        pl.col("agent_type").n_unique().alias("types"),
        (pl.col("agent_type").first() == CAR).alias("is_car"),
        pl.col(_ROW).min(),
    )
    crowded = per_track.group_by("case_id").agg(pl.len().alias("agents"), pl.col(_ROW).min()).filter(
        pl.col("agents") > MAX_AGENTS_PER_CASE).sort(_ROW)
    if crowded.height:
        r = crowded.row(0, named=True)
        raise InteractionFormatError(
            f"{path}: case {r['case_id']} (from row {r[_ROW]}) holds {r['agents']:,} agents; expected at most "
            f"{MAX_AGENTS_PER_CASE:,} per case (INTERACTION's cases hold a few dozen)"
        )
    dup_tracks = per_track.filter(pl.col("n") != pl.col("frames")).sort(_ROW)
    if dup_tracks.height:
        t = dup_tracks.row(0, named=True)
        rows = df.filter((pl.col("case_id") == t["case_id"]) & (pl.col("track_id") == t["track_id"]))
        rows = rows.filter(pl.col("frame_id").is_duplicated())
        frame = rows.sort(_ROW)["frame_id"][0]
        rows = rows.filter(pl.col("frame_id") == frame)[_ROW].sort().to_list()
        raise InteractionFormatError(
            f"{path}: {_rows_text(rows, len(rows))}: duplicate (case_id, track_id, frame_id) = "
            f"({t['case_id']}, {t['track_id']}, {frame}); expected one row per agent and frame"
        )
    mixed = per_track.filter(pl.col("types") > 1).sort(_ROW)
    if mixed.height:
        r = mixed.row(0, named=True)
        raise InteractionFormatError(
            f"{path}: case {r['case_id']}, track {r['track_id']}, column 'agent_type': "
            "expected one agent type per track, found several"
        )
    frames = df.group_by("case_id").agg(pl.col("frame_id").n_unique().alias("n")).filter(pl.col("n") != N_FRAMES)
    if frames.height:
        frames = frames.sort("case_id")
        raise InteractionFormatError(
            f"{path}: {_cases_text(frames['case_id'].to_list(), frames.height)}, column 'frame_id': "
            f"expected every frame 1..{N_FRAMES} present in each case (found {frames['n'][0]} distinct frames)"
        )
    if split == "val":
        ok = per_track.group_by("case_id").agg((pl.col("is_car") & (pl.col("n") == N_FRAMES)).any().alias("ok"))
        bad = ok.filter(~pl.col("ok")).sort("case_id")["case_id"].to_list()
        if bad:
            raise InteractionFormatError(
                f"{path}: {_cases_text(bad, len(bad))}, column 'track_id': expected (validation split) at "
                f"least one 'car' with a complete {N_FRAMES}-frame track to serve as the case's target"
            )


def _check_motion(path: Path, df: pl.DataFrame) -> None:
    """Per track, consecutive frames must be physically consistent (:data:`MOTION_LIMITS`): the displacement
    matches the reported velocity, the velocity changes within a car's acceleration, a moving car faces where
    it goes; over the file, positions and velocities must agree (a header with vx and vy swapped)."""
    lim, dt = MOTION_LIMITS, FRAME_MS / 1000.0
    key = ["case_id", "track_id"]
    steps = (
        df.sort(*key, "frame_id")
        .with_columns(
            pl.col("frame_id").diff().over(key).alias("gap"),
            (pl.col("x").diff() - dt * (pl.col("vx") + pl.col("vx").shift(1)) / 2).over(key).alias("ex"),
            (pl.col("y").diff() - dt * (pl.col("vy") + pl.col("vy").shift(1)) / 2).over(key).alias("ey"),
            ((pl.col("x").diff() ** 2 + pl.col("y").diff() ** 2).sqrt()).over(key).alias("step"),
            ((pl.col("vx").diff() ** 2 + pl.col("vy").diff() ** 2).sqrt() / dt).over(key).alias("accel"),
        )
        .filter(pl.col("gap") == 1)
        .with_columns((pl.col("ex") ** 2 + pl.col("ey") ** 2).sqrt().alias("error"))
    )

    def fail(bad: pl.DataFrame, what: str) -> None:
        r = bad.sort(_ROW).row(0, named=True)
        raise InteractionFormatError(
            f"{path}: row {r[_ROW]} (case {r['case_id']}, track {r['track_id']}, frame {r['frame_id'] - 1} -> "
            f"{r['frame_id']}): {what(r)}" + (f"; {bad.height - 1} more such step(s)" if bad.height > 1 else "")
        )

    moving = steps.filter(pl.col("step") > lim["moving_m"])
    if moving.height:
        median = float((moving["error"] / moving["step"]).median())
        if median > lim["velocity_mismatch"]:
            raise InteractionFormatError(
                f"{path}: columns 'vx', 'vy': the reported velocities do not match the positions (median error "
                f"{100 * median:.0f} % of the distance moved per frame over {moving.height} moving steps; expected "
                f"at most {100 * lim['velocity_mismatch']:.0f} %): are vx and vy swapped or mislabelled in the header?"
            )
    jumps = steps.filter(pl.col("error") > lim["jump_m"])
    if jumps.height:
        fail(jumps, lambda r: f"moves {r['step']:.2f} m in 100 ms, {r['error']:.2f} m away from where its reported "
                              f"velocity (vx, vy) takes it; expected at most {lim['jump_m']:g} m (a real vehicle does "
                              "not jump)")
    hard = steps.filter(pl.col("accel") > lim["accel"])
    if hard.height:
        fail(hard, lambda r: f"velocity changes at {r['accel']:.1f} m/s^2; expected at most {lim['accel']:g} m/s^2")
    off = ((pl.arctan2("vy", "vx") - pl.col("psi_rad") + np.pi) % (2 * np.pi) - np.pi).abs()
    wrong_way = steps.filter((pl.col("agent_type") == CAR) & ((pl.col("vx") ** 2 + pl.col("vy") ** 2).sqrt()
                                                            > lim["heading_speed"]) & (off > lim["heading_rad"]))
    if wrong_way.height:
        fail(wrong_way, lambda r: f"a car moving at {np.hypot(r['vx'], r['vy']):.1f} m/s more than 90 deg away from "
                                  f"its heading psi_rad {r['psi_rad']:.2f}; expected a car faster than "
                                  f"{lim['heading_speed']:g} m/s to face where it goes")


#: Two tracks are the same track when their positions at five frames spread over their span (the same frame
#: ids) are all within this distance (m): an exact copy, or one with rounding or small noise added.
SAME_TRACK_M = 0.25
MIN_SHARED_FRAMES = 10  #: shorter tracks are not compared
MIN_TRAVEL_M = 2.0  #: nor tracks that move less than this: cars waiting at one stop line look alike in any data
#: A test case is a training case when at least this share of its compared tracks (and at least two) are
#: tracks of one training case; single look-alike tracks are not (the simulator's cars leave one stop line
#: alike: 7-55 such tracks per scenario in the default data), so a case with one moving track is not checked.
SHARED_CASE_SHARE = 0.5
_POINTS = 5


def track_signatures(df: pl.DataFrame) -> pl.DataFrame:
    """Per (case, track) of at least :data:`MIN_SHARED_FRAMES` frames moving at least :data:`MIN_TRAVEL_M`:
    five frame ids spread over its span (``f0..f4``) and its positions there (``x0, y0, .. x4, y4``, m), and
    the number of such tracks in its case (``tracks``); small, to compare a train split with a val split."""
    key = ["case_id", "track_id"]
    ends = df.group_by(key).agg(pl.col("frame_id").min().alias("first"), pl.col("frame_id").max().alias("last"))
    ends = ends.filter(pl.col("last") - pl.col("first") + 1 >= MIN_SHARED_FRAMES).with_columns(
        (pl.col("first") + (pl.col("last") - pl.col("first")) * i // (_POINTS - 1)).alias(f"f{i}") for i in range(_POINTS))
    out = ends.drop("first", "last")
    for i in range(_POINTS):
        at = df.select(*key, pl.col("frame_id").alias(f"f{i}"), pl.col("x").alias(f"x{i}"), pl.col("y").alias(f"y{i}"))
        out = out.join(at, on=[*key, f"f{i}"], how="inner")
    last = _POINTS - 1
    out = out.filter(((pl.col(f"x{last}") - pl.col("x0")) ** 2 + (pl.col(f"y{last}") - pl.col("y0")) ** 2).sqrt()
                     >= MIN_TRAVEL_M)
    return out.with_columns(pl.len().over("case_id").alias("tracks"))


def shared_tracks(train: pl.DataFrame, val: pl.DataFrame) -> pl.DataFrame:
    """Val tracks that are also train tracks (:func:`track_signatures` of each split): rows ``val_case,
    val_track, train_case, train_track, val_tracks`` (the val case's compared tracks), sorted."""
    cell = [pl.col("x0").floor().cast(pl.Int64).alias("cx"), pl.col("y0").floor().cast(pl.Int64).alias("cy")]
    t = train.with_columns(cell)
    offsets = pl.DataFrame({"dx": [-1, -1, -1, 0, 0, 0, 1, 1, 1], "dy": [-1, 0, 1] * 3})
    v = val.with_columns(cell).join(offsets, how="cross").with_columns(pl.col("cx") + pl.col("dx"),
                                                                        pl.col("cy") + pl.col("dy"))
    pairs = v.join(t, on=[*(f"f{i}" for i in range(_POINTS)), "cx", "cy"], suffix="_t")
    close = pl.all_horizontal([(pl.col(f"{a}{i}") - pl.col(f"{a}{i}_t")).abs() <= SAME_TRACK_M
                               for i in range(_POINTS) for a in "xy"])
    return (pairs.filter(close)
            .select(pl.col("case_id").alias("val_case"), pl.col("track_id").alias("val_track"),
                    pl.col("case_id_t").alias("train_case"), pl.col("track_id_t").alias("train_track"),
                    pl.col("tracks").alias("val_tracks"))
            .unique().sort("val_case", "val_track", "train_case", "train_track"))


def shared_cases(train: pl.DataFrame, val: pl.DataFrame) -> pl.DataFrame:
    """(val_case, train_case, shared, val_tracks) where at least :data:`SHARED_CASE_SHARE` of the val case's
    compared tracks, and at least two, are tracks of that one train case: a copied (or near-copied) case."""
    per = shared_tracks(train, val).group_by("val_case", "train_case").agg(
        pl.col("val_track").n_unique().alias("shared"), pl.col("val_tracks").first())
    return per.filter((pl.col("shared") >= 2) & (pl.col("shared") >= SHARED_CASE_SHARE * pl.col("val_tracks"))
                      ).sort("val_case", "train_case")


def check_no_shared_cases(train: pl.DataFrame, val: pl.DataFrame, train_path: Path, val_path: Path) -> None:
    """:func:`shared_cases` of the two splits' signatures must be empty; else an error naming the cases."""
    shared = shared_cases(train, val)
    if shared.height:
        r = shared.row(0, named=True)
        cases = shared["val_case"].unique().sort().to_list()
        listed = ", ".join(map(str, cases[:10])) + (" ..." if len(cases) > 10 else "")
        raise InteractionFormatError(
            f"{val_path}: {len(cases)} test case(s) are also training cases of {train_path.name} (val cases "
            f"{listed}; e.g. val case {r['val_case']}: {r['shared']} of its {r['val_tracks']} moving tracks are "
            f"tracks of train case {r['train_case']}, within {SAME_TRACK_M} m); expected disjoint splits: "
            "forgetting measured on trained cases measures memory"
        )


def split_of(path: str | Path) -> str | None:
    """``"train"`` / ``"val"`` from an INTERACTION file name (``*_train.csv`` / ``*_val.csv``), else None."""
    name = Path(path).name
    for split in ("train", "val"):
        if name.endswith(f"_{split}.csv"):
            return split
    return None


def read_tracks(path: str | Path, split: str | None = None,
                bounds: tuple[float, float, float, float] | None = None) -> pl.DataFrame:
    """Read and validate one INTERACTION track file.

    ``split`` ("train" | "val") defaults to the one in the file name (:func:`split_of`); on the
    validation split every case must have at least one ``car`` with a complete 40-frame track
    (its target). Returns the file's rows in file order with the columns of :data:`COLUMNS`,
    ``case_id`` as Int64, ``track_id`` as String, ``frame_id``/``timestamp_ms`` as Int64 and the
    measurements as Float64 (null ``psi_rad``/``length``/``width`` for pedestrians/bicycles).
    ``bounds`` ``(x_min, y_min, x_max, y_max)`` (m): every position must lie in it (the map's
    area plus a margin). Raises :class:`InteractionFormatError` (file, rows or case, column,
    expectation), also for a missing file.
    """
    path = Path(path)
    if not path.is_file():
        raise InteractionFormatError(f"{path}: track file not found (expected an INTERACTION v1.2 CSV)")
    split = split if split is not None else split_of(path)
    try:
        bad_fields = _scan_bytes(path)
    except OSError as exc:
        raise InteractionFormatError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    _check_header(path)
    if bad_fields is not None:
        line, fields = bad_fields
        found = "an empty line" if fields == 0 else f"{fields} fields"
        raise InteractionFormatError(
            f"{path}: data row {line - 1} (CSV line {line}): found {found}; expected {len(COLUMNS)} "
            f"comma-separated fields like the header ({', '.join(COLUMNS)})"
        )
    df = _read_typed(path)
    if df.height == 0:
        raise InteractionFormatError(f"{path}: no data rows after the header; expected agent rows")
    _check_rows(path, df)
    if bounds is not None:
        _check_bounds(path, df, bounds)
    df = df.with_columns(pl.col("case_id").cast(pl.Int64))
    _check_timestamps(path, df)
    _check_structure(path, df, split)
    _check_motion(path, df)
    return df.select(COLUMNS)


def write_tracks(tracks: pl.DataFrame, path: str | Path, float_precision: int | None = None) -> None:
    """Write ``tracks`` (the columns of :data:`COLUMNS`) in the INTERACTION layout, atomically:
    ``case_id`` as a float (``1.0``), empty cells for nulls (pedestrian ``psi_rad``/``length``/``width``),
    floats rounded to ``float_precision`` decimals when given (the real files use 3)."""
    with atomic_path(path) as tmp:
        case_id = pl.col("case_id").cast(pl.Int64).cast(pl.String) + ".0"  # whole numbers, written as the real files do
        tracks.select(case_id, *COLUMNS[1:]).write_csv(
            tmp, null_value="", float_precision=float_precision
        )
