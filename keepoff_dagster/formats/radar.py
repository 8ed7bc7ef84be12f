"""Navtech polar scans in the Oxford Radar RobotCar PNG layout, and `radar.timestamps`.

One row an azimuth: columns 0-7 the int64 LE timestamp (us), 8-9 the uint16 LE encoder
count, 10 the valid flag (255 original, 0 interpolated), 11.. the uint8 power bins.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from keepoff_dagster.formats.errors import BadDataError
from keepoff_dagster.formats.files import source, write_bytes_atomic, write_text_atomic
from keepoff_dagster.formats.png import decode_png, encode_image

ENCODER_SIZE = 5600
"""Encoder counts a revolution of a Navtech CTS350-X: azimuth = count * 2 pi / 5600."""
HEADER_COLUMNS = 11
"""Metadata columns before the power bins: 8 timestamp, 2 encoder, 1 valid flag."""
MAX_BINS = 65_536
"""More range bins than any Navtech mode has: a PNG header beyond it is refused before decoding."""


@dataclass(frozen=True)
class RadarScan:
    """One sweep: per-azimuth timestamps, encoder counts and valid flags, and the power bins."""

    timestamps_us: np.ndarray
    """int64 [azimuths], microseconds (UNIX)."""
    encoder_counts: np.ndarray
    """uint16 [azimuths], 0 .. ENCODER_SIZE - 1."""
    valid: np.ndarray
    """bool [azimuths]: True for an original reading, False for an interpolated one."""
    power: np.ndarray
    """uint8 [azimuths, range bins]."""

    @property
    def timestamp_us(self) -> int:
        """The scan's timestamp: that of its first azimuth (the Oxford file name)."""
        return int(self.timestamps_us[0])

    @property
    def azimuths_rad(self) -> np.ndarray:
        """Azimuth of each row in radians, clockwise from forward, from the encoder column."""
        return self.encoder_counts.astype(np.float64) * (2 * np.pi / ENCODER_SIZE)

    @property
    def num_azimuths(self) -> int:
        return int(self.power.shape[0])

    @property
    def num_bins(self) -> int:
        return int(self.power.shape[1])


def decode_scan(
    data: bytes,
    path: str | os.PathLike[str] = "<bytes>",
    *,
    num_azimuths: int | None = None,
    num_bins: int | None = None,
) -> RadarScan:
    """Decode an Oxford-layout PNG; raise BadDataError naming `path` for anything malformed.

    `num_azimuths` and `num_bins`, when given (from sequence.json), are enforced.
    """
    image = decode_png(data, path, max_width=HEADER_COLUMNS + MAX_BINS, max_height=ENCODER_SIZE)
    if image.ndim != 2 or image.dtype != np.uint8:
        raise BadDataError(path, f"expected an 8-bit greyscale PNG, got shape {image.shape} dtype {image.dtype}")
    rows, cols = image.shape
    if cols <= HEADER_COLUMNS:
        raise BadDataError(path, f"width {cols} leaves no power bins after the {HEADER_COLUMNS} header columns")
    if num_azimuths is not None and rows != num_azimuths:
        raise BadDataError(path, f"height {rows} azimuths, expected {num_azimuths}")
    if num_bins is not None and cols - HEADER_COLUMNS != num_bins:
        raise BadDataError(
            path, f"width {cols} ({cols - HEADER_COLUMNS} bins), expected {num_bins + HEADER_COLUMNS} ({num_bins} bins)"
        )
    header = np.ascontiguousarray(image[:, :HEADER_COLUMNS])
    timestamps = header[:, 0:8].copy().view("<i8").ravel().astype(np.int64)
    encoder = header[:, 8:10].copy().view("<u2").ravel().astype(np.uint16)
    flags = header[:, 10]
    steps = np.diff(timestamps)
    if np.any(steps < 0):
        bad = int(np.argmax(steps < 0)) + 1
        raise BadDataError(
            path,
            f"azimuth timestamps are not monotonic: {timestamps[bad]} follows {timestamps[bad - 1]}",
            row=bad,
            column="0-7 (timestamp)",
        )
    if np.any(encoder >= ENCODER_SIZE):
        bad = int(np.argmax(encoder >= ENCODER_SIZE))
        raise BadDataError(path, f"encoder count {encoder[bad]} >= {ENCODER_SIZE}", row=bad, column="8-9 (encoder)")
    order = np.argsort(encoder, kind="stable")
    gaps = np.diff(np.append(encoder[order].astype(np.int64), int(encoder[order[0]]) + ENCODER_SIZE))
    if gaps.max() > ENCODER_SIZE // 8:  # one azimuth, or a sweep cut short: no scan, and a mask of nothing
        after = int(order[int(np.argmax(gaps))])
        raise BadDataError(
            path,
            f"{rows} azimuth(s) leave {360 * gaps.max() / ENCODER_SIZE:.0f} degrees of the turn unswept after encoder count "
            f"{encoder[after]}: a scan's azimuths cover the turn, no gap over 45 degrees",
            row=after,
            column="8-9 (encoder)",
        )
    bad_flags = (flags != 0) & (flags != 255)
    if np.any(bad_flags):
        bad = int(np.argmax(bad_flags))
        raise BadDataError(path, f"valid flag {flags[bad]} is neither 0 nor 255", row=bad, column="10 (valid)")
    return RadarScan(
        timestamps_us=timestamps,
        encoder_counts=encoder,
        valid=flags == 255,
        power=np.ascontiguousarray(image[:, HEADER_COLUMNS:]),
    )


