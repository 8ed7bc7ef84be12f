"""Time-frequency features of batches of clips: STFT spectrogram, mel spectrogram, gammatonegram.

All three share one framing: a 10 ms analysis window ("100 Hz bandwidth resolution" read as
1 / 100 Hz), a 5 ms hop, MATLAB's `hanning` window and frame count 1 + floor((n - nwin) / hop),
frequencies up to half the sampling rate, then the same log compression (dB) and per-clip
standardisation (which also removes the microphone gain).

The gammatonegram follows Ellis's gammatonegram.m: fourth-order gammatone channels with
Glasberg and Moore's ERB = f / 9.26449 + 24.7 Hz, centre frequencies uniform on the ERB-rate
scale from f_min to fs / 2. The fast path weights the FFT amplitude spectrum (fft2gammatonemx);
the exact path runs Slaney's four-cascade filterbank and takes each frame's RMS.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

EAR_Q = 9.26449
MIN_BW = 24.7
FEATURES = ("stft", "mel", "gammatone")
Feature = Literal["stft", "mel", "gammatone"]


@dataclass(frozen=True)
class FeatureConfig:
    """How clips become features; the same for every clip of a model."""

    sample_rate: int = 44_100
    window_s: float = 0.010
    hop_s: float = 0.005
    channels: int = 64  # mel bands and gammatone channels
    f_min: float = 50.0
    db_floor: float = -100.0

    @property
    def nwin(self) -> int:
        return int(np.floor(self.window_s * self.sample_rate + 0.5))  # MATLAB's round: half away from zero

    @property
    def nhop(self) -> int:
        return int(np.floor(self.hop_s * self.sample_rate + 0.5))

    @property
    def nfft(self) -> int:
        return int(2 ** np.ceil(np.log2(2 * self.window_s * self.sample_rate)))  # as gammatonegram.m

    def frames(self, samples: int) -> int:
        return 1 + (samples - self.nwin) // self.nhop


def erb_space(f_min: float, f_max: float, count: int) -> np.ndarray:
    """Centre frequencies (ascending) uniform on the ERB-rate scale, as MakeERBFilters/ERBSpace."""
    k = np.arange(1, count + 1)
    high = -(EAR_Q * MIN_BW) + np.exp(k * (-np.log(f_max + EAR_Q * MIN_BW) + np.log(f_min + EAR_Q * MIN_BW)) / count) * (
        f_max + EAR_Q * MIN_BW
    )
    return high[::-1]


def erb(frequency: np.ndarray) -> np.ndarray:
    """Glasberg and Moore's equivalent rectangular bandwidth (Hz)."""
    return np.asarray(frequency) / EAR_Q + MIN_BW


def erb_filter_coefficients(sample_rate: int, centres: np.ndarray) -> dict[str, np.ndarray]:
    """Slaney's MakeERBFilters: the four second-order sections of each fourth-order gammatone channel."""
    t = 1 / sample_rate
    cf = np.asarray(centres, dtype=np.float64)
    b = 1.019 * 2 * np.pi * erb(cf)
    arg = 2 * cf * np.pi * t
    vec = np.exp(2j * arg)
    a0, a2, b0 = t, 0.0, 1.0
    b1 = -2 * np.cos(arg) / np.exp(b * t)
    b2 = np.exp(-2 * b * t)
    rt_pos, rt_neg = np.sqrt(3 + 2**1.5), np.sqrt(3 - 2**1.5)
    common = -t * np.exp(-(b * t))
    k11, k12 = np.cos(arg) + rt_pos * np.sin(arg), np.cos(arg) - rt_pos * np.sin(arg)
    k13, k14 = np.cos(arg) + rt_neg * np.sin(arg), np.cos(arg) - rt_neg * np.sin(arg)
    a11, a12, a13, a14 = common * k11, common * k12, common * k13, common * k14
    gain_arg = np.exp(1j * arg - b * t)
    gain = np.abs(
        (vec - gain_arg * k11)
        * (vec - gain_arg * k12)
        * (vec - gain_arg * k13)
        * (vec - gain_arg * k14)
        * (t * np.exp(b * t) / (-1 / np.exp(b * t) + 1 + vec * (1 - np.exp(b * t)))) ** 4
    )
    return {
        "a0": np.full_like(cf, a0),
        "a11": a11,
        "a12": a12,
        "a13": a13,
        "a14": a14,
        "a2": np.full_like(cf, a2),
        "b0": np.full_like(cf, b0),
        "b1": b1,
        "b2": b2,
        "gain": gain,
        "centres": cf,
    }


