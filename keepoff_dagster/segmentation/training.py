"""Training the route U-Net on weak labels: masked, class-weighted loss; crop (stage 1) and whole-scan (stage 2) loops."""

from __future__ import annotations

import io
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch convention)
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from keepoff_dagster.formats.files import write_bytes_atomic
from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE, UNKNOWN
from keepoff_dagster.segmentation.augment import CropSampler
from keepoff_dagster.segmentation.config import VIEWS, StageConfig, UNetConfig
from keepoff_dagster.segmentation.parallel import (
    global_mean,
    global_total,
    global_weighted_mean,
    mean_over_ranks,
    memory_format,
)
from keepoff_dagster.segmentation.runtime import CompiledUNet, for_scans  # OpenVINO where scans pay
from keepoff_dagster.segmentation.unet import UNet

UNLABELLED = 2  # inside the training views only: a pixel of the scan that no source labelled


def class_weights(labels: np.ndarray, cap: float) -> tuple[float, float]:
    """(route, not-route) loss weights that give both labelled classes the same total weight (the rarer one capped).

    Which class is rare depends on the labels: the audio labels mostly route (the vehicle keeps
    to paths), hand labels and pseudo-labels mostly not.
    """
    route, other = int((labels == ROUTE).sum()), int((labels == NOT_ROUTE).sum())
    total = max(route + other, 1)
    return float(min(total / (2 * max(route, 1)), cap)), float(min(total / (2 * max(other, 1)), cap))


def masked_loss(
    logits: torch.Tensor, labels: torch.Tensor, weights: tuple[float, float], unlabelled_weight: float = 0.0
) -> torch.Tensor:
    """Binary cross-entropy over labelled pixels only (255 contributes nothing), each class weighted by `weights`.

    With `unlabelled_weight`, pixels marked UNLABELLED add that weight times their mean
    cross-entropy against not-route.
    """
    known = (labels == ROUTE) | (labels == NOT_ROUTE)
    target = (labels == ROUTE).to(logits.dtype)
    cross_entropy = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    loss = logits.sum() * 0.0
    if global_total(known):
        loss = global_weighted_mean(cross_entropy, torch.where(target > 0, weights[0], weights[1]) * known)
    unlabelled = labels == UNLABELLED
    if unlabelled_weight > 0 and global_total(unlabelled):
        loss = loss + unlabelled_weight * global_mean(cross_entropy, unlabelled)
    return loss


def pu_loss(logits: torch.Tensor, labels: torch.Tensor, prior: float, labelled_negative_share: float = 0.5) -> torch.Tensor:
    """Non-negative PU risk (nnPU) with the labelled negatives as a second estimate of the not-route risk.

    Route labels are a sample of route pixels, unlabelled pixels a mix with route share `prior`;
    the not-route risk is estimated from the unlabelled pixels minus the route labels' share of
    it (clamped at zero: the correction that keeps a flexible model from over-fitting) and from
    the not-route labels, mixed by `labelled_negative_share`. No class weights: the minimiser is
    the posterior at the prior, so p >= 0.5 is the decision with the prior built in.
    """
    route, other, unlabelled = labels == ROUTE, labels == NOT_ROUTE, labels == UNLABELLED
    routes, others, unlabelled_pixels = (global_total(mask) for mask in (route, other, unlabelled))
    positive_as_route = F.softplus(-logits)
    as_not_route = F.softplus(logits)
    loss = logits.sum() * 0.0
    if routes:
        loss = loss + prior * global_mean(positive_as_route, route)
    if unlabelled_pixels:
        correction = prior * global_mean(as_not_route, route) if routes else 0.0
        from_unlabelled = global_mean(as_not_route, unlabelled) - correction
        share = labelled_negative_share if others else 0.0
        # Below zero the estimate has over-fitted: step back up its gradient instead (Kiryo's trick), decided on the
        # global batch's estimate so that every rank takes the same branch.
        loss = loss + (1 - share) * (from_unlabelled if mean_over_ranks(from_unlabelled) >= 0 else -from_unlabelled)
    else:
        share = 1.0 if others else 0.0
    if others:
        loss = loss + share * (1 - prior) * global_mean(as_not_route, other)
    return loss


@dataclass(frozen=True)
class Checkpoint:
    """Where a stage keeps its state, and the fingerprint of what it trains on (another fingerprint: start afresh)."""

    path: Path
    fingerprint: str

    def load(self) -> dict | None:
        """The saved state, or None when there is none or it belongs to other inputs."""
        if not self.path.is_file():
            return None
        state = torch.load(io.BytesIO(self.path.read_bytes()), weights_only=True, map_location="cpu")
        return state if state.get("fingerprint") == self.fingerprint else None

    def save(self, state: dict) -> None:
        buffer = io.BytesIO()
        torch.save({**state, "fingerprint": self.fingerprint}, buffer)
        write_bytes_atomic(self.path, buffer.getvalue())


