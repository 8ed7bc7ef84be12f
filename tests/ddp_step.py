"""One training step of the route U-Net on a global batch: run under torchrun (each rank saves what it computed), or
called in one process on the whole batch; tests/test_distributed.py compares the two."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from keepoff_dagster.presets import curriculum
from keepoff_dagster.segmentation.augment import CropSampler
from keepoff_dagster.segmentation.parallel import distribute, world_from_environment
from keepoff_dagster.segmentation.training import UNLABELLED, masked_loss, new_model, pu_loss

BATCH = 4  # a rank's share of the global batch


def scans(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Eight 64-pixel scans and labels with route, not-route and unlabelled pixels in different amounts each."""
    rng = np.random.default_rng(seed)
    images = rng.normal(size=(8, 1, 64, 64)).astype(np.float32)
    labels = np.full((8, 1, 64, 64), UNLABELLED, np.uint8)
    for k in range(8):
        labels[k, 0, 20 : 24 + 2 * k, :] = 1
        labels[k, 0, 40 + k :, : 10 + 5 * k] = 0
    return torch.from_numpy(images), torch.from_numpy(labels)


def step(rank: int, world: int, device: torch.device) -> dict[str, dict[str, torch.Tensor]]:
    """A forward and backward pass on this rank's share of the global batch of BATCH * world crops, with both losses:
    the gradients (averaged over ranks by DistributedDataParallel) and the batch-norm statistics after it."""
    config = curriculum("tiny").stage1
    out = {}
    for name in ("masked", "pu"):
        model = new_model(curriculum("tiny").unet, seed=0)
        net = distribute(model, world_from_environment("cpu")._replace(rank=rank, size=world, device=device))
        images, labels = scans()
        sampler = CropSampler(images, labels, 32, config.augment, seed=5)
        x, y = sampler.sample(BATCH * (1 if world > 1 else 2), rank=rank, world=world)
        logits = net(x)
        loss = masked_loss(logits, y, (3.0, 1.0), unlabelled_weight=0.2) if name == "masked" else pu_loss(logits, y, 0.1)
        loss.backward()
        out[name] = {
            **{f"grad.{k}": p.grad.detach().clone() for k, p in model.named_parameters()},
            **{f"buffer.{k}": b.detach().clone() for k, b in model.named_buffers()},
        }
    return out


if __name__ == "__main__":
    place = world_from_environment("cpu")
    dist.init_process_group("gloo")
    torch.set_num_threads(1)
    try:
        torch.save(step(place.rank, place.size, place.device), Path(sys.argv[1]) / f"rank{place.rank}.pt")
    finally:
        dist.destroy_process_group()
