"""The paper's audio comparison: the three features over seeds, clip length, and the traversal test of a drive."""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from keepoff_dagster.audio import features as feat
from keepoff_dagster.audio.augment import AugmentConfig
from keepoff_dagster.audio.clips import ClipSet
from keepoff_dagster.audio.dataset import (
    PREDICTION_COLUMNS,
    classify_samples,
    clip_set,
    featurise,
    session_clips,
    traversal_accuracy,
)
from keepoff_dagster.audio.labelling import LabellingConfig, clip_levels, fix_phase_s, label_clips, quiet_clips
from keepoff_dagster.audio.model import TerrainCNN
from keepoff_dagster.audio.training import TrainConfig, augmented_copies, confusion, predict_proba, scores, train
from keepoff_dagster.formats import TERRAINS, Sequence
from keepoff_dagster.workers import run_jobs

log = logging.getLogger(__name__)

PAPER = {"stft": 0.985, "mel": 0.988, "gammatone": 0.994, "gammatone traversal accuracy": 0.984}
"""What the paper reports (Williams et al. 2020): held-out clip accuracy per feature, and the gammatonegram's on a drive."""


def evaluate_on(
    data: ClipSet,
    config: TrainConfig,
    seed: int,
    on_epoch: Callable[[int, dict[str, float]], None] | None = None,
    device: torch.device | str = "cpu",
    copies: np.ndarray | None = None,
    memory_format: torch.memory_format = torch.contiguous_format,
) -> tuple[TerrainCNN, dict, np.ndarray, list]:
    """Train one model on a clip set (on `device`, with the augmented `copies` where given, laid out in
    `memory_format`); return it, its test scores, its test confusion matrix and its history."""
    model, history = train(data, config, seed, on_epoch, device, copies, memory_format)
    x, y = data.part("test")
    predicted = predict_proba(model, x, device=device, memory_format=memory_format).argmax(1)
    return model, {**scores(y, predicted), "test_clips": len(y), "epochs": len(history)}, confusion(y, predicted), history


COPIES_SEED = 0  # the comparison's augmented copies are drawn with this seed, whichever seeds train on them
LAYOUT = torch.channels_last  # the comparison's CNNs: the same CNN as the product's, 1.5 to 2 times faster on a CPU


def equal_steps(config: TrainConfig, train_clips: int, reference_clips: int) -> TrainConfig:
    """`config` with its epochs and patience scaled so that `train_clips` training clips take the steps that
    `reference_clips` take in `config` (a 1 s cut has half the 0.5 s clips: twice the epochs), so that the clip
    lengths are compared at one budget of steps, not of epochs."""
    scale = reference_clips / max(train_clips, 1)
    return replace(config, epochs=max(1, int(config.epochs * scale + 0.5)), patience=max(1, int(config.patience * scale + 0.5)))


@dataclass(frozen=True)
class Training:
    """One training of the comparison: the clip set saved in `folder` (`save_clip_set`), its budget and its seed."""

    folder: Path
    config: TrainConfig
    seed: int


def save_clip_set(data: ClipSet, feature: feat.Feature, folder: Path) -> Path:
    """A clip set's arrays and feature in `folder` (new), for the workers that train on it to map, not to be sent."""
    folder.mkdir(parents=True)
    arrays = {"x": data.x, "y": data.y, "split": np.asarray(data.split, dtype=str), "samples": data.samples}
    for name, array in arrays.items():  # the split as fixed-width text, not objects: every array maps
        np.save(folder / f"{name}.npy", array, allow_pickle=False)
    (folder / "feature").write_text(feature)
    return folder


def draw_copies(folder: Path, augment: AugmentConfig) -> None:
    """The augmented copies of a saved clip set's training clips, drawn once (`COPIES_SEED`) for every seed trained on
    it and saved beside it (featurising them costs as much as a cheap training): the seeds then differ in the CNN's
    start and the batches, not the copies."""
    data = _saved_clip_set(folder)
    copies = augmented_copies(data, augment, np.random.default_rng(COPIES_SEED))
    if copies is not None:
        np.save(folder / "copies.npy", copies, allow_pickle=False)


