"""Gammatonegram throughput: ours (batched) against the `gammatone` package, in the same run.

0.5 s clips at 44.1 kHz, 64 channels from 50 Hz, 10 ms window, 5 ms hop. Measurements are
interleaved round by round (this machine is shared and noisy); reports clips a second
(medians) and the median of the per-round ratios to the package.
"""

from __future__ import annotations

import statistics
from collections.abc import Callable

import numpy as np
from gammatone.fftweight import fft_gtgram
from gammatone.gtgram import gtgram
from timing import rate

from keepoff_dagster.audio.features import FeatureConfig, gammatonegram_exact, gammatonegram_fast

CONFIG = FeatureConfig()
BATCH = 128
ROUNDS = 7


def package(method: Callable) -> Callable[[np.ndarray], None]:
    def run(batch: np.ndarray) -> None:
        for clip in batch:
            method(clip, CONFIG.sample_rate, CONFIG.window_s, CONFIG.hop_s, CONFIG.channels, CONFIG.f_min)

    return run


def compare(name: str, ours: Callable, theirs: Callable, clips: np.ndarray, their_clips: np.ndarray) -> None:
    ours(clips[:4])
    theirs(their_clips[:2])
    mine, other = [], []
    for _ in range(ROUNDS):
        mine.append(rate(lambda: ours(clips), len(clips), repeats=1, warmup=0))
        other.append(rate(lambda: theirs(their_clips), len(their_clips), repeats=1, warmup=0))
    ratio = statistics.median(m / o for m, o in zip(mine, other, strict=True))
    ours_rate, their_rate = statistics.median(mine), statistics.median(other)
    print(f"  {name}: ours {ours_rate:8.1f} clips/s, package {their_rate:7.1f} clips/s, ratio {ratio:5.1f}x")


def main() -> None:
    clips = np.random.default_rng(0).standard_normal((BATCH, int(0.5 * CONFIG.sample_rate))).astype(np.float32) * 0.1
    print(f"gammatonegram, 0.5 s clips at 44.1 kHz, 64 channels, ours in batches of {BATCH}, {ROUNDS} interleaved rounds")
    compare(
        "fast (FFT weighting) vs gammatone.fftweight.fft_gtgram",
        lambda b: gammatonegram_fast(b, CONFIG),
        package(fft_gtgram),
        clips,
        clips[:24],
    )
    compare(
        "exact (four-cascade filterbank) vs gammatone.gtgram.gtgram",
        lambda b: gammatonegram_exact(b, CONFIG),
        package(gtgram),
        clips[:16],
        clips[:8],
    )


if __name__ == "__main__":
    main()
