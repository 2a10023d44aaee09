"""INTERACTION CSV reader: valid files read with the right dtypes; each kind of error names file, rows/case, column."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from pipeline.errors import InputError
from pipeline.data.interaction import COLUMNS, InteractionFormatError, read_tracks, split_of, write_tracks


def track(case: int, tid: str, *, frames: range = range(1, 41), x0: float = 0.0, y0: float = 0.0,
          psi: float = 0.0, speed: float = 5.0, pedestrian: bool = False) -> pl.DataFrame:
    """One agent moving straight at ``speed`` m/s along world heading ``psi`` (rad)."""
    f = np.array(list(frames))
    t = (f - 1) * 0.1
    vx, vy = speed * np.cos(psi), speed * np.sin(psi)
    return pl.DataFrame(
        {
            "case_id": np.full(len(f), case, dtype=np.int64),
            "track_id": [tid] * len(f),
            "frame_id": f,
            "timestamp_ms": f * 100,
            "agent_type": ["pedestrian/bicycle" if pedestrian else "car"] * len(f),
            "x": x0 + vx * t,
            "y": y0 + vy * t,
            "vx": np.full(len(f), vx),
            "vy": np.full(len(f), vy),
            "psi_rad": np.full(len(f), None if pedestrian else psi, dtype=float),
            "length": np.full(len(f), None if pedestrian else 4.5, dtype=float),
            "width": np.full(len(f), None if pedestrian else 1.8, dtype=float),
        }
    ).with_columns(pl.col("psi_rad", "length", "width").fill_nan(None))


def valid_case(case: int = 1) -> pl.DataFrame:
    return pl.concat(
        [track(case, "1"), track(case, "2", frames=range(5, 30), y0=5.0), track(case, "P1", pedestrian=True, x0=3.0)]
    )


def write(tmp_path: Path, df: pl.DataFrame, name: str = "DR_TEST_train.csv") -> Path:
    path = tmp_path / name
    write_tracks(df, path)
    return path


def write_text(tmp_path: Path, df: pl.DataFrame, edit, name: str = "DR_TEST_train.csv") -> Path:
    """Write ``df`` then apply ``edit(lines) -> lines`` to the CSV text lines (line 0 = header)."""
    path = write(tmp_path, df, name)
    lines = path.read_text().splitlines()
    path.write_text("\n".join(edit(lines)) + "\n")
    return path


def set_cell(lines: list[str], line: int, column: str, value: str) -> list[str]:
    header = lines[0].split(",")
    cells = lines[line - 1].split(",")
    cells[header.index(column)] = value
    lines[line - 1] = ",".join(cells)
    return lines


def test_valid_file_reads_with_real_format_details(tmp_path: Path) -> None:
    path = write(tmp_path, pl.concat([valid_case(1), valid_case(2)]))
    text = path.read_text().splitlines()
    assert text[1].startswith("1.0,1,1,100,car,")
    assert text[-1].endswith(",,,")  # pedestrian: empty psi_rad, length, width
    df = read_tracks(path)
    assert df.columns == list(COLUMNS)
    assert df.schema["case_id"] == pl.Int64 and df.schema["track_id"] == pl.String
    assert df.height == 2 * (40 + 25 + 40)
    assert df.filter(pl.col("track_id") == "P1")["psi_rad"].null_count() == 80


def test_split_of() -> None:
    assert split_of("a/DR_X_train.csv") == "train" and split_of("DR_X_val.csv") == "val" and split_of("x.csv") is None


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InteractionFormatError, match="nope_train.csv: track file not found"):
        read_tracks(tmp_path / "nope_train.csv")


def test_misspelled_column(tmp_path: Path) -> None:
    path = write_text(tmp_path, valid_case(), lambda ls: [ls[0].replace("psi_rad", "psi_rd"), *ls[1:]])
    with pytest.raises(InteractionFormatError) as e:
        read_tracks(path)
    msg = str(e.value)
    assert str(path) in msg and "CSV line 1" in msg and "'psi_rad'" in msg and "'psi_rd'" in msg
    assert isinstance(e.value, InputError)


def test_missing_column(tmp_path: Path) -> None:
    path = tmp_path / "DR_TEST_train.csv"
    valid_case().drop("vy").with_columns(pl.col("case_id").cast(pl.Float64)).write_csv(path)
    with pytest.raises(InteractionFormatError, match=r"missing column\(s\) 'vy'"):
        read_tracks(path)


def test_non_numeric_coordinate(tmp_path: Path) -> None:
    path = write_text(tmp_path, valid_case(), lambda ls: set_cell(ls, 8, "x", "abc"))
    with pytest.raises(InteractionFormatError) as e:
        read_tracks(path)
    msg = str(e.value)
    assert str(path) in msg and "data row 7 (CSV line 8)" in msg and "'x'" in msg and "a number" in msg and "'abc'" in msg


@pytest.mark.parametrize("column", ["x", "y", "psi_rad"])
@pytest.mark.parametrize("value", ["", "NaN"])
def test_nan_or_empty_in_car_row(tmp_path: Path, column: str, value: str) -> None:
    path = write_text(tmp_path, valid_case(), lambda ls: set_cell(ls, 4, column, value))
    with pytest.raises(InteractionFormatError) as e:
        read_tracks(path)
    msg = str(e.value)
    assert str(path) in msg and "data row 3 (CSV line 4)" in msg and repr(column) in msg and "finite" in msg


def test_pedestrian_needs_no_heading_but_a_position(tmp_path: Path) -> None:
    df = valid_case()
    ped_line = df.with_row_index().filter(pl.col("track_id") == "P1")["index"][0] + 2
    path = write_text(tmp_path, df, lambda ls: set_cell(ls, ped_line, "y", ""))
    with pytest.raises(InteractionFormatError, match=rf"data row {ped_line - 1} .*'y'"):
        read_tracks(path)


def test_frame_out_of_range(tmp_path: Path) -> None:
    df = valid_case().with_columns(
        pl.when(pl.int_range(pl.len()) == 10).then(41).otherwise(pl.col("frame_id")).alias("frame_id")
    )
    with pytest.raises(InteractionFormatError) as e:
        read_tracks(write(tmp_path, df))
    msg = str(e.value)
    assert "data row 11 (CSV line 12)" in msg and "'frame_id'" in msg and "1..40" in msg


def test_case_missing_frames(tmp_path: Path) -> None:
    df = pl.concat([valid_case(1), track(7, "1", frames=range(1, 39))])
    with pytest.raises(InteractionFormatError) as e:
        read_tracks(write(tmp_path, df))
    msg = str(e.value)
    assert "case 7" in msg and "'frame_id'" in msg and "38 distinct" in msg


def test_duplicate_rows(tmp_path: Path) -> None:
    df = valid_case()
    df = pl.concat([df, df.slice(4, 1)])
    with pytest.raises(InteractionFormatError) as e:
        read_tracks(write(tmp_path, df))
    msg = str(e.value)
    assert re.search(r"data rows 5, 106 \(CSV lines 6, 107\)", msg) and "duplicate (case_id, track_id, frame_id) = (1, 1, 5)" in msg


def test_val_case_without_complete_car(tmp_path: Path) -> None:
    df = pl.concat([valid_case(1), track(2, "3", frames=range(1, 40)), track(2, "P4", pedestrian=True)])
    assert read_tracks(write(tmp_path, df)).height == df.height  # train: fine (counted later)
    with pytest.raises(InteractionFormatError) as e:
        read_tracks(write(tmp_path, df, "DR_TEST_val.csv"))
    msg = str(e.value)
    assert "DR_TEST_val.csv" in msg and "case 2" in msg and "complete 40-frame track" in msg


def test_bad_track_id_and_agent_type(tmp_path: Path) -> None:
    path = write_text(tmp_path, valid_case(), lambda ls: set_cell(ls, 2, "track_id", "P9"))
    with pytest.raises(InteractionFormatError, match=r"data row 1 .*'track_id': expected an integer"):
        read_tracks(path)
    path = write_text(tmp_path, valid_case(), lambda ls: set_cell(ls, 3, "agent_type", "truck"))
    with pytest.raises(InteractionFormatError, match=r"data row 2 .*'agent_type'"):
        read_tracks(path)


def test_fractional_case_id(tmp_path: Path) -> None:
    path = write_text(tmp_path, valid_case(), lambda ls: set_cell(ls, 2, "case_id", "1.5"))
    with pytest.raises(InteractionFormatError, match=r"data row 1 .*'case_id': expected a whole number"):
        read_tracks(path)