@lru_cache(maxsize=16)
def gammatone_weights(nfft: int, sample_rate: int, channels: int, f_min: float, f_max: float) -> np.ndarray:
    """fft2gammatonemx: [channels, nfft / 2 + 1] amplitude weights of each channel's response. Cached."""
    coefficients = erb_filter_coefficients(sample_rate, erb_space(f_min, f_max, channels))
    ucirc = np.exp(2j * np.pi * np.arange(nfft // 2 + 1) / nfft)[None, :]
    r = np.sqrt(coefficients["b2"])[:, None]
    pole = r * np.exp(2j * np.pi * coefficients["centres"] / sample_rate)[:, None]
    fs = sample_rate
    zeros = np.ones_like(ucirc, dtype=np.float64)
    for key in ("a11", "a12", "a13", "a14"):
        zeros = zeros * np.abs(ucirc + coefficients[key][:, None] * fs)
    weights = zeros * np.abs(fs * (pole - ucirc) * (np.conj(pole) - ucirc)) ** -4 / coefficients["gain"][:, None]
    weights.setflags(write=False)
    return weights


@lru_cache(maxsize=16)
def mel_weights(nfft: int, sample_rate: int, channels: int, f_min: float, f_max: float) -> np.ndarray:
    """[channels, nfft / 2 + 1] triangular HTK-mel filters of unit area.

    Written here: ten lines, not worth librosa (and numba) as a dependency. Cached.
    """

    def to_mel(f: np.ndarray) -> np.ndarray:
        return 2595 * np.log10(1 + np.asarray(f) / 700)

    edges = 700 * (10 ** (np.linspace(to_mel(f_min), to_mel(f_max), channels + 2) / 2595) - 1)
    freqs = np.arange(nfft // 2 + 1) * sample_rate / nfft
    lower, centre, upper = edges[:-2, None], edges[1:-1, None], edges[2:, None]
    weights = np.clip(np.minimum((freqs - lower) / (centre - lower), (upper - freqs) / (upper - centre)), 0, None)
    weights = weights / np.maximum(weights.sum(axis=1, keepdims=True), 1e-12)
    weights.setflags(write=False)
    return weights


@lru_cache(maxsize=8)
def _window(nwin: int) -> np.ndarray:
    return np.hanning(nwin + 2)[1:-1]  # MATLAB's hanning(n): no zeros at the ends


CHUNK_CLIPS = 16
"""Clips a worker transforms at once: small enough that its frames stay in cache."""


def amplitude_spectra(clips: np.ndarray, config: FeatureConfig, nfft: int | None = None) -> np.ndarray:
    """|FFT| of every frame: [batch, frames, nfft / 2 + 1] (each frame nwin long, zero-padded to nfft).

    Frames are windowed straight into a zeroed, contiguous nfft-long buffer, which pocketfft
    transforms in place several times faster than a strided, implicitly padded input.
    """
    nfft = nfft or config.nfft
    clips = np.asarray(clips, dtype=np.float32)
    frames = sliding_window_view(clips, config.nwin, axis=-1)[..., :: config.nhop, :]
    buffer = np.zeros((*frames.shape[:-1], nfft), dtype=np.float32)
    np.multiply(frames, _window(config.nwin).astype(np.float32), out=buffer[..., : config.nwin])
    import scipy.fft  # here, not at the top: loading the graph (which imports this module) needs no FFT

    return np.abs(scipy.fft.rfft(buffer, axis=-1, workers=1, overwrite_x=True))


def _banded(clips: np.ndarray, config: FeatureConfig, weights: np.ndarray | None, nfft: int) -> np.ndarray:
    """Spectra of clips, weighted into bands (or not, for the STFT): [batch, bands, frames].

    Chunks of CHUNK_CLIPS run on a thread per core (pocketfft and BLAS release the GIL), each
    chunk's windowing, FFT, magnitude and weighting done together while its data is in cache.
    """
    clips = np.asarray(clips, dtype=np.float32).reshape(-1, np.shape(clips)[-1])
    scale = (weights.T / nfft).astype(np.float32) if weights is not None else None

    def one(chunk: np.ndarray) -> np.ndarray:
        spectra = amplitude_spectra(chunk, config, nfft)
        return spectra @ scale if scale is not None else spectra / np.float32(nfft)

    chunks = [clips[i : i + CHUNK_CLIPS] for i in range(0, len(clips), CHUNK_CLIPS)]
    parts = [one(c) for c in chunks] if len(chunks) <= 1 else list(_pool().map(one, chunks))
    return np.swapaxes(np.concatenate(parts), 1, 2)


@lru_cache(maxsize=1)
def _pool() -> ThreadPoolExecutor:
    """One thread a core for the feature chunks, made once (a new pool a call costs more than a chunk)."""
    return ThreadPoolExecutor(max_workers=os.cpu_count() or 1, thread_name_prefix="keepoff-features")


def gammatonegram_fast(clips: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """Ellis's fast gammatonegram: gtm * |specgram| / nfft, [batch, channels, frames] (linear amplitude)."""
    weights = gammatone_weights(config.nfft, config.sample_rate, config.channels, config.f_min, config.sample_rate / 2)
    return _banded(clips, config, weights, config.nfft)


def gammatonegram_exact(clips: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """The four-cascade filterbank, then each frame's RMS: [batch, channels, frames] (as gtgram.m)."""
    from scipy.signal import lfilter  # here: scipy.signal costs every process that loads the graph 1.5 s

    clips = np.asarray(clips, dtype=np.float64)
    c = erb_filter_coefficients(config.sample_rate, erb_space(config.f_min, config.sample_rate / 2, config.channels))
    out = np.empty((clips.shape[0], config.channels, config.frames(clips.shape[-1])))
    for k in range(config.channels):
        y = clips
        for a1 in ("a11", "a12", "a13", "a14"):
            y = lfilter([c["a0"][k], c[a1][k], c["a2"][k]], [c["b0"][k], c["b1"][k], c["b2"][k]], y, axis=-1)
        power = sliding_window_view((y / c["gain"][k]) ** 2, config.nwin, axis=-1)[
            ..., :: config.nhop, :
        ]  # the cascade is linear
        out[:, k] = np.sqrt(power.mean(axis=-1))
    return out


def spectrogram(clips: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """STFT amplitude spectrogram [batch, nwin // 2 + 1, frames]: bins 1 / window = 100 Hz apart, up to fs / 2.

    Not zero-padded (unlike the gammatone weighting's nfft), so each bin is one 100 Hz band.
    """
    return _banded(clips, config, None, config.nwin)


def mel_spectrogram(clips: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """Mel amplitude spectrogram [batch, channels, frames], f_min to fs / 2."""
    weights = mel_weights(config.nfft, config.sample_rate, config.channels, config.f_min, config.sample_rate / 2)
    return _banded(clips, config, weights, config.nfft)


def log_normalise(features: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """dB, floored, then each clip standardised (zero mean, unit variance): the same for every feature."""
    db = np.maximum(20 * np.log10(np.maximum(features, 1e-12)), config.db_floor)
    mean = db.mean(axis=(-2, -1), keepdims=True)
    std = db.std(axis=(-2, -1), keepdims=True)
    return ((db - mean) / np.maximum(std, 1e-6)).astype(np.float32)


def compute(feature: Feature, clips: np.ndarray, config: FeatureConfig = FeatureConfig()) -> np.ndarray:
    """Log-normalised features of a batch of single-channel clips [batch, samples] -> [batch, bands, frames]."""
    raw = {"stft": spectrogram, "mel": mel_spectrogram, "gammatone": gammatonegram_fast}[feature](clips, config)
    return log_normalise(raw, config)