class Stage(NamedTuple):
    """What a stage returns: its logged history and the last iterate's weights (the model holds the average)."""

    history: list[dict[str, float]]
    last_iterate: dict[str, torch.Tensor]


def weight_average(model: torch.nn.Module, config: StageConfig) -> AveragedModel | None:
    """The exponential moving average of the weights and batch-norm statistics over about `ema_share` of the
    stage's steps (decay 1 - 1/steps), or None when `ema_share` is 0."""
    if config.ema_share <= 0:
        return None
    steps = max(config.ema_share * config.iterations, 1.0)
    return AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(1.0 - 1.0 / steps), use_buffers=True)


def _stage_data(
    images: np.ndarray, labels: np.ndarray, config: StageConfig, seed: int, groups: list[str] | None
) -> tuple[CropSampler, tuple[float, float]]:
    """The stage's crop sampler (seeded by `seed`, torch's generator too) and its class weights; the scans' unlabelled
    pixels are marked apart from the unknown where the loss uses them."""
    torch.manual_seed(seed)
    weights = class_weights(labels, config.max_class_weight)
    if config.unlabelled_weight > 0 or config.route_prior > 0:
        labels = np.where(labels == UNKNOWN, UNLABELLED, labels).astype(np.uint8)
    pair = (torch.from_numpy(images)[:, None], torch.from_numpy(labels)[:, None])
    return CropSampler(*pair, config.crop or images.shape[-1], config.augment, seed, groups), weights


def train_stage(
    model: UNet,
    images: np.ndarray,
    labels: np.ndarray,
    config: StageConfig,
    seed: int,
    on_log: Callable[[int, dict[str, float]], None] | None = None,
    device: torch.device | str = "cpu",
    groups: list[str] | None = None,
    checkpoint: Checkpoint | None = None,
    rank: int = 0,
    world: int = 1,
) -> Stage:
    """Train `model` in place on normalised images [n, W, W] and labels [n, W, W]; it ends holding the weight average.

    Every `log_every` iterations: mean loss, and the route IoU on the labelled pixels of the
    views of that stretch (how well the model fits its own labels). With a `checkpoint`, the
    state is saved there at each of those points, and a saved state is resumed from. The
    exponential moving average of the weights (`weight_average`) is what the model holds at the
    end: it moves less between seeds than the last iterate, which is returned beside the history.

    In a world of `world` ranks `model` comes placed and wrapped (`parallel.distribute`): every rank
    draws with the same `seed`, trains on its `rank`'s share of each global batch, and rank 0 alone
    saves the checkpoint, which every rank resumes from (they hold the same state).
    """
    sampler, weights = _stage_data(images, labels, config, seed, groups)
    module = getattr(model, "module", model)  # under DistributedDataParallel: the U-Net it wraps
    layout = memory_format(device)
    if module is model:
        model.to(device, memory_format=layout)  # a wrapped model was placed before DistributedDataParallel wrapped it
    state = TrainingState.start(model, module, sampler, config)
    history, first = state.restore(checkpoint.load() if checkpoint else None)
    losses, counts = [], np.zeros(3)
    model.train()
    for step in range(first, config.iterations + 1):
        x, y = sampler.sample(config.batch_size, whole=config.crop == 0, rank=rank, world=world)
        x, y = x.to(device, memory_format=layout), y.to(device)
        logits = model(x)
        loss = stage_loss(logits, y, weights, config)
        state.optimiser.zero_grad(set_to_none=True)
        loss.backward()
        state.step()
        losses.append(loss.item())
        counts += label_fit_counts(logits, y)
        if step % config.log_every == 0 or step == config.iterations:
            row = {"step": step, "loss": float(np.mean(losses)), "label_iou": float(counts[0] / max(counts.sum(), 1.0))}
            history.append(row)
            if on_log:
                on_log(step, row)
            losses, counts = [], np.zeros(3)
            if checkpoint and rank == 0:
                checkpoint.save(state.saved(step, history))
    last = {k: v.detach().cpu().clone(memory_format=torch.contiguous_format) for k, v in module.state_dict().items()}
    if state.average is not None:
        module.load_state_dict(state.average.module.state_dict())
    return Stage(history, last)


