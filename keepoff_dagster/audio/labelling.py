"""A drive's terrain labels from its clips: the CNNs' probabilities averaged, re-weighted by the drive's own terrain
shares, a wheel fallen under the motor heard as nothing, then smoothed along each wheel's track.

Each rule answers a way harder audio misleads one CNN on one clip (docs/audio.md, "Terrain sounds that overlap"):
a terrain's character heard between two classes (CNNs on other features hear it otherwise; a drive mostly crosses
two terrains, its shares found from its own clips), a wheel's contact sound under the motor (its level drops against
the other wheel's, which hears the same motor), and a patch beneath the wheel for a clip or two (the track). Written
here: the shares' EM and the track's forward-backward are a few lines of NumPy each, on a drive's few thousand clips.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.ndimage import median_filter

from keepoff_dagster.audio.clips import cut_clips
from keepoff_dagster.formats import TERRAINS

PROBABILITIES = [f"p_{t}" for t in TERRAINS]


@dataclass(frozen=True)
class LabellingConfig:
    """How a drive's clips become its terrain labels (measured on seven simulated parks: docs/audio.md)."""

    drive_prior: bool = True  # re-weight by the drive's own terrain shares (EM); the CNNs learnt on balanced sessions
    quiet_db: float = 2.0  # a wheel's clip this far below the other wheel's level is heard as nothing; 0: off
    quiet_width: int = 21  # clips of the running median the two wheels' level offset is taken against
    switch: float = 0.02  # a terrain change's probability a clip along a wheel's track; 0: no smoothing
    centred_on_fixes: bool = True  # cut the drive's clips about its GPS fixes, where the labels are read


def drive_prior(probabilities: np.ndarray, iterations: int = 200, tolerance: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """A drive's terrain shares by EM from its clips' probabilities [n, terrains] of a CNN trained on balanced classes
    (Saerens, Latinne and Decaestecker 2002, "Adjusting the outputs of a classifier to new a priori probabilities"), and
    the probabilities re-weighted by them: a terrain the drive hardly crosses needs stronger evidence."""
    k = probabilities.shape[1]
    shares = np.full(k, 1 / k)
    for _ in range(iterations):
        posterior = probabilities * shares * k  # the training prior is 1 / k a terrain
        posterior /= posterior.sum(axis=1, keepdims=True)
        previous, shares = shares, posterior.mean(axis=0)
        if np.abs(shares - previous).max() < tolerance:
            break
    posterior = probabilities * shares * k
    return posterior / posterior.sum(axis=1, keepdims=True), shares


def clip_levels(samples: np.ndarray, rate: int, clip_s: float) -> np.ndarray:
    """The level in dB [clips, channels] (mean square) of each clip `cut_clips` cuts from a [samples, channels]
    recording: the clips the CNN hears."""
    return 10 * np.log10(np.mean(np.square(cut_clips(samples, rate, clip_s), dtype=np.float64), axis=-1) + 1e-20)


def quiet_clips(levels_db: np.ndarray, drop_db: float, width: int = 21) -> np.ndarray:
    """[clips, channels] True where a wheel's clip (rows in time order) lies `drop_db` below the other wheels' mean
    level, against that offset's running median over `width` clips: the wheel's contact sound fell under the motor,
    which every wheel hears alike (a terrain change moves the wheels nearly always together). None is quiet with one
    channel: nothing to compare it with."""
    channels = levels_db.shape[1]
    if channels < 2 or not drop_db:
        return np.zeros(levels_db.shape, bool)
    others = (levels_db.sum(axis=1, keepdims=True) - levels_db) / (channels - 1)
    offset = levels_db - others
    offset = offset - median_filter(offset, size=(width, 1), mode="nearest")
    return offset < -drop_db


def along_track(probabilities: np.ndarray, switch: float | np.ndarray) -> np.ndarray:
    """Forward-backward over one wheel's clips [n, terrains] in time order: from clip to clip the terrain moves to
    another at random with probability `switch` (one, or one a step [n - 1]), else stays; the clips' probabilities as
    their evidence."""
    n, k = probabilities.shape
    change = np.broadcast_to(np.asarray(switch, np.float64), (max(n - 1, 0),))
    forward = np.empty_like(probabilities)
    if n == 0:
        return forward
    forward[0] = probabilities[0] / probabilities[0].sum()
    for i in range(1, n):
        forward[i] = ((1 - change[i - 1]) * forward[i - 1] + change[i - 1] * (1 - forward[i - 1]) / (k - 1)) * probabilities[i]
        forward[i] /= forward[i].sum()
    backward = np.ones_like(probabilities)
    for i in range(n - 2, -1, -1):
        message = probabilities[i + 1] * backward[i + 1]
        backward[i] = (1 - change[i]) * message + change[i] * (message.sum() - message) / (k - 1)
        backward[i] /= backward[i].sum()
    posterior = forward * backward
    return posterior / posterior.sum(axis=1, keepdims=True)


def label_clips(frames: list[pd.DataFrame], config: LabellingConfig, quiet: np.ndarray | None = None) -> pd.DataFrame:
    """A drive's terrain labels from each CNN's clip predictions (`classify_samples`' columns, the same clips in the
    same row order): their probabilities averaged, re-weighted by the drive's shares, uniform on the rows `quiet` marks
    (a bool a row), smoothed along each channel's clips in time order; the terrain their argmax. Columns as given,
    plus `quiet`."""
    out = frames[0].drop(columns=[*PROBABILITIES, "terrain"]).copy()
    for frame in frames[1:]:
        if not frame[["t_start_us", "channel"]].equals(frames[0][["t_start_us", "channel"]]):
            raise ValueError("the CNNs' clip predictions are not of the same clips in the same order")
    mean = np.mean([frame[PROBABILITIES].to_numpy(np.float64) for frame in frames], axis=0)
    if config.drive_prior and len(mean):
        mean = drive_prior(mean)[0]
    quiet = np.zeros(len(mean), bool) if quiet is None else np.asarray(quiet, bool)
    mean[quiet] = 1 / mean.shape[1]
    if config.switch:
        for channel in np.unique(out["channel"]):
            rows = np.flatnonzero(out["channel"].to_numpy() == channel)
            rows = rows[np.argsort(out["t_start_us"].to_numpy()[rows], kind="stable")]
            mean[rows] = along_track(mean[rows], config.switch)
    out["terrain"] = np.asarray(TERRAINS)[mean.argmax(1)] if len(mean) else []
    out[PROBABILITIES] = mean
    out["quiet"] = quiet
    return out


def fix_phase_s(fix_us: int, start_us: int, clip_s: float) -> float:
    """Where in [0, clip_s) a recording starting at `start_us` is cut so that a clip is centred on the GPS fix at
    `fix_us`: the labels are read at the fixes, and a fix on a clip's edge is scored by a clip half past it."""
    return float(((fix_us - start_us) * 1e-6 - clip_s / 2) % clip_s)
