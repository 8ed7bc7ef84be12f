"""Multi-channel WAV: read any rate and bit depth soundfile reads, resampled to the pipeline's rate."""

from __future__ import annotations

import errno
import os
import struct
from collections.abc import Callable
from dataclasses import dataclass
from math import gcd
from pathlib import Path
from typing import TypeVar

import numpy as np
import soundfile as sf

from keepoff_dagster.formats.errors import BadDataError, warn_data
from keepoff_dagster.formats.files import atomic_path, open_source, source
from keepoff_dagster.formats.native import folded, native_output

T = TypeVar("T")
PIPELINE_SAMPLE_RATE = 44_100
"""The rate every audio stage works at (the paper's microphones: 44.1 kHz)."""
FULL_SCALE_LIMIT = 2.0  # float samples beyond twice full scale are not a recording's overshoot but other units


def read_wav(
    path: str | os.PathLike[str],
    *,
    sample_rate: int | None = PIPELINE_SAMPLE_RATE,
    channels: int | None = None,
    min_rate: int | None = None,
) -> tuple[np.ndarray, int]:
    """Read a WAV as float32 [samples, channels] in [-1, 1] and its rate.

    When `sample_rate` is given and differs from the file's, the audio is resampled with a
    polyphase filter (scipy's resample_poly, anti-aliased). `channels`, when given, is enforced.
    `min_rate` refuses recordings made at a lower rate: upsampling cannot restore the high
    frequencies they never held, and features computed from them would be confidently wrong.
    NaN or infinite samples (possible in float WAVs) are refused.
    """
    samples, rate = _through_libsndfile(path, lambda file: sf.read(file, dtype="float32", always_2d=True))
    if samples.shape[0] == 0:
        raise BadDataError(path, "audio file holds no samples")
    if channels is not None and samples.shape[1] != channels:
        raise BadDataError(path, f"{samples.shape[1]} channels, expected {channels}")
    finite = np.isfinite(samples)
    if not finite.all():
        frame, channel = np.argwhere(~finite)[0]
        raise BadDataError(path, f"sample {frame} of channel {channel} is {samples[frame, channel]} (not a finite number)")
    loud = np.abs(samples) > FULL_SCALE_LIMIT  # only float WAVs can hold these: integer PCM tops out at 1
    if loud.any():
        frame, channel = np.argwhere(loud)[0]
        raise BadDataError(
            path,
            f"sample {frame} of channel {channel} is {samples[frame, channel]:g}, far outside full scale [-1, 1] "
            "(a float WAV written in other units): refused rather than classified",
        )
    declared = _declared_frames(path)
    if declared is not None and declared > samples.shape[0]:
        warn_data(
            path,
            f"its header declares {declared} frames ({declared / rate:.3f} s), the file holds {samples.shape[0]} "
            f"({samples.shape[0] / rate:.3f} s): truncated, the part it holds is used",
        )
    if min_rate is not None and rate < min_rate:
        raise BadDataError(
            path,
            f"recorded at {rate} Hz, below the {min_rate} Hz the features need: it holds nothing above {rate // 2} Hz, "
            "so the upper gammatone channels would be empty",
        )
    if sample_rate is not None and rate != sample_rate:
        from scipy.signal import resample_poly  # here: scipy.signal costs every process that loads the graph 1.5 s

        divisor = gcd(int(rate), int(sample_rate))
        samples = resample_poly(samples, sample_rate // divisor, rate // divisor, axis=0).astype(np.float32)
        rate = sample_rate
    return samples, int(rate)


def _through_libsndfile(path: str | os.PathLike[str], read: Callable[[object], T]) -> T:
    """`read(file)` of an audio file (its local path, or a remote one's streaming file object), with libsndfile's and
    its decoders' (libmpg123's) own stderr lines folded into ours: a failure is one BadDataError naming the path
    (libsndfile's "does not exist" for a file that does exist said as what it means), lines printed on success a
    warning."""
    file = source(path)
    with native_output() as said:
        try:
            if isinstance(file, Path):
                result, failed = read(str(file)), None
            else:
                with open_source(file) as handle:
                    result, failed = read(handle), None
        except (sf.LibsndfileError, RuntimeError, OSError) as error:
            result, failed = None, error
    if isinstance(failed, OSError):  # the file system's error, not the decoder's
        raise BadDataError(path, f"cannot read file: {failed}") from failed
    if failed is not None:
        reason = getattr(failed, "error_string", None) or str(failed)
        if file.is_file() and "does not exist" in reason:
            reason = "its bytes are no audio format libsndfile decodes"
        elif not file.exists():
            reason = "no such file"
        said_too = f" (the decoder said: {folded(said)})" if said else ""
        raise BadDataError(path, f"not a readable audio file: {reason}{said_too}") from failed
    if said:
        warn_data(path, f"read, but the decoder said: {folded(said)}")
    return result


def _declared_frames(path: str | os.PathLike[str]) -> int | None:
    """Frames a RIFF WAV's `data` chunk header declares (None for other files): read by hand, since libsndfile quietly
    reads a truncated file as a shorter one."""
    try:
        with open_source(path) as file:
            head = file.read(12)
            if head[:4] != b"RIFF" or head[8:12] != b"WAVE":
                return None
            block = None
            while chunk := file.read(8):
                if len(chunk) < 8:
                    return None
                name, size = chunk[:4], struct.unpack("<I", chunk[4:])[0]
                if name == b"fmt ":
                    fmt = file.read(size + size % 2)
                    block = struct.unpack("<H", fmt[12:14])[0] if len(fmt) >= 14 else None
                elif name == b"data":  # 0 or 0xFFFFFFFF: a stream that never wrote its length
                    return size // block if block and 0 < size < 0xFFFFFFFF else None
                else:
                    file.seek(size + size % 2, os.SEEK_CUR)
    except OSError:
        return None
    return None


@dataclass(frozen=True)
class WavInfo:
    """What an audio file's header says, read without its samples."""

    sample_rate: int
    channels: int
    frames: int
    subtype: str

    @property
    def duration_s(self) -> float:
        return self.frames / self.sample_rate


def wav_info(path: str | os.PathLike[str]) -> WavInfo:
    """Read an audio file's header (rate, channels, length, sample format)."""
    info = _through_libsndfile(path, sf.info)
    return WavInfo(int(info.samplerate), int(info.channels), int(info.frames), str(info.subtype))


def write_wav(path: str | os.PathLike[str], samples: np.ndarray, sample_rate: int, subtype: str = "PCM_16") -> None:
    """Write float samples [samples, channels] in [-1, 1] as a WAV (16-bit PCM by default), atomically."""
    data = np.clip(np.asarray(samples, dtype=np.float32), -1.0, 1.0)
    with atomic_path(path) as tmp:
        try:
            sf.write(tmp, data, sample_rate, subtype=subtype, format="WAV")
        except sf.LibsndfileError as error:  # a full disk, as libsndfile words it: an OSError naming the WAV, as any write
            raise OSError(errno.EIO, f"could not write the WAV ({error.error_string})", str(path)) from error
