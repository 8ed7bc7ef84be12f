"""Whether the classifier's confidence means what it says: reliability bins and expected calibration error.

The weak radar labels keep only confident clips, so a confidence that overstates the accuracy
turns into label noise. Equal-width bins, as Guo et al. (2017) define ECE.
"""

from __future__ import annotations

import numpy as np
import pandas as pd


def reliability(confidence: np.ndarray, correct: np.ndarray, bins: int = 10) -> pd.DataFrame:
    """Per confidence bin [low, high): its clips, their mean confidence and their accuracy (empty bins left out)."""
    confidence = np.asarray(confidence, dtype=np.float64)
    correct = np.asarray(correct, dtype=bool)
    index = np.minimum((confidence * bins).astype(int), bins - 1)
    clips = np.bincount(index, minlength=bins)
    seen = np.flatnonzero(clips)
    return pd.DataFrame(
        {
            "low": seen / bins,
            "high": (seen + 1) / bins,
            "clips": clips[seen],
            "confidence": np.bincount(index, confidence, bins)[seen] / clips[seen],
            "accuracy": np.bincount(index, correct, bins)[seen] / clips[seen],
        }
    )


def expected_calibration_error(confidence: np.ndarray, correct: np.ndarray, bins: int = 10) -> float:
    """The clip-weighted mean gap between confidence and accuracy over the bins (0: calibrated)."""
    table = reliability(confidence, correct, bins)
    if table.empty:
        return float("nan")
    return float((table["clips"] * (table["confidence"] - table["accuracy"]).abs()).sum() / table["clips"].sum())
