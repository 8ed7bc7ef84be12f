"""Audio features: the gammatone filter design on its own terms, and against the `gammatone` package (BSD).

Where the package departs from Ellis's MATLAB gammatonegram.m, the tests hold ours to the
MATLAB semantics and say so: its fast path frames length-nfft segments with the window
centred (frames offset by (nfft - nwin) / 2 samples and fewer of them), its last frame can be
all zeros, and its fast path (FFT amplitude / nfft) and full path (RMS) are scaled differently.
"""

from __future__ import annotations

import numpy as np
import pytest
from gammatone.fftweight import fft_gtgram, fft_weights
from gammatone.filters import erb_filterbank, make_erb_filters
from gammatone.gtgram import gtgram

from keepoff_dagster.audio import features as feat
from keepoff_dagster.audio.clips import block_split, cut_clips

CONFIG = feat.FeatureConfig()
RATE = CONFIG.sample_rate


def test_the_1_khz_channel_is_0_db_at_centre_with_an_erb_of_132_6_hz() -> None:
    nfft = 2**18
    weights = feat.gammatone_weights(nfft, RATE, 1, 1000.0, 1000.0)  # a single channel at 1 kHz
    freqs = np.arange(nfft // 2 + 1) * RATE / nfft
    centre = feat.erb_space(1000.0, 1000.0, 1)[0]
    assert centre == pytest.approx(1000.0)
    peak = weights[0, np.argmin(np.abs(freqs - 1000.0))]
    assert 20 * np.log10(peak) == pytest.approx(0.0, abs=0.05)
    power = weights[0] ** 2
    erb = power.sum() * (RATE / nfft) / power.max()
    assert erb == pytest.approx(1000 / 9.26449 + 24.7, rel=0.01)  # 132.64 Hz


def test_centre_frequencies_are_evenly_spaced_in_erb_rate() -> None:
    centres = feat.erb_space(50.0, RATE / 2, 64)
    assert np.all(np.diff(centres) > 0) and centres[0] == pytest.approx(50.0)
    rate = 9.26449 * np.log(1 + np.append(centres, RATE / 2) / (9.26449 * 24.7))  # Glasberg and Moore's ERB-rate scale
    assert np.allclose(np.diff(rate), np.diff(rate).mean(), rtol=1e-9)  # as ERBSpace: the top centre one step below fs / 2


def test_fft_weights_match_the_package() -> None:
    ours = feat.gammatone_weights(CONFIG.nfft, RATE, 64, 50.0, RATE / 2)
    theirs, _ = fft_weights(CONFIG.nfft, RATE, 64, 1, 50, RATE / 2, CONFIG.nfft / 2 + 1)
    assert np.allclose(ours, theirs, rtol=1e-9, atol=1e-12 * theirs.max())


def test_exact_filterbank_matches_the_package() -> None:
    x = np.random.default_rng(0).standard_normal(4410)
    centres = feat.erb_space(50.0, RATE / 2, 64)
    filtered = erb_filterbank(x, np.flipud(make_erb_filters(RATE, centres[::-1])))
    ours = feat.gammatonegram_exact(x[None], feat.FeatureConfig(window_s=0.010, hop_s=0.005))
    theirs = gtgram(x, RATE, 0.010, 0.005, 64, 50)  # the full path follows MATLAB's framing
    assert ours.shape == (1, *theirs.shape)
    assert np.allclose(ours[0], theirs, rtol=1e-9, atol=1e-12)
    assert filtered.shape == (64, 4410)


def test_fast_path_follows_matlab_framing_where_the_package_does_not() -> None:
    n = CONFIG.nfft + 10 * CONFIG.nhop  # (n - nfft) divisible by the hop: the package's last column stays empty
    tone = np.sin(2 * np.pi * 1000 * np.arange(n) / RATE)
    ours = feat.gammatonegram_fast(tone[None], CONFIG)[0]
    theirs = fft_gtgram(tone, RATE, CONFIG.window_s, CONFIG.hop_s, 64, 50)
    assert ours.shape[1] == 1 + (n - CONFIG.nwin) // CONFIG.nhop  # MATLAB: 1 + floor((n - nwin) / hop)
    assert theirs.shape[1] == 1 + (n - CONFIG.nfft) // CONFIG.nhop < ours.shape[1]  # package: fewer frames
    assert np.all(theirs[:, -1] == 0)  # package: an all-zero last frame
    # On a steady tone both are the same amplitude-weighted spectrum: compare the time averages.
    assert np.allclose(ours.mean(axis=1), theirs[:, :-1].mean(axis=1), rtol=0.05, atol=1e-3 * ours.max())


def test_features_of_a_batch_have_the_documented_shapes_and_normalisation() -> None:
    clips = np.random.default_rng(1).standard_normal((3, RATE // 2)).astype(np.float32)
    frames = 1 + (RATE // 2 - 441) // 221
    # the STFT has 100 Hz bins (not zero-padded); mel and gammatone 64 bands
    shapes = {"stft": (3, CONFIG.nwin // 2 + 1, frames), "mel": (3, 64, frames), "gammatone": (3, 64, frames)}
    for name, shape in shapes.items():
        x = feat.compute(name, clips, CONFIG)
        assert x.shape == shape and x.dtype == np.float32
        assert np.allclose(x.mean(axis=(1, 2)), 0, atol=1e-4) and np.allclose(x.std(axis=(1, 2)), 1, atol=1e-3)
    louder = feat.compute("gammatone", clips * 2, CONFIG)  # per-clip normalisation removes microphone gain
    assert np.allclose(louder, feat.compute("gammatone", clips, CONFIG), atol=1e-4)
    quarter = feat.compute("gammatone", clips[:, : RATE // 4], CONFIG)  # any clip length
    assert quarter.shape[2] == 1 + (RATE // 4 - 441) // 221
    assert CONFIG.nwin == 441 and CONFIG.nhop == 221 and CONFIG.nfft == 1024  # 10 ms window = 100 Hz bandwidth


def test_splits_keep_blocks_and_both_microphones_together() -> None:
    samples = np.random.default_rng(2).standard_normal((RATE * 60, 2)).astype(np.float32)
    clips = cut_clips(samples, RATE, 0.5)
    assert clips.shape == (120, 2, RATE // 2)
    assert np.array_equal(clips[3, 1], samples[3 * RATE // 2 : 4 * RATE // 2, 1])
    split = block_split(len(clips), 0.5, block_s=10.0, seed=0)
    blocks = split.reshape(-1, 20)  # 10 s blocks of 0.5 s clips
    assert all(len(set(block)) == 1 for block in blocks)  # whole blocks on one side
    assert set(split) == {"train", "validation", "test"}
    assert np.array_equal(split, block_split(len(clips), 0.5, block_s=10.0, seed=0))  # seeded