def _saved_clip_set(folder: Path) -> ClipSet:
    """A clip set saved by `save_clip_set`, its arrays mapped, not read."""
    x, y, split, samples = (np.load(folder / f"{name}.npy", mmap_mode="r") for name in ("x", "y", "split", "samples"))
    recompute = partial(featurise, feature=(folder / "feature").read_text(), config=feat.FeatureConfig())
    return ClipSet(x, np.asarray(y), np.asarray(split), samples, recompute)


def train_one(training: Training, device: torch.device | str) -> tuple[dict, np.ndarray]:
    """One training's test scores and confusion matrix (in a worker or in process), on the copies `draw_copies` saved."""
    saved = training.folder / "copies.npy"
    copies = np.load(saved, mmap_mode="r") if saved.exists() else None
    data = _saved_clip_set(training.folder)
    _, result, matrix, _ = evaluate_on(data, training.config, training.seed, device=device, copies=copies, memory_format=LAYOUT)
    return result, matrix


def _one_torch_thread() -> None:
    torch.set_num_threads(1)


def run_trainings(trainings: list[Training], workers: int, device: torch.device | str = "cpu") -> list[tuple[dict, np.ndarray]]:
    """Every training's scores, each on one thread, so that how many run at once (`workers` processes on the CPU, one
    on a GPU) changes no figure: in process where that is one, else in a pool that dies with this process. Each clip
    set's copies are drawn first, once; the dearest trainings (most clip frames, most epochs) start first."""
    pool = workers if torch.device(device).type == "cpu" else 1
    clip_sets = dict.fromkeys((training.folder, training.config.augment) for training in trainings)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # in process as in every worker (`_one_torch_thread`)
    try:
        run_jobs([(draw_copies, key) for key in clip_sets], pool, preload=[__name__], setup=_one_torch_thread)
        jobs = [(train_one, (training, device)) for training in trainings]
        return run_jobs(jobs, pool, preload=[__name__], setup=_one_torch_thread, first=_dearest_first(trainings))
    finally:
        torch.set_num_threads(threads)


def _dearest_first(trainings: list[Training]) -> list[int]:
    """The trainings' order by their cost, dearest first (clip frames times epochs), so that a pool ends together."""

    def cost(training: Training) -> float:
        x = np.load(training.folder / "x.npy", mmap_mode="r")
        return float(np.prod(x.shape) * training.config.epochs)

    return sorted(range(len(trainings)), key=lambda k: -cost(trainings[k]))


def compare(
    datasets: dict[str, ClipSet],
    sessions: list[tuple[str, Path]],
    config: TrainConfig,
    seeds: list[int],
    lengths: list[float],
    scratch: Path,
    block_s: float = 10.0,
    split_seed: int = 0,
    workers: int = 1,
    device: torch.device | str = "cpu",
    report: Callable[[str], None] = log.info,
) -> pd.DataFrame:
    """The paper's comparison, a row a training: each feature's 0.5 s clip set (`datasets`) trained with `config` for
    every seed, then the gammatonegram at the other `lengths` (the sessions cut again with the same held-out blocks,
    `split_seed`) for the steps the 0.5 s clips take (`equal_steps`). The clip sets are saved under `scratch` for the
    `workers` that train on them (`run_trainings`)."""
    reference = int(np.sum(datasets["gammatone"].split == "train"))
    sets = [("feature", f, 0.5, save_clip_set(data, f, scratch / f), config) for f, data in datasets.items()]
    for clip_s in (length for length in lengths if length != 0.5):
        cut = session_clips(sessions, clip_s, block_s=block_s, seed=split_seed)
        data = clip_set(cut, "gammatone", feat.FeatureConfig())
        budget = equal_steps(config, int(np.sum(data.split == "train")), reference)
        sets.append(("clip_length", "gammatone", clip_s, save_clip_set(data, "gammatone", scratch / f"{clip_s:g}s"), budget))
    plan = [(study, f, clip_s, Training(folder, budget, seed)) for study, f, clip_s, folder, budget in sets for seed in seeds]
    results = run_trainings([training for *_, training in plan], workers, device)
    rows = []
    for (study, feature, clip_s, training), (result, matrix) in zip(plan, results, strict=True):
        epochs = result["epochs"]
        report(f"{feature} {clip_s:g} s seed {training.seed}: test accuracy {result['accuracy']:.4f} after {epochs} epochs")
        row = {"study": study, "feature": feature, "clip_s": clip_s, "seed": training.seed, **result}
        rows.append({**row, "confusion": json.dumps(matrix.tolist())} if study == "feature" else row)
    return pd.DataFrame(rows)


