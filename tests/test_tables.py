"""gps.csv and vo.csv: the real file, round trips, and bad input."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from conftest import gps_frame, vo_frame

from keepoff_dagster.formats import GPS_COLUMNS, BadDataError, read_gps, read_vo, write_gps, write_vo


def test_real_gps_reads_at_5_hz(real_sample: Path) -> None:
    gps = read_gps(real_sample / "gps" / "gps.csv")
    assert list(gps.columns) == list(GPS_COLUMNS)
    assert gps["timestamp"].dtype == np.int64 and gps["timestamp"].iloc[0] == 1547131036502871
    rate = 1e6 / np.median(np.diff(gps["timestamp"]))
    assert 4.5 < rate < 5.5
    assert (gps["utm_zone"] == "30U").all()


def test_gps_round_trip(tmp_path: Path) -> None:
    frame = gps_frame(np.arange(5, dtype=np.int64) * 1_000_000 + 10)
    write_gps(tmp_path / "gps.csv", frame)
    again = read_gps(tmp_path / "gps.csv")
    assert again["timestamp"].tolist() == frame["timestamp"].tolist()
    assert np.allclose(again["latitude"], frame["latitude"], atol=1e-9)


def test_gps_drops_nan_and_few_satellites_with_a_logged_count(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    frame = gps_frame(np.arange(6, dtype=np.int64) * 1_000_000)
    frame.loc[1, "latitude"] = np.nan
    frame.loc[3, "num_satellites"] = 3
    write_gps(tmp_path / "gps.csv", frame)
    with caplog.at_level(logging.WARNING):
        gps = read_gps(tmp_path / "gps.csv")
    assert gps["timestamp"].tolist() == [0, 2_000_000, 4_000_000, 5_000_000]
    assert gps.attrs["dropped_rows"] == 2
    assert "dropped 2 of 6 GPS rows" in caplog.text


def test_gps_bad_files(tmp_path: Path) -> None:
    path = tmp_path / "gps.csv"
    path.write_text("")
    with pytest.raises(BadDataError, match="gps.csv: empty file"):
        read_gps(path)
    path.write_text("timestamp,latitude\n1,51.0\n")
    with pytest.raises(BadDataError, match=r"missing columns \['num_satellites'"):
        read_gps(path)
    frame = gps_frame(np.array([0, 2_000_000, 1_000_000], dtype=np.int64))
    write_gps(path, frame)
    with pytest.raises(BadDataError, match=r"row 4, column timestamp\).*not increasing"):
        read_gps(path)
    frame = gps_frame(np.array([0, 1_000_000], dtype=np.int64)).astype({"altitude": object})
    frame.loc[1, "altitude"] = "high"
    write_gps(path, frame)
    with pytest.raises(BadDataError, match=r"row 3, column altitude\): value 'high' is not a number"):
        read_gps(path)
    header_only = ",".join(GPS_COLUMNS) + "\n"
    path.write_text(header_only)
    with pytest.raises(BadDataError, match="no data rows"):
        read_gps(path)


def test_vo_ignores_extra_columns_and_checks_order(tmp_path: Path) -> None:
    frame = vo_frame(np.arange(10, dtype=np.int64) * 100_000)
    frame["extra"] = 1.0
    path = tmp_path / "vo.csv"
    frame.to_csv(path, index=False)
    vo = read_vo(path)
    assert "extra" not in vo.columns and len(vo) == 9
    write_vo(path, frame.iloc[::-1])
    with pytest.raises(BadDataError, match="not increasing"):
        read_vo(path)
    path.write_text("source_timestamp,x\n1,0.1\n")
    with pytest.raises(BadDataError, match="missing columns"):
        read_vo(path)


@pytest.mark.parametrize(
    ("column", "value", "problem"),
    [
        ("latitude", np.inf, "is not finite"),
        ("latitude", 999.0, r"outside \[-90, 90\] degrees"),
        ("longitude", -181.0, r"outside \[-180, 180\] degrees"),
        ("altitude", -np.inf, "is not finite"),
        ("timestamp", 2_000_000.5, "not a whole number of microseconds"),
    ],
)
def test_gps_rejects_impossible_values_naming_the_row(tmp_path: Path, column: str, value: float, problem: str) -> None:
    frame = gps_frame(np.arange(5, dtype=np.int64) * 1_000_000)
    frame[column] = frame[column].astype(float)
    frame.loc[2, column] = value
    frame.to_csv(tmp_path / "gps.csv", index=False, float_format="%.6f")
    with pytest.raises(BadDataError, match=rf"gps\.csv \(row 4, column {column}\): value .* {problem}"):
        read_gps(tmp_path / "gps.csv")


def test_vo_rejects_fractional_timestamps_naming_the_row(tmp_path: Path) -> None:
    frame = vo_frame(np.arange(6, dtype=np.int64) * 100_000)
    frame["destination_timestamp"] = frame["destination_timestamp"].astype(float)
    frame.loc[1, "destination_timestamp"] = 100_000.25
    frame.to_csv(tmp_path / "vo.csv", index=False)
    with pytest.raises(BadDataError, match=r"row 3, column destination_timestamp\): value .* whole number"):
        read_vo(tmp_path / "vo.csv")
