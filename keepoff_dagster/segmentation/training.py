"""Training the route U-Net on weak labels: masked, class-weighted loss; crop (stage 1) and whole-scan (stage 2) loops."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch convention)
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE, UNKNOWN
from keepoff_dagster.segmentation.augment import CropSampler
from keepoff_dagster.segmentation.config import PseudoLabelConfig, StageConfig, UNetConfig
from keepoff_dagster.segmentation.parallel import global_mean, global_total, global_weighted_mean, mean_over_ranks
from keepoff_dagster.segmentation.pseudo import ring_cuts
from keepoff_dagster.segmentation.unet import UNet

if TYPE_CHECKING:
    from keepoff_dagster.segmentation.curriculum import Checkpoint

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


def _neighbour_offsets(window: int, distance_px: float) -> torch.Tensor:
    """The Gaussian spatial weight [1, window², 1, 1] of each neighbour in a square window, the centre 0, summing to
    1: the loss is then a pixel's expected disagreement with a neighbour, on the scale of the labelled loss."""
    offsets = torch.arange(window, dtype=torch.float32) - window // 2
    squared = (offsets[:, None] ** 2 + offsets[None, :] ** 2).reshape(-1)
    spatial = torch.exp(-squared / (2 * distance_px**2))
    spatial[squared == 0] = 0.0
    return (spatial / spatial.sum()).view(1, -1, 1, 1)


def affinity_loss(
    logits: torch.Tensor, images: torch.Tensor, window: int, distance_px: float, feature_sigma: float
) -> torch.Tensor:
    """The gated CRF loss (Obukhov et al. 2019) for route / not route, on every pixel, labelled or not.

    At half resolution (the route probability and the scan 2x2-averaged, the scan then 3x3 box-smoothed so that
    single-look speckle does not set the affinity), each pixel's disagreement with its neighbours in a `window`
    square, p_i (1 - p_j) + (1 - p_i) p_j, weighted by a Gaussian of their distance (`distance_px`, the weights
    summing to 1) times a Gaussian of their smoothed scans' difference (`feature_sigma`), summed over neighbours
    inside the view and averaged over pixels. Written here because no kept library has it for PyTorch; `F.unfold`
    gathers the neighbours.
    """
    probability = F.avg_pool2d(torch.sigmoid(logits), 2)
    feature = F.avg_pool2d(F.avg_pool2d(images, 2), 3, stride=1, padding=1, count_include_pad=False)
    b, _, h, w = probability.shape

    def neighbours(t: torch.Tensor) -> torch.Tensor:
        return F.unfold(t, window, padding=window // 2).view(b, window * window, h, w)

    inside = neighbours(torch.ones_like(feature))
    similar = torch.exp(-((neighbours(feature) - feature) ** 2) / (2 * feature_sigma**2))
    kernel = _neighbour_offsets(window, distance_px).to(logits.device) * similar * inside
    near = neighbours(probability)
    disagreement = probability * (1 - near) + (1 - probability) * near
    per_pixel = (kernel * disagreement).sum(1)
    return global_mean(per_pixel, torch.ones_like(per_pixel, dtype=torch.bool))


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
    pseudo: PseudoLabelConfig | None = None,
) -> Stage:
    """Train `model` in place on normalised images [n, W, W] and labels [n, W, W]; it ends holding the weight average.

    Every `log_every` iterations: mean loss, and the route IoU on the labelled pixels of the
    views of that stretch (how well the model fits its own labels). With a `checkpoint`, the
    state is saved there at each of those points, and a saved state is resumed from. The
    exponential moving average of the weights (`weight_average`) is what the model holds at the
    end: it moves less between seeds than the last iterate, which is returned beside the history.

    In a world of `world` ranks `model` comes placed and wrapped (`parallel.distribute`): every rank
    draws with the same `seed`, trains on its `rank`'s share of each global batch, and rank 0 alone
    saves the checkpoint, which every rank resumes from (they hold the same state). With `teacher_views`, the
    weight average relabels each batch's unlabelled pixels by the `pseudo` cuts (`teacher_labels`).
    """
    unlabelled = config.unlabelled_weight > 0 or config.route_prior > 0  # the scan's unlabelled pixels marked apart
    if config.teacher_views and (config.crop or config.ema_share <= 0 or not unlabelled or config.teacher_views not in VIEWS):
        raise ValueError(
            f"teacher_views {config.teacher_views}: a mean teacher needs whole scans (crop 0, not {config.crop}), "
            f"the weight average (ema_share > 0, not {config.ema_share}), a loss that sees unlabelled pixels "
            f"(route_prior or unlabelled_weight above 0) and views among {VIEWS}"
        )
    torch.manual_seed(seed)
    weights = class_weights(labels, config.max_class_weight)
    if unlabelled:
        labels = np.where(labels == UNKNOWN, UNLABELLED, labels).astype(np.uint8)
    sampler = CropSampler(
        torch.from_numpy(images)[:, None],
        torch.from_numpy(labels)[:, None],
        config.crop or images.shape[-1],
        config.augment,
        seed,
        groups,
    )
    module = getattr(model, "module", model)  # under DistributedDataParallel: the U-Net it wraps
    if module is model:
        model.to(device)  # a wrapped model was placed before DistributedDataParallel wrapped it
    average = weight_average(module, config)
    optimiser = torch.optim.AdamW(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=config.learning_rate, total_steps=config.iterations)
    history, losses, counts = [], [], np.zeros(3)
    first = 1
    saved = checkpoint.load() if checkpoint else None
    if saved is not None:
        model.load_state_dict(saved["model"])
        optimiser.load_state_dict(saved["optimiser"])
        schedule.load_state_dict(saved["schedule"])
        sampler.generator.set_state(saved["sampler"])
        torch.set_rng_state(saved["torch"])
        if average is not None:
            average.load_state_dict(saved["average"])
        history, first = saved["history"], saved["step"] + 1
    model.train()
    for step in range(first, config.iterations + 1):
        x, y = sampler.sample(config.batch_size, whole=config.crop == 0, rank=rank, world=world)
        x, y = x.to(device), y.to(device)
        if config.teacher_views:
            y = teacher_labels(average.module, x, y, config.teacher_views, pseudo or PseudoLabelConfig())
            model.train()
        logits = model(x)
        if config.route_prior > 0:
            loss = pu_loss(logits, y, config.route_prior)
        else:
            loss = masked_loss(logits, y, weights, config.unlabelled_weight)
        if config.affinity_weight > 0:
            loss = loss + config.affinity_weight * affinity_loss(
                logits, x, config.affinity_window, config.affinity_distance_px, config.affinity_feature_sigma
            )
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        schedule.step()
        if average is not None:
            average.update_parameters(module)
        losses.append(loss.item())
        with torch.no_grad():
            known = (y == ROUTE) | (y == NOT_ROUTE)
            p, t = (logits > 0) & known, (y == ROUTE) & known
            counts += [float((p & t).sum()), float((p & ~t).sum()), float((~p & t).sum())]
        if step % config.log_every == 0 or step == config.iterations:
            row = {"step": step, "loss": float(np.mean(losses)), "label_iou": float(counts[0] / max(counts.sum(), 1.0))}
            history.append(row)
            if on_log:
                on_log(step, row)
            losses, counts = [], np.zeros(3)
            if checkpoint and rank == 0:
                checkpoint.save(
                    {
                        "step": step,
                        "history": history,
                        "model": model.state_dict(),
                        "optimiser": optimiser.state_dict(),
                        "schedule": schedule.state_dict(),
                        "sampler": sampler.generator.get_state(),
                        "torch": torch.get_rng_state(),
                        **({"average": average.state_dict()} if average is not None else {}),
                    }
                )
    last = {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}
    if average is not None:
        module.load_state_dict(average.module.state_dict())
    return Stage(history, last)


