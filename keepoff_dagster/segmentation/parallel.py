"""Data-parallel training that equals one process on the global batch: the world from the environment, batch norm
over the global batch, losses normalised by global counts, and the model placed before DistributedDataParallel wraps it.

With these, a step of N ranks on their shares of a global batch is the step one process takes on that batch
(to float rounding), and every rank ends each step holding the same weights and statistics.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import torch
import torch.distributed as dist
import torch.distributed.nn.functional as dist_nn
from torch import nn


class World(NamedTuple):
    """This process's place in a torchrun world: rank, local rank (its GPU on the node), size and device."""

    rank: int
    local_rank: int
    size: int
    device: torch.device


def world_from_environment(device: str = "cpu") -> World:
    """RANK, LOCAL_RANK and WORLD_SIZE as torchrun sets them (a single process without them); on CUDA, this rank's
    GPU is made the current device (`set_device(local_rank)`), so NCCL and every `.cuda()` land on it."""
    rank, local, size = (int(os.environ.get(name, "0")) for name in ("RANK", "LOCAL_RANK", "WORLD_SIZE"))
    size = max(size, 1)
    if device == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("device 'cuda' asked for, but torch sees no CUDA device")
        torch.cuda.set_device(local)
        return World(rank, local, size, torch.device("cuda", local))
    if device != "cpu":
        raise ValueError(f"device must be 'cpu' or 'cuda', not {device!r}")
    return World(rank, local, size, torch.device("cpu"))


def distributed() -> bool:
    """Whether this process is one rank of a world of more than one."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


class GlobalBatchNorm2d(nn.BatchNorm2d):
    """Batch norm over the whole global batch of a gloo world: torch's SyncBatchNorm takes GPU tensors only.

    The per-channel sums are summed over ranks with a differentiable all-reduce, so the gradients
    are those of one batch norm over the global batch; outside a world it is BatchNorm2d.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and distributed()):
            return super().forward(x)
        channels = x.shape[1]
        count = torch.full((1,), x.numel() / channels, dtype=x.dtype, device=x.device)
        stats = dist_nn.all_reduce(torch.cat([x.sum((0, 2, 3)), (x * x).sum((0, 2, 3)), count]))
        n = stats[-1]
        mean = stats[:channels] / n
        var = (stats[channels : 2 * channels] / n - mean * mean).clamp_min(0.0)
        with torch.no_grad():
            self.num_batches_tracked.add_(1)
            self.running_mean.lerp_(mean.detach(), self.momentum)
            self.running_var.lerp_(var.detach() * n / (n - 1), self.momentum)
        scale = self.weight * torch.rsqrt(var + self.eps)
        return x * scale[None, :, None, None] + (self.bias - mean * scale)[None, :, None, None]


def _global_batch_norm(module: nn.Module, device: torch.device) -> nn.Module:
    """The module with every BatchNorm2d normalising over the global batch: SyncBatchNorm on CUDA, ours on the CPU."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    for name, child in module.named_children():
        if type(child) is nn.BatchNorm2d:
            replaced = GlobalBatchNorm2d(child.num_features, child.eps, child.momentum, child.affine, child.track_running_stats)
            replaced.load_state_dict(child.state_dict())
            setattr(module, name, replaced.to(device))
        else:
            _global_batch_norm(child, device)
    return module


def memory_format(device: torch.device | str) -> torch.memory_format:
    """How training lays out the U-Net's weights and batches on `device`: channels-last on the CPU, where oneDNN's
    convolutions take it (demo-size steps 1.2 to 3 times as fast on 2 threads, 1.5 to 2 on one: bench/training.py),
    the default elsewhere."""
    return torch.channels_last if torch.device(device).type == "cpu" else torch.contiguous_format


def distribute(model: nn.Module, world: World) -> nn.Module:
    """The model on the world's device in its training layout (`memory_format`), then (a world of more than one) with
    global batch norm, wrapped in DistributedDataParallel (`device_ids` on CUDA), which broadcasts rank 0's weights so
    every rank starts alike."""
    model.to(world.device, memory_format=memory_format(world.device))
    if world.size == 1:
        return model
    from torch.nn.parallel import DistributedDataParallel

    model = _global_batch_norm(model, world.device)
    return DistributedDataParallel(model, device_ids=[world.local_rank] if world.device.type == "cuda" else None)


def global_total(value: torch.Tensor) -> float:
    """The sum of `value` over every rank's share of the batch (its own sum outside a world)."""
    total = value.detach().sum().to(torch.float64)
    if distributed():
        dist.all_reduce(total)
    return float(total)


def global_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The mean of `values[mask]`, as this rank's term of the global batch's mean: its sum over the global count,
    times the world size, so that the mean over ranks that DistributedDataParallel takes of the gradients is the
    gradient of the global mean (each rank's own mean would weigh a rank with fewer such pixels as much)."""
    if not distributed():
        return values[mask].mean()
    return values[mask].sum() * dist.get_world_size() / max(global_total(mask), 1.0)


def global_weighted_mean(values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Sum of values times weights over the global sum of the weights, as `global_mean` shares it between ranks."""
    world = dist.get_world_size() if distributed() else 1
    total = global_total(weights) if world > 1 else weights.sum()
    return (values * weights).sum() * world / total


def mean_over_ranks(value: torch.Tensor) -> float:
    """The mean of a scalar over the ranks: the global value of a `global_mean` term (itself outside a world)."""
    value = value.detach().to(torch.float64).reshape(1).clone()
    if distributed():
        dist.all_reduce(value)
        value /= dist.get_world_size()
    return float(value)
