"""Training and evaluating the terrain CNN on leak-free splits of per-terrain sessions."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict

import numpy as np
import torch
from torch import nn

from keepoff_dagster.audio import features as feat
from keepoff_dagster.audio.augment import AugmentConfig, augment
from keepoff_dagster.audio.clips import ClipSet
from keepoff_dagster.audio.config import TrainConfig
from keepoff_dagster.audio.model import TerrainCNN, to_artifact
from keepoff_dagster.formats.sequence import TERRAINS

log = logging.getLogger(__name__)
AUGMENT_CHUNK = 256  # clips augmented and featurised at a time


def balanced_batches(labels: np.ndarray, batch_size: int, rng: np.random.Generator) -> list[np.ndarray]:
    """One epoch of batches holding each class equally often (minority classes are resampled)."""
    per_class = [np.flatnonzero(labels == c) for c in np.unique(labels)]
    per_epoch = max(len(p) for p in per_class)
    draws = [rng.permutation(np.resize(rng.permutation(p), per_epoch)) for p in per_class]
    order = rng.permutation(np.stack(draws, axis=1).ravel())
    return [order[i : i + batch_size] for i in range(0, len(order), batch_size)]


def augmented_copies(data: ClipSet, config: AugmentConfig, rng: np.random.Generator) -> np.ndarray | None:
    """Features of `config.copies` augmented versions of every training clip [copies, n, bands, frames], float16.

    Computed once before the epochs (featurising is dearer than a CNN step), in chunks of clips to
    bound memory; a batch then swaps a clip for one of its copies. None where the clip set keeps no
    waveforms or augmentation is off.
    """
    if data.samples is None or data.recompute is None or config.probability <= 0 or config.copies < 1:
        return None
    keep = data.split == "train"
    waves, labels = data.samples[keep], data.y[keep]
    out = np.empty((config.copies, *data.x[keep].shape), dtype=np.float16)
    for copy in range(config.copies):
        for start in range(0, len(waves), AUGMENT_CHUNK):
            part = slice(start, start + AUGMENT_CHUNK)
            out[copy, part] = data.recompute(augment(waves[part], labels[part], waves, labels, rng, config))
    return out


def predict_proba(
    model: TerrainCNN,
    x: np.ndarray,
    batch_size: int = 256,
    device: torch.device | str = "cpu",
    memory_format: torch.memory_format = torch.contiguous_format,
) -> np.ndarray:
    """Class probabilities [n, terrains] of features [n, bands, frames], computed on `device` (the model moved there)
    with the clips laid out in `memory_format` (the model's, where `train` laid it out)."""
    model.eval().to(device)
    with torch.inference_mode():
        out = [
            torch.softmax(model(_batch(x[i : i + batch_size], device, memory_format)), dim=1).cpu().numpy()
            for i in range(0, len(x), batch_size)
        ]
    return np.concatenate(out) if out else np.zeros((0, len(TERRAINS)), np.float32)


def _batch(x: np.ndarray, device: torch.device | str, memory_format: torch.memory_format) -> torch.Tensor:
    """Clips [n, bands, frames] as the CNN's input [n, 1, bands, frames] on `device`, laid out in `memory_format`."""
    return torch.from_numpy(x)[:, None].to(device).contiguous(memory_format=memory_format)


def train(
    data: ClipSet,
    config: TrainConfig,
    seed: int,
    on_epoch: Callable[[int, dict[str, float]], None] | None = None,
    device: torch.device | str = "cpu",
    copies: np.ndarray | None = None,
    memory_format: torch.memory_format = torch.contiguous_format,
) -> tuple[TerrainCNN, list[dict[str, float]]]:
    """Train with a seed, class-balanced batches and early stopping on `device`; returns the best model (on the CPU)
    and the history. `copies`: the training clips' augmented copies (`augmented_copies`) where several trainings
    share them (the comparison's seeds), else drawn here from the seed. `memory_format`: the layout of the CNN and
    its batches (channels-last trains the same CNN faster on a CPU, to other rounding)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = TerrainCNN(config.cnn).to(device, memory_format=memory_format)
    optimiser = torch.optim.AdamW(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    loss_fn = nn.CrossEntropyLoss()
    x_train, y_train = data.part("train")
    x_val, y_val = data.part("validation")
    if len(x_train) == 0 or len(x_val) == 0:
        raise ValueError(
            f"{len(x_train)} training and {len(x_val)} validation clips: the sessions are too short for the split blocks"
        )
    if copies is None:
        copies = augmented_copies(data, config.augment, rng)
    best, best_loss, waited, history = None, np.inf, 0, []
    for epoch in range(config.epochs):
        model.train()
        losses = []
        for batch in balanced_batches(y_train, config.batch_size, rng):
            x = x_train[batch]
            if copies is not None:
                changed = np.flatnonzero(rng.random(len(batch)) < config.augment.probability)
                x[changed] = copies[rng.integers(0, len(copies), len(changed)), batch[changed]]
            xb = _batch(x, device, memory_format)
            yb = torch.from_numpy(y_train[batch]).long().to(device)
            optimiser.zero_grad()
            loss = loss_fn(model(xb), yb)
            loss.backward()
            optimiser.step()
            losses.append(loss.item())
        probabilities = predict_proba(model, x_val, device=device, memory_format=memory_format)
        val_loss = float(
            nn.functional.nll_loss(torch.log(torch.from_numpy(probabilities) + 1e-9), torch.from_numpy(y_val).long())
        )
        row = {
            "epoch": epoch,
            "train_loss": float(np.mean(losses)),
            "val_loss": val_loss,
            "val_accuracy": float(np.mean(probabilities.argmax(1) == y_val)),
        }
        history.append(row)
        if on_epoch:
            on_epoch(epoch, row)
        log.info(
            "epoch %d: train loss %.4f, validation loss %.4f, accuracy %.4f",
            epoch,
            row["train_loss"],
            val_loss,
            row["val_accuracy"],
        )
        if val_loss < best_loss * (1 - config.min_improvement):  # relative: a near-zero loss stops improving
            best_loss, waited = val_loss, 0
            best = {k: v.detach().clone() for k, v in model.state_dict().items()}
        else:
            waited += 1
            if waited >= config.patience:
                break
    model.load_state_dict(best)
    return model.cpu().eval(), history


def confusion(y_true: np.ndarray, y_pred: np.ndarray, classes: int = len(TERRAINS)) -> np.ndarray:
    """[true, predicted] counts."""
    return np.bincount(y_true * classes + y_pred, minlength=classes * classes).reshape(classes, classes)


def scores(y_true: np.ndarray, y_pred: np.ndarray) -> dict[str, float]:
    """Accuracy and per-class precision and recall."""
    matrix = confusion(y_true, y_pred)
    out = {"accuracy": float(np.trace(matrix) / max(matrix.sum(), 1))}
    for c, name in enumerate(TERRAINS):
        out[f"precision_{name}"] = float(matrix[c, c] / max(matrix[:, c].sum(), 1))
        out[f"recall_{name}"] = float(matrix[c, c] / max(matrix[c].sum(), 1))
    return out


def artifact(model: TerrainCNN, feature: str, clip_s: float, features: feat.FeatureConfig, config: TrainConfig) -> dict:
    """The classifier as stored: weights plus everything needed to compute its input again."""
    return to_artifact(
        model,
        {
            "feature": feature,
            "clip_s": clip_s,
            "features": asdict(features),
            "cnn": asdict(config.cnn),
            "terrains": list(TERRAINS),
        },
    )
