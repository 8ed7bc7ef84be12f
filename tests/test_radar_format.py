"""Oxford radar PNGs: the real scans, the round trip, and bad input."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import synthetic_scan

from keepoff_dagster.formats import (
    BadDataError,
    decode_scan,
    encode_scan,
    read_radar_timestamps,
    read_scan,
    write_radar_timestamps,
    write_scan,
)


def real_scans(real_sample: Path) -> list[Path]:
    return sorted((real_sample / "radar").glob("*.png"))


def test_real_scans_decode_as_documented(real_sample: Path) -> None:
    paths = real_scans(real_sample)
    assert len(paths) == 3
    for path in paths:
        scan = read_scan(path, num_azimuths=400, num_bins=3768)
        assert scan.timestamp_us == int(path.stem)
        assert scan.num_azimuths == 400 and scan.num_bins == 3768
        assert scan.valid.all()
        assert scan.encoder_counts[0] == 13 and scan.encoder_counts[-1] == 5599
        assert np.all(np.diff(scan.encoder_counts.astype(int)) == 14)
        sweep_ms = (scan.timestamps_us[-1] - scan.timestamps_us[0]) / 1000
        assert 240 < sweep_ms < 260  # a 4 Hz sweep


def test_real_radar_timestamps_match_the_files(real_sample: Path) -> None:
    stamps, valid = read_radar_timestamps(real_sample / "radar.timestamps")
    assert [int(p.stem) for p in real_scans(real_sample)] == stamps.tolist()
    assert valid.all()


def test_real_scan_round_trip_is_byte_identical(real_sample: Path, tmp_path: Path) -> None:
    original = read_scan(real_scans(real_sample)[0])
    out = tmp_path / "radar" / f"{original.timestamp_us}.png"
    write_scan(out, original)
    again = read_scan(out)
    for field in ("timestamps_us", "encoder_counts", "valid", "power"):
        a, b = getattr(original, field), getattr(again, field)
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), field
    assert out.read_bytes() == encode_scan(again)  # writing is deterministic
    assert list(out.parent.iterdir()) == [out]  # no temporary file left behind
    assert out.stat().st_mode & 0o044 == 0o044  # readable by others, like any file written without a temporary


def test_synthetic_round_trip_keeps_invalid_flags() -> None:
    scan = synthetic_scan(1_000_000)
    scan = replace(scan, valid=np.arange(scan.num_azimuths) % 3 != 0)
    again = decode_scan(encode_scan(scan))
    assert np.array_equal(again.valid, scan.valid)
    assert np.array_equal(again.power, scan.power)


@pytest.fixture
def good_png(tmp_path: Path) -> tuple[Path, bytes]:
    data = encode_scan(synthetic_scan(1_000_000))
    return tmp_path / "1000000.png", data


def test_truncated_png_is_named(good_png: tuple[Path, bytes]) -> None:
    path, data = good_png
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(BadDataError, match=r"1000000\.png.*truncated"):
        read_scan(path)


def test_not_a_png_and_empty_file(tmp_path: Path) -> None:
    text = tmp_path / "scan.png"
    text.write_text("hello")
    with pytest.raises(BadDataError, match="not a PNG"):
        read_scan(text)
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    with pytest.raises(BadDataError, match="empty"):
        read_scan(empty)
    with pytest.raises(BadDataError, match="cannot read"):
        read_scan(tmp_path / "missing.png")


def test_wrong_width_and_height(good_png: tuple[Path, bytes]) -> None:
    path, data = good_png
    path.write_bytes(data)
    with pytest.raises(BadDataError, match=r"width 75 \(64 bins\), expected 3779 \(3768 bins\)"):
        read_scan(path, num_bins=3768)
    with pytest.raises(BadDataError, match="height 40 azimuths, expected 400"):
        read_scan(path, num_azimuths=400)


def test_shuffled_timestamps_name_the_row(tmp_path: Path) -> None:
    scan = synthetic_scan(1_000_000)
    stamps = scan.timestamps_us.copy()
    stamps[[10, 11]] = stamps[[11, 10]]
    path = tmp_path / "1000000.png"
    path.write_bytes(encode_scan(replace(scan, timestamps_us=stamps)))
    with pytest.raises(BadDataError, match=r"row 11, column 0-7.*not monotonic") as caught:
        read_scan(path)
    assert caught.value.row == 11 and str(path) in str(caught.value)


def test_encoder_count_out_of_range(tmp_path: Path) -> None:
    scan = synthetic_scan(1_000_000)
    counts = scan.encoder_counts.copy()
    counts[5] = 5600
    path = tmp_path / "1000000.png"
    path.write_bytes(encode_scan(replace(scan, encoder_counts=counts)))
    with pytest.raises(BadDataError, match=r"row 5, column 8-9.*encoder count 5600 >= 5600"):
        read_scan(path)


def test_radar_timestamps_errors(tmp_path: Path) -> None:
    path = tmp_path / "radar.timestamps"
    write_radar_timestamps(path, np.array([5, 7]), np.array([True, False]))
    assert path.read_text() == "5 1\n7 0\n"
    path.write_text("5 1\n4 1\n")
    with pytest.raises(BadDataError, match="row 2.*not increasing"):
        read_radar_timestamps(path)
    path.write_text("5 1\nabc\n")
    with pytest.raises(BadDataError, match="row 2"):
        read_radar_timestamps(path)
    path.write_text("")
    with pytest.raises(BadDataError, match="empty"):
        read_radar_timestamps(path)