def stage_loss(logits: torch.Tensor, y: torch.Tensor, weights: tuple[float, float], config: StageConfig) -> torch.Tensor:
    """The stage's loss: non-negative PU risk with a route prior (`route_prior` above 0), else the masked one."""
    if config.route_prior > 0:
        return pu_loss(logits, y, config.route_prior)
    return masked_loss(logits, y, weights, config.unlabelled_weight)


@torch.no_grad()
def label_fit_counts(logits: torch.Tensor, y: torch.Tensor) -> np.ndarray:
    """(true positives, false positives, false negatives) of the decision p > 0.5 on a batch's labelled pixels."""
    known = (y == ROUTE) | (y == NOT_ROUTE)
    p, t = (logits > 0) & known, (y == ROUTE) & known
    return np.array([float((p & t).sum()), float((p & ~t).sum()), float((~p & t).sum())])


@dataclass
class TrainingState:
    """What a stage steps and what its checkpoint holds: the model, AdamW with its one-cycle schedule, the weight
    average (`weight_average`, of the unwrapped module), the sampler's generator and torch's RNG."""

    model: torch.nn.Module
    module: torch.nn.Module
    sampler: CropSampler
    optimiser: torch.optim.Optimizer
    schedule: torch.optim.lr_scheduler.LRScheduler
    average: AveragedModel | None

    @classmethod
    def start(cls, model: torch.nn.Module, module: torch.nn.Module, sampler: CropSampler, config: StageConfig) -> TrainingState:
        average = weight_average(module, config)
        optimiser = torch.optim.AdamW(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
        schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=config.learning_rate, total_steps=config.iterations)
        return cls(model, module, sampler, optimiser, schedule, average)

    def step(self) -> None:
        """The optimiser's and the schedule's step, then the weight average's."""
        self.optimiser.step()
        self.schedule.step()
        if self.average is not None:
            self.average.update_parameters(self.module)

    def saved(self, step: int, history: list[dict]) -> dict:
        """A checkpoint after `step`."""
        return {
            "step": step,
            "history": history,
            "model": self.model.state_dict(),
            "optimiser": self.optimiser.state_dict(),
            "schedule": self.schedule.state_dict(),
            "sampler": self.sampler.generator.get_state(),
            "torch": torch.get_rng_state(),
            **({"average": self.average.state_dict()} if self.average is not None else {}),
        }

    def restore(self, saved: dict | None) -> tuple[list[dict], int]:
        """Back to a checkpoint (`saved`), if any: (the history so far, the first step still to take)."""
        if saved is None:
            return [], 1
        self.model.load_state_dict(saved["model"])
        self.optimiser.load_state_dict(saved["optimiser"])
        self.schedule.load_state_dict(saved["schedule"])
        self.sampler.generator.set_state(saved["sampler"])
        torch.set_rng_state(saved["torch"])
        if self.average is not None:
            self.average.load_state_dict(saved["average"])
        return saved["history"], saved["step"] + 1


def new_model(config: UNetConfig, seed: int) -> UNet:
    torch.manual_seed(seed)
    return UNet(config)


def _view(x: torch.Tensor, k: int, inverse: bool = False) -> torch.Tensor:
    """View k of a batch [b, 1, W, W] (k % 4 quarter turns, mirrored for k >= 4), or its inverse: exact, no resampling."""
    turns, mirror = k % 4, k >= 4
    if not inverse:
        x = torch.flip(x, dims=(-1,)) if mirror else x
        return torch.rot90(x, turns, dims=(-2, -1))
    x = torch.rot90(x, -turns, dims=(-2, -1))
    return torch.flip(x, dims=(-1,)) if mirror else x


@torch.no_grad()
def predict(
    model: UNet | CompiledUNet, images: np.ndarray, batch_size: int = 8, device: torch.device | str = "cpu", views: int = 1
) -> np.ndarray:
    """Route probabilities [n, W, W] float32 of normalised whole scans, computed on `device`, averaged over `views`
    exact rotations and mirrorings of each scan (1: the scan alone; the radar sees a path the same at any heading)."""
    if views not in VIEWS:
        raise ValueError(f"views must be one of {VIEWS}, not {views}")
    model = for_scans(model, device, *images.shape[-2:], pixels=images.size * views)
    model.eval().to(device)
    out = []
    for start in range(0, len(images), batch_size):
        x = torch.from_numpy(np.ascontiguousarray(images[start : start + batch_size]))[:, None].to(device)
        p = sum(_view(torch.sigmoid(model(_view(x, k))), k, inverse=True) for k in range(views)) / views
        out.append(p[:, 0].cpu().numpy())
    model.cpu()
    return np.concatenate(out) if out else np.zeros((0, *images.shape[1:]), np.float32)
