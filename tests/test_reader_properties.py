"""Property tests of the readers: any bytes given as a PNG, CSV or WAV give BadDataError or a valid result, nothing else."""

from __future__ import annotations

import io
import tempfile
from pathlib import Path

import numpy as np
import soundfile as sf
from conftest import gps_frame, synthetic_scan, vo_frame
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from keepoff_dagster.formats import BadDataError, decode_scan, encode_scan, read_gps, read_mask, read_vo, read_wav

SETTINGS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
VALID_SCAN = encode_scan(synthetic_scan(1_000_000, num_azimuths=8, num_bins=16))


def _mutations(valid: bytes) -> st.SearchStrategy[bytes]:
    """Arbitrary bytes, and a valid file truncated, extended or with bytes overwritten (closer to real corruption)."""
    position = st.integers(0, len(valid))
    return st.one_of(
        st.binary(max_size=512),
        position.map(lambda k: valid[:k]),
        st.binary(min_size=1, max_size=64).map(lambda tail: valid + tail),
        st.tuples(position, st.binary(min_size=1, max_size=16)).map(lambda m: valid[: m[0]] + m[1] + valid[m[0] + len(m[1]) :]),
    )


def _read(data: bytes, name: str, reader):
    """`reader` on `data` written as a file called `name`; None when it refuses it with BadDataError."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / name
        path.write_bytes(data)
        try:
            return reader(path)
        except BadDataError:
            return None


@SETTINGS
@given(_mutations(VALID_SCAN))
def test_any_bytes_as_a_scan(data: bytes) -> None:
    try:
        scan = decode_scan(data, "scan.png")
    except BadDataError as error:
        assert error.path == "scan.png"
        return
    assert scan.power.dtype == np.uint8 and scan.power.ndim == 2 and len(scan.timestamps_us) == scan.num_azimuths
    assert np.all(np.diff(scan.timestamps_us) >= 0)


@SETTINGS
@given(_mutations(VALID_SCAN))
def test_any_bytes_as_a_mask(data: bytes) -> None:
    mask = _read(data, "mask.png", read_mask)
    if mask is None:
        return
    assert mask.dtype == np.uint8 and mask.ndim == 2 and np.isin(mask, (0, 1, 255)).all()


def _csv(frame) -> bytes:
    buffer = io.StringIO()
    frame.to_csv(buffer, index=False)
    return buffer.getvalue().encode()


VALID_GPS = _csv(gps_frame(np.arange(4, dtype=np.int64) * 1_000_000))
VALID_VO = _csv(vo_frame(np.arange(5, dtype=np.int64) * 100_000))


@SETTINGS
@given(_mutations(VALID_GPS))
def test_any_bytes_as_gps_csv(data: bytes) -> None:
    gps = _read(data, "gps.csv", read_gps)
    if gps is None:
        return
    assert len(gps) > 0 and gps["timestamp"].dtype == np.int64 and np.all(np.diff(gps["timestamp"]) > 0)
    assert gps["latitude"].abs().max() <= 90 and gps["longitude"].abs().max() <= 180
    assert np.isfinite(gps.drop(columns="utm_zone").to_numpy(dtype=float)).all()


@SETTINGS
@given(_mutations(VALID_VO))
def test_any_bytes_as_vo_csv(data: bytes) -> None:
    vo = _read(data, "vo.csv", read_vo)
    if vo is None:
        return
    assert len(vo) > 0 and np.isfinite(vo.to_numpy(dtype=float)).all() and np.all(np.diff(vo["source_timestamp"]) > 0)


def _wav() -> bytes:
    buffer = io.BytesIO()
    sf.write(buffer, np.zeros((64, 2), np.float32), 44_100, format="WAV", subtype="PCM_16")
    return buffer.getvalue()


@SETTINGS
@given(_mutations(_wav()))
def test_any_bytes_as_a_wav(data: bytes) -> None:
    read = _read(data, "a.wav", lambda p: read_wav(p, sample_rate=None))
    if read is None:
        return
    samples, rate = read
    assert samples.dtype == np.float32 and samples.ndim == 2 and len(samples) > 0 and rate > 0 and np.isfinite(samples).all()