def summary_table(rows: pd.DataFrame, by: str) -> pd.DataFrame:
    """Mean and standard deviation over seeds, one row per `by` value."""
    metrics = [c for c in rows.columns if c.startswith(("accuracy", "precision_", "recall_"))]
    grouped = rows.groupby(by)[metrics]
    table = grouped.mean().add_suffix("_mean").join(grouped.std(ddof=0).add_suffix("_std"))
    table["seeds"] = rows.groupby(by)["seed"].nunique()
    return table.reset_index()


def summed_confusions(rows: pd.DataFrame) -> dict[str, np.ndarray]:
    """Each feature's test confusion matrix, summed over its seeds."""
    return {f: np.sum([json.loads(c) for c in group["confusion"]], axis=0) for f, group in rows.groupby("feature", sort=False)}


def markdown_comparison(features: pd.DataFrame) -> str:
    """The feature table (accuracy, per-class precision and recall over seeds) with the paper's figure beside ours."""
    table = summary_table(features, "feature")
    per_class = [f"{kind}_{t}" for kind in ("precision", "recall") for t in TERRAINS]
    header = ["feature", "ours: test accuracy (mean +- std)", *[c.replace("_", " ") for c in per_class], "seeds", "paper"]
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for _, row in table.iterrows():
        paper = f"{PAPER[row['feature']]:.3f}" if row["feature"] in PAPER else "—"
        cells = [
            row["feature"],
            f"{row['accuracy_mean']:.4f} +- {row['accuracy_std']:.4f}",
            *[f"{row[c + '_mean']:.3f}" for c in per_class],
            str(row["seeds"]),
            paper,
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        "Paper: 98.5 % (STFT), 98.8 % (mel) and 99.4 % (gammatonegram) on clips; the gammatonegram CNN 98.4 % on a drive."
        " The drives tell the features apart where the clips do not: `research/audio_drives.py`."
    )
    return "\n".join(lines)


def traversal_test(
    members: list[tuple[TerrainCNN, dict]],
    sequence: Sequence,
    labelling: LabellingConfig,
    device: torch.device | str = "cpu",
) -> tuple[pd.DataFrame, dict]:
    """Label a sequence's traversal audio at 2 Hz with the CNNs `members` (model, config) on `device`, by `labelling`
    (`label_clips`: the clips about the GPS fixes where it says so); compare with the true terrain under each wheel, if
    known."""
    clip_s = {float(config["clip_s"]) for _, config in members}
    if len(clip_s) != 1:
        raise ValueError(f"the terrain classifiers hear clips of different lengths ({sorted(clip_s)} s): train them alike")
    (length,) = clip_s
    fix_us = int(sequence.gps()["timestamp"].iloc[0]) if labelling.centred_on_fixes else None
    frames: list[list[pd.DataFrame]] = [[] for _ in members]
    quiet = []
    for path in sequence.audio_paths:
        samples, rate = sequence.read_audio(path)
        start_us = int(path.stem)
        first = round(fix_phase_s(fix_us, start_us, length) * rate) if fix_us is not None else 0
        samples, start_us = samples[first:], start_us + round(first / rate * 1e6)
        for part, (model, config) in zip(frames, members, strict=True):
            part.append(classify_samples(model, config, samples, rate, start_us, device))
        quiet.append(quiet_clips(clip_levels(samples, rate, length), labelling.quiet_db, labelling.quiet_width).ravel())
    if not quiet:
        return pd.DataFrame(columns=[*PREDICTION_COLUMNS, "quiet"]), {}
    predictions = label_clips([pd.concat(part, ignore_index=True) for part in frames], labelling, np.concatenate(quiet))
    result = traversal_accuracy(predictions, sequence.true_terrain()) if sequence.has_ground_truth else {}
    return predictions, result
