"""Clips of wheel-microphone audio, and train/validation/test splits that cannot leak.

Clips are cut from contiguous blocks of each session and whole blocks go to one side, so no
seconds of audio (nor the other microphone's clip of the same seconds) appear on two sides.
"""

from __future__ import annotations

import numpy as np

SPLITS = ("train", "validation", "test")


def cut_clips(samples: np.ndarray, rate: int, clip_s: float = 0.5) -> np.ndarray:
    """Non-overlapping clips [clips, channels, samples] of a [samples, channels] recording."""
    length = round(clip_s * rate)
    count = samples.shape[0] // length
    return np.ascontiguousarray(samples[: count * length].reshape(count, length, samples.shape[1]).transpose(0, 2, 1))


def block_split(
    num_clips: int, clip_s: float, block_s: float = 10.0, fractions: tuple[float, float, float] = (0.6, 0.2, 0.2), seed: int = 0
) -> np.ndarray:
    """The split name of each clip: blocks of `block_s` seconds assigned whole, in shuffled order."""
    per_block = max(1, round(block_s / clip_s))
    blocks = np.arange(num_clips) // per_block
    num_blocks = int(blocks.max()) + 1 if num_clips else 0
    order = np.random.default_rng(seed).permutation(num_blocks)
    bounds = np.round(np.cumsum(fractions) / np.sum(fractions) * num_blocks).astype(int)
    side = np.searchsorted(bounds, np.argsort(order), side="right")
    side = np.minimum(side, len(SPLITS) - 1)
    return np.asarray(SPLITS)[side[blocks]] if num_clips else np.asarray([], dtype=str)
