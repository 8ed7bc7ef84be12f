"""Training-time augmentation of wheel-microphone clips, on the waveform (before the features).

The drives are harder than the terrain sessions: their speed, motor and levels combine in ways
no session holds. Four changes make a clip sound like another moment of a drive:

- a gain change across the clip (a plain gain would be removed by the features' per-clip
  standardisation; a change within the clip, or under the background below, is not);
- another clip of the same terrain beneath it, 3 to 12 dB down: another session's motor, wind
  and distractors with the label still true (the sessions hold no stretches without wheel
  sound, so the background cannot be the non-wheel sound alone);
- resampling by a speed-like factor, which moves the tread tones, the motor's pitch and the
  rate of the gravel's impulses together, as driving faster or slower would;
- a spectral tilt, a duller or brighter sound of the same terrain: wet or worn, larger or smaller
  stones, longer or shorter grass move a terrain's energy between low and high bands more than
  they change its pattern (docs/audio.md: with the simulator's terrain characters on, the tilt
  is what kept the worst drive's accuracy up).

It is written here because no maintained library does these on batches of NumPy clips.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from keepoff_dagster.formats.audio import PIPELINE_SAMPLE_RATE


@dataclass(frozen=True)
class AugmentConfig:
    """How often and how far training clips are changed; 0 probability turns augmentation off."""

    probability: float = 0.5  # share of each batch's clips swapped for an augmented copy: the rest stay as recorded
    copies: int = 3  # augmented copies of each training clip, drawn once before training
    gain_change_db: float = 6.0  # a linear-in-dB ramp across the clip of up to +- this
    background_db: tuple[float, float] = (-12.0, -3.0)  # level of the clip beneath, relative to the clip
    stretch: tuple[float, float] = (0.8, 1.25)  # resampling factor, drawn evenly on a log scale
    # the spectrum tilted by up to +- this, dB an octave about TILT_PIVOT_HZ; 0: none. 3 lifted the worst drive most with
    # the simulator's overlapping sounds on (docs/audio.md)
    tilt_db: float = 3.0


TILT_PIVOT_HZ, TILT_FLOOR_HZ = 1000.0, 50.0  # the tilt's 0 dB point, and the frequency below which it stays flat


def tilt(clips: np.ndarray, slopes_db: np.ndarray, sample_rate: int) -> np.ndarray:
    """clips [n, samples] with each spectrum tilted by its `slopes_db` [n], dB an octave about TILT_PIVOT_HZ (flat below
    TILT_FLOOR_HZ, so the tilt adds no rumble): float32."""
    hz = np.fft.rfftfreq(clips.shape[1], 1 / sample_rate)
    octaves = np.log2(np.maximum(hz, TILT_FLOOR_HZ) / TILT_PIVOT_HZ)
    gain = 10 ** (slopes_db[:, None] * octaves[None, :] / 20)
    return np.fft.irfft(np.fft.rfft(clips, axis=1) * gain, n=clips.shape[1], axis=1).astype(np.float32)


def resample(clips: np.ndarray, factors: np.ndarray) -> np.ndarray:
    """clips [n, samples] read at `factors` times their rate (linear interpolation).

    A factor above 1 reads past the clip's end, where the clip continues mirrored (no click).
    """
    length = clips.shape[1]
    position = factors[:, None] * np.arange(length)[None, :]
    position = np.mod(position, 2 * length - 2)
    position = np.where(position > length - 1, 2 * length - 2 - position, position)
    low = np.minimum(position.astype(np.int64), length - 2)
    frac = (position - low).astype(clips.dtype)
    left = np.take_along_axis(clips, low, axis=1)
    right = np.take_along_axis(clips, low + 1, axis=1)
    return left + frac * (right - left)


def augment(
    clips: np.ndarray,
    labels: np.ndarray,
    pool: np.ndarray,
    pool_labels: np.ndarray,
    rng: np.random.Generator,
    config: AugmentConfig,
    sample_rate: int = PIPELINE_SAMPLE_RATE,
) -> np.ndarray:
    """A changed copy of every clip [n, samples] (float32); its background is a `pool` clip of the same label."""
    n, length = clips.shape
    low, high = np.log(config.stretch)
    stretched = resample(clips.astype(np.float32), np.exp(rng.uniform(low, high, n)))
    partner = np.empty(n, dtype=np.int64)
    for label in np.unique(labels):
        mine = labels == label
        partner[mine] = rng.choice(np.flatnonzero(pool_labels == label), mine.sum())
    background = pool[partner].astype(np.float32)
    rms = np.sqrt(np.mean(stretched**2, axis=1, keepdims=True)) + 1e-9
    background *= rms / (np.sqrt(np.mean(background**2, axis=1, keepdims=True)) + 1e-9)
    background *= 10 ** (rng.uniform(*config.background_db, (n, 1)) / 20)
    ramp = np.linspace(0.0, 1.0, length, dtype=np.float32)[None, :] * rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    changed = (stretched + background) * 10 ** (ramp * config.gain_change_db / 20)
    if config.tilt_db <= 0:
        return changed
    return tilt(changed, rng.uniform(-config.tilt_db, config.tilt_db, n), sample_rate)
