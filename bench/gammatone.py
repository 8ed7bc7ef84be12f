"""Gammatonegram throughput: ours (batched) against the `gammatone` package, in the same run.

0.5 s clips at 44.1 kHz, 64 channels from 50 Hz, 10 ms window, 5 ms hop. Reports clips a
second (median of repeats after warm-up) and the ratio to gammatone.fftweight.fft_gtgram.
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import torch
from gammatone.fftweight import fft_gtgram
from gammatone.gtgram import gtgram

from keepoff_dagster.audio.features import FeatureConfig, gammatonegram_exact, gammatonegram_fast

CONFIG = FeatureConfig()
BATCH = 128


def clips_per_second(fn, clips: np.ndarray, repeats: int = 5) -> float:
    fn(clips[:2])
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn(clips)
        rates.append(len(clips) / (time.perf_counter() - start))
    return statistics.median(rates)


def main() -> None:
    torch.set_num_threads(2)
    clips = np.random.default_rng(0).standard_normal((BATCH, int(0.5 * CONFIG.sample_rate))).astype(np.float32) * 0.1

    def package_fast(batch: np.ndarray) -> None:
        for clip in batch:
            fft_gtgram(clip, CONFIG.sample_rate, CONFIG.window_s, CONFIG.hop_s, CONFIG.channels, CONFIG.f_min)

    def package_exact(batch: np.ndarray) -> None:
        for clip in batch:
            gtgram(clip, CONFIG.sample_rate, CONFIG.window_s, CONFIG.hop_s, CONFIG.channels, CONFIG.f_min)

    ours = clips_per_second(lambda b: gammatonegram_fast(b, CONFIG), clips)
    ours_exact = clips_per_second(lambda b: gammatonegram_exact(b, CONFIG), clips[:32], repeats=3)
    theirs = clips_per_second(package_fast, clips[:32])
    theirs_exact = clips_per_second(package_exact, clips[:16], repeats=3)
    print("gammatonegram, 0.5 s clips at 44.1 kHz, 64 channels (clips a second, median)")
    print(f"  ours, fast (FFT weighting), batches of {BATCH}: {ours:9.1f}   ratio to fft_gtgram {ours / theirs:6.1f}x")
    print(f"  gammatone.fftweight.fft_gtgram, one clip a call: {theirs:9.1f}")
    exact_ratio = ours_exact / theirs_exact
    print(f"  ours, exact (four-cascade filterbank):         {ours_exact:9.1f}   ratio to gtgram {exact_ratio:6.1f}x")
    print(f"  gammatone.gtgram.gtgram, one clip a call:      {theirs_exact:9.1f}")


if __name__ == "__main__":
    main()