def read_scan(path: str | os.PathLike[str], *, num_azimuths: int | None = None, num_bins: int | None = None) -> RadarScan:
    """Read one Oxford-layout radar PNG from disk (see decode_scan)."""
    try:
        data = source(path).read_bytes()
    except OSError as error:
        raise BadDataError(path, f"cannot read file: {error.strerror}") from error
    return decode_scan(data, path, num_azimuths=num_azimuths, num_bins=num_bins)


def encode_scan(scan: RadarScan) -> bytes:
    """Encode a scan as an Oxford-layout PNG (deterministic bytes for the same scan)."""
    n = scan.power.shape[0]
    for name, column in (("timestamps_us", scan.timestamps_us), ("encoder_counts", scan.encoder_counts), ("valid", scan.valid)):
        if len(column) != n:
            raise ValueError(f"{name} has {len(column)} entries for {n} azimuths")
    image = np.empty((n, HEADER_COLUMNS + scan.power.shape[1]), dtype=np.uint8)
    image[:, 0:8] = np.asarray(scan.timestamps_us, dtype="<i8").reshape(n, 1).view(np.uint8)
    image[:, 8:10] = np.asarray(scan.encoder_counts, dtype="<u2").reshape(n, 1).view(np.uint8)
    image[:, 10] = np.where(scan.valid, 255, 0).astype(np.uint8)
    image[:, HEADER_COLUMNS:] = scan.power
    return encode_image(image, "the scan")


def write_scan(path: str | os.PathLike[str], scan: RadarScan) -> None:
    """Write a scan as an Oxford-layout PNG, atomically."""
    write_bytes_atomic(path, encode_scan(scan))


def read_radar_timestamps(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Read `radar.timestamps`: one line a scan, "<timestamp_us> <valid 0|1>".

    Returns (timestamps int64, valid bool). Timestamps must strictly increase.
    """
    try:
        lines = source(path).read_text().splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise BadDataError(path, f"cannot read as text: {error}") from error
    stamps: list[int] = []
    flags: list[bool] = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        fields = line.split()
        if len(fields) != 2 or fields[1] not in ("0", "1") or not fields[0].isdigit():
            raise BadDataError(path, f"expected '<timestamp_us> <0|1>', got {line!r}", row=number)
        stamp = int(fields[0])
        if stamps and stamp <= stamps[-1]:
            raise BadDataError(path, f"timestamp {stamp} does not follow {stamps[-1]} (not increasing)", row=number)
        stamps.append(stamp)
        flags.append(fields[1] == "1")
    if not stamps:
        raise BadDataError(path, "no scans listed (empty file)")
    return np.asarray(stamps, dtype=np.int64), np.asarray(flags, dtype=bool)


def write_radar_timestamps(path: str | os.PathLike[str], timestamps_us: np.ndarray, valid: np.ndarray) -> None:
    """Write `radar.timestamps` atomically."""
    text = "".join(f"{int(t)} {int(bool(v))}\n" for t, v in zip(timestamps_us, valid, strict=True))
    write_text_atomic(path, text)
