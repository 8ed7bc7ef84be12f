"""Labelled clips from per-terrain sessions, and terrain predictions for whole recordings."""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from keepoff_dagster.audio import features as feat
from keepoff_dagster.audio.calibration import expected_calibration_error, reliability
from keepoff_dagster.audio.clips import ClipSet, block_split, cut_clips
from keepoff_dagster.formats import PIPELINE_SAMPLE_RATE, TERRAINS, read_wav

if TYPE_CHECKING:
    import torch

    from keepoff_dagster.audio.model import TerrainCNN

PREDICTION_COLUMNS = ["t_start_us", "t_end_us", "channel", "terrain", *[f"p_{t}" for t in TERRAINS]]


def session_clips(sessions: list[tuple[str, Path]], clip_s: float = 0.5, block_s: float = 10.0, seed: int = 0) -> pd.DataFrame:
    """One row per clip and channel of every (terrain, WAV) session: session, terrain, label, split, samples.

    Blocks of `block_s` seconds of each session go whole to one split, and a clip's two channels
    (the same seconds) always share it. Sessions in the order given (the catalogue's: `catalogued_sessions`).
    """
    rows = []
    for terrain, wav in sessions:
        label = TERRAINS.index(terrain)
        samples, rate = read_wav(wav, min_rate=PIPELINE_SAMPLE_RATE)
        clips = cut_clips(samples, rate, clip_s)
        split = block_split(len(clips), clip_s, block_s=block_s, seed=seed)
        for i in range(len(clips)):
            for channel in range(clips.shape[1]):
                rows.append(
                    {
                        "session": wav.stem,
                        "terrain": terrain,
                        "label": label,
                        "split": split[i],
                        "clip": i,
                        "channel": channel,
                        "samples": clips[i, channel],
                    }
                )
    return pd.DataFrame(rows)


def featurise(samples: np.ndarray, feature: feat.Feature, config: feat.FeatureConfig, batch: int = 512) -> np.ndarray:
    """Features of clips [n, samples] in batches (bounded memory)."""
    parts = [feat.compute(feature, samples[i : i + batch], config) for i in range(0, len(samples), batch)]
    return np.concatenate(parts) if parts else np.zeros((0, 0, 0), np.float32)


def clip_set(clips: pd.DataFrame, feature: feat.Feature, config: feat.FeatureConfig) -> ClipSet:
    """Features of session clips (rows of `session_clips`), with their waveforms kept for augmentation."""
    samples = np.stack(clips["samples"].to_numpy()) if len(clips) else np.zeros((0, 1))
    return ClipSet(
        featurise(samples, feature, config),
        clips["label"].to_numpy(),
        clips["split"].to_numpy(),
        samples,
        partial(featurise, feature=feature, config=config),
    )


def classify_samples(
    model: TerrainCNN, model_config: dict, samples: np.ndarray, rate: int, start_us: int, device: torch.device | str = "cpu"
) -> pd.DataFrame:
    """Terrain of every clip of a [samples, channels] recording, per channel (the CLI's CSV columns), the CNN on
    `device`."""
    from keepoff_dagster.audio.training import predict_proba  # torch is imported only when a model runs

    features = feat.FeatureConfig(**model_config["features"])
    if rate != features.sample_rate:
        raise ValueError(f"audio at {rate} Hz, the model expects {features.sample_rate} Hz")
    clip_s = float(model_config["clip_s"])
    clips = cut_clips(samples, rate, clip_s)
    count, channels = clips.shape[:2]
    probabilities = predict_proba(
        model, featurise(clips.reshape(count * channels, -1), model_config["feature"], features), device=device
    )
    starts = start_us + np.round(np.arange(count) * clip_s * 1e6).astype(np.int64)
    frame = pd.DataFrame(
        {
            "t_start_us": np.repeat(starts, channels),
            "t_end_us": np.repeat(starts + round(clip_s * 1e6), channels),
            "channel": np.tile(np.arange(channels), count),
            "terrain": np.asarray(TERRAINS)[probabilities.argmax(1)] if len(probabilities) else [],
        }
    )
    for k, terrain in enumerate(TERRAINS):
        frame[f"p_{terrain}"] = probabilities[:, k] if len(probabilities) else []
    return frame


def clips_holding(clips: pd.DataFrame, stamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each timestamp, the row of `clips` (one channel's, sorted by t_start_us) whose [t_start_us, t_end_us) holds
    it, and whether one does."""
    starts, ends = clips["t_start_us"].to_numpy(), clips["t_end_us"].to_numpy()
    index = np.searchsorted(starts, stamps, side="right") - 1
    inside = (index >= 0) & (stamps < ends[np.clip(index, 0, len(ends) - 1)])
    return index, inside


def traversal_matches(
    predictions: pd.DataFrame, truth: pd.DataFrame, wheel_columns: tuple[str, str] = ("terrain_left", "terrain_right")
) -> pd.DataFrame:
    """Per GPS timestamp and wheel inside a clip of its microphone: the true and predicted terrain, the confidence."""
    parts = []
    for channel, column in enumerate(wheel_columns):
        own = predictions[predictions["channel"] == channel].sort_values("t_start_us")
        stamps = truth["timestamp"].to_numpy()
        index, inside = clips_holding(own, stamps)
        probabilities = own[[f"p_{t}" for t in TERRAINS]].to_numpy()[index[inside]]
        parts.append(
            pd.DataFrame(
                {
                    "timestamp": stamps[inside],
                    "wheel": column,
                    "true": truth[column].to_numpy()[inside],
                    "predicted": own["terrain"].to_numpy()[index[inside]],
                    "confidence": probabilities.max(axis=1) if len(probabilities) else np.zeros(0),
                }
            )
        )
    return pd.concat(parts, ignore_index=True)


def traversal_accuracy(
    predictions: pd.DataFrame, truth: pd.DataFrame, wheel_columns: tuple[str, str] = ("terrain_left", "terrain_right")
) -> dict:
    """Compare 2 Hz per-channel predictions with the true terrain under each wheel at the GPS timestamps.

    Also how well the confidence is calibrated: the expected calibration error and the reliability table.
    """
    matches = traversal_matches(predictions, truth, wheel_columns)
    correct = (matches["true"] == matches["predicted"]).to_numpy()
    per_wheel = {
        f"accuracy_{column}": float(correct[matches["wheel"] == column].mean())
        if (matches["wheel"] == column).any()
        else float("nan")
        for column in wheel_columns
    }
    return {
        "accuracy": float(correct.mean()) if len(correct) else 0.0,
        "points": len(correct),
        **per_wheel,
        "ece": expected_calibration_error(matches["confidence"].to_numpy(), correct),
        "reliability": reliability(matches["confidence"].to_numpy(), correct),
    }
