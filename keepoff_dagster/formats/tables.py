"""Oxford `gps.csv` and `vo.csv`: readers that validate, writers that write atomically."""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from keepoff_dagster.formats.errors import BadDataError, warn_data
from keepoff_dagster.formats.files import atomic_path, open_source

if TYPE_CHECKING:  # pandas is imported where a table is read or written: with pyarrow, 80 MiB and 0.4 s a process
    import pandas as pd

log = logging.getLogger(__name__)

GPS_COLUMNS = (
    "timestamp",
    "num_satellites",
    "latitude",
    "longitude",
    "altitude",
    "latitude_sigma",
    "longitude_sigma",
    "altitude_sigma",
    "northing",
    "easting",
    "down",
    "utm_zone",
)
VO_COLUMNS = ("source_timestamp", "destination_timestamp", "x", "y", "z", "roll", "pitch", "yaw")
MIN_SATELLITES = 4
VO_GAP_US = 1_000_000  # VO comes at 10 Hz or more: a second without a pose is a gap (tracking lost)


def _read_csv(path: str | os.PathLike[str], columns: tuple[str, ...], numeric_columns: tuple[str, ...]) -> pd.DataFrame:
    """Read a CSV, check that `columns` are there and that `numeric_columns` hold numbers (or NaN)."""
    import pandas as pd  # lazily: see the module's imports

    try:
        with open_source(path) as file:
            frame = pd.read_csv(file, dtype={"utm_zone": "string"} if "utm_zone" in columns else None)
    except pd.errors.EmptyDataError as error:
        raise BadDataError(path, "empty file (no header, no rows)") from error
    except (OSError, UnicodeDecodeError, pd.errors.ParserError) as error:
        raise BadDataError(path, f"cannot parse as CSV: {error}") from error
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise BadDataError(path, f"missing columns {missing}; expected {list(columns)}")
    if frame.empty:
        raise BadDataError(path, "no data rows")
    for column in numeric_columns:
        numeric = pd.to_numeric(frame[column], errors="coerce")
        bad = numeric.isna() & frame[column].notna()
        if bad.any():
            row = int(np.argmax(bad.to_numpy()))
            raise BadDataError(path, f"value {frame[column].iloc[row]!r} is not a number", row=row + 2, column=column)
        frame[column] = numeric
        _first_bad(path, frame[column], np.isinf(numeric.to_numpy(dtype=float)), "is not finite")
    return frame


def _first_bad(path: str | os.PathLike[str], values: pd.Series, bad: np.ndarray, problem: str) -> None:
    """Raise naming the first row (1-based, after the header) where `bad` holds."""
    if np.any(bad):
        row = int(np.argmax(bad))
        value = values.iloc[row]
        value = value.item() if isinstance(value, np.generic) else value  # 0.0, not np.float64(0.0)
        raise BadDataError(path, f"value {value!r} {problem}", row=row + 2, column=str(values.name))


def _check_timestamps_integer(path: str | os.PathLike[str], frame: pd.DataFrame, columns: tuple[str, ...]) -> None:
    """Timestamps are whole microseconds: a fractional one is a wrong unit or a corrupt row, not something to round."""
    for column in columns:
        values = frame[column].to_numpy(dtype=float)
        _first_bad(
            path, frame[column], np.isfinite(values) & (values != np.round(values)), "is not a whole number of microseconds"
        )


def _check_increasing(path: str | os.PathLike[str], stamps: np.ndarray, column: str, first_row: np.ndarray) -> None:
    """Raise if timestamps go backwards: readers never reorder silently."""
    steps = np.diff(stamps)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0)) + 1
        raise BadDataError(
            path, f"timestamp {stamps[i]} does not follow {stamps[i - 1]} (not increasing)", row=int(first_row[i]), column=column
        )


