"""Clips of wheel-microphone audio, and train/validation/test splits that cannot leak.

Clips are cut from contiguous blocks of each session and whole blocks go to one side, so no
seconds of audio (nor the other microphone's clip of the same seconds) appear on two sides.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

SPLITS = ("train", "validation", "test")


@dataclass
class ClipSet:
    """Features of labelled clips with their split: x [n, bands, frames], y [n], split [n].

    `samples` [n, clip samples], where given, are the clips' waveforms and `recompute` turns such
    waveforms into x again: together they allow training-time augmentation.
    """

    x: np.ndarray
    y: np.ndarray
    split: np.ndarray
    samples: np.ndarray | None = None
    recompute: Callable[[np.ndarray], np.ndarray] | None = None

    def part(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        keep = self.split == name
        return self.x[keep], self.y[keep]


def cut_clips(samples: np.ndarray, rate: int, clip_s: float = 0.5) -> np.ndarray:
    """Non-overlapping clips [clips, channels, samples] of a [samples, channels] recording."""
    length = round(clip_s * rate)
    count = samples.shape[0] // length
    return np.ascontiguousarray(samples[: count * length].reshape(count, length, samples.shape[1]).transpose(0, 2, 1))


def block_split(
    num_clips: int, clip_s: float, block_s: float = 10.0, fractions: tuple[float, float, float] = (0.6, 0.2, 0.2), seed: int = 0
) -> np.ndarray:
    """The split name of each clip: blocks of `block_s` seconds assigned whole, in shuffled order.

    With at least three blocks, validation and test get at least one block each.
    """
    if num_clips == 0:
        return np.asarray([], dtype=str)
    per_block = max(1, round(block_s / clip_s))
    blocks = np.arange(num_clips) // per_block
    num_blocks = int(blocks.max()) + 1
    share = np.asarray(fractions, dtype=float) / np.sum(fractions)
    counts = np.round(share * num_blocks).astype(int)
    if num_blocks >= len(SPLITS):
        counts[1:] = np.maximum(counts[1:], 1)
    counts[0] = num_blocks - counts[1:].sum()
    side_of_rank = np.repeat(np.arange(len(SPLITS)), np.maximum(counts, 0))
    rank = np.argsort(np.random.default_rng(seed).permutation(num_blocks))
    return np.asarray(SPLITS)[side_of_rank[rank][blocks]]