@torch.no_grad()
def teacher_labels(
    teacher: torch.nn.Module, x: torch.Tensor, y: torch.Tensor, views: int, pseudo: PseudoLabelConfig
) -> torch.Tensor:
    """A batch's labels [b, 1, W, W] with each of its unlabelled pixels (UNLABELLED: inside the scan, no label) made
    route or not route where the teacher's probability over `views` exact views passes the `pseudo` cuts about the
    scan's centre (`pseudo.ring_cuts`); the given labels are kept."""
    teacher.eval()
    probability = (sum(_view(torch.sigmoid(teacher(_view(x, k))), k, inverse=True) for k in range(views)) / views)[:, 0]
    out = y.clone()
    free = y == UNLABELLED
    for b, p in enumerate(probability.cpu().numpy()):
        route_at, not_route_at = (torch.from_numpy(cut).to(y.device) for cut in ring_cuts(p, pseudo))
        q = probability[b]
        out[b, 0][free[b, 0] & (q >= route_at)] = ROUTE
        out[b, 0][free[b, 0] & (q <= not_route_at) & (q < route_at)] = NOT_ROUTE
    return out


def new_model(config: UNetConfig, seed: int) -> UNet:
    torch.manual_seed(seed)
    return UNet(config)


VIEWS = (1, 2, 4, 8)  # test-time views: the scan, then rotations by 90 degrees, then those mirrored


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
    model: UNet, images: np.ndarray, batch_size: int = 8, device: torch.device | str = "cpu", views: int = 1
) -> np.ndarray:
    """Route probabilities [n, W, W] float32 of normalised whole scans, computed on `device`, averaged over `views`
    exact rotations and mirrorings of each scan (1: the scan alone; the radar sees a path the same at any heading)."""
    if views not in VIEWS:
        raise ValueError(f"views must be one of {VIEWS}, not {views}")
    model.eval().to(device)
    out = []
    for start in range(0, len(images), batch_size):
        x = torch.from_numpy(np.ascontiguousarray(images[start : start + batch_size]))[:, None].to(device)
        p = sum(_view(torch.sigmoid(model(_view(x, k))), k, inverse=True) for k in range(views)) / views
        out.append(p[:, 0].cpu().numpy())
    model.cpu()
    return np.concatenate(out) if out else np.zeros((0, *images.shape[1:]), np.float32)