def read_gps(path: str | os.PathLike[str]) -> pd.DataFrame:
    """Read an Oxford gps.csv at any rate; drop rows with NaN or < 4 satellites (logged).

    Returns the columns of GPS_COLUMNS, `timestamp` as int64 microseconds.
    """
    frame = _read_csv(path, GPS_COLUMNS, GPS_COLUMNS[:-1])
    frame = frame.loc[:, list(GPS_COLUMNS)]
    _check_timestamps_integer(path, frame, ("timestamp",))
    for column, bound in (("latitude", 90.0), ("longitude", 180.0)):
        _first_bad(
            path,
            frame[column],
            np.abs(frame[column].to_numpy(dtype=float)) > bound,
            f"is outside [-{bound:g}, {bound:g}] degrees",
        )
    for column in ("latitude_sigma", "longitude_sigma", "altitude_sigma"):  # the filter weighs each fix by them
        _first_bad(path, frame[column], frame[column].to_numpy(dtype=float) <= 0, "is not a standard deviation (above 0 m)")
    file_rows = np.arange(len(frame)) + 2  # 1-based, after the header line
    keep = frame.drop(columns="utm_zone").notna().all(axis=1) & (frame["num_satellites"] >= MIN_SATELLITES)
    dropped = int((~keep).sum())
    if dropped:
        log.warning(
            "%s: dropped %d of %d GPS rows with NaN values or fewer than %d satellites", path, dropped, len(frame), MIN_SATELLITES
        )
    frame = frame.loc[keep].reset_index(drop=True)
    if frame.empty:
        raise BadDataError(path, "no usable GPS rows (all NaN or fewer than 4 satellites)")
    frame["timestamp"] = frame["timestamp"].astype(np.int64)
    frame["num_satellites"] = frame["num_satellites"].astype(np.int64)
    _check_increasing(path, frame["timestamp"].to_numpy(), "timestamp", file_rows[keep.to_numpy()])
    frame.attrs["dropped_rows"] = dropped
    return frame


def read_vo(path: str | os.PathLike[str]) -> pd.DataFrame:
    """Read an Oxford vo.csv (extra columns ignored); drop NaN rows (logged).

    Each row is the pose of the source frame in the destination frame: x forward, y right,
    z down, metres and radians.
    """
    frame = _read_csv(path, VO_COLUMNS, VO_COLUMNS)
    frame = frame.loc[:, list(VO_COLUMNS)]
    _check_timestamps_integer(path, frame, ("source_timestamp", "destination_timestamp"))
    file_rows = np.arange(len(frame)) + 2
    keep = frame.notna().all(axis=1)
    dropped = int((~keep).sum())
    if dropped:
        log.warning("%s: dropped %d of %d VO rows with NaN values", path, dropped, len(frame))
    frame = frame.loc[keep].reset_index(drop=True)
    if frame.empty:
        raise BadDataError(path, "no usable VO rows")
    for column in ("source_timestamp", "destination_timestamp"):
        frame[column] = frame[column].astype(np.int64)
    stamps, rows = frame["source_timestamp"].to_numpy(), file_rows[keep.to_numpy()]
    _check_increasing(path, stamps, "source_timestamp", rows)
    gaps = np.flatnonzero(np.diff(stamps) > VO_GAP_US)
    if len(gaps):  # usable (the fusion bridges it on GPS alone), but worth a word
        first = int(gaps[0])
        seconds = (stamps[first + 1] - stamps[first]) / 1e6
        warn_data(
            path,
            f"{len(gaps)} gap(s) over {VO_GAP_US / 1e6:g} s in the odometry, the first {seconds:.1f} s "
            f"after timestamp {stamps[first]}: the fusion has only GPS there",
            row=int(rows[first + 1]),
            column="source_timestamp",
        )
    frame.attrs["dropped_rows"] = dropped
    return frame


def _write_csv(path: str | os.PathLike[str], frame: pd.DataFrame, columns: tuple[str, ...], float_format: str) -> None:
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise ValueError(f"cannot write {Path(path).name}: missing columns {missing}")
    with atomic_path(path) as tmp:
        frame.loc[:, list(columns)].to_csv(tmp, index=False, float_format=float_format)


def write_gps(path: str | os.PathLike[str], frame: pd.DataFrame) -> None:
    """Write an Oxford gps.csv atomically."""
    _write_csv(path, frame, GPS_COLUMNS, "%.9f")


def write_vo(path: str | os.PathLike[str], frame: pd.DataFrame) -> None:
    """Write an Oxford vo.csv atomically."""
    _write_csv(path, frame, VO_COLUMNS, "%.9f")
