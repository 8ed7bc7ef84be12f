"""Batched augmentation of scans and label masks together, in torch: crop, flip, rotate, rescale, elastic deform.

One affine grid a sample (crop centre, any rotation, a flip, a scale) plus a Simard-style
elastic displacement field (uniform noise, Gaussian-smoothed, scaled), sampled with
`grid_sample`: bilinear for the scan, nearest for the mask. Pixels from outside the source
(rotated corners) become 255 in the mask, so they never count. Elastic alpha and sigma are in
pixels of the output crop.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch convention)

from keepoff_dagster.formats.masks import UNKNOWN
from keepoff_dagster.segmentation.config import AugmentConfig


def _gaussian_blur(field: torch.Tensor, sigma: float) -> torch.Tensor:
    radius = max(1, math.ceil(3 * sigma))
    x = torch.arange(-radius, radius + 1, dtype=field.dtype)
    kernel = torch.exp(-(x**2) / (2 * sigma**2))
    kernel = kernel / kernel.sum()
    channels = field.shape[1]
    field = F.conv2d(
        F.pad(field, (radius, radius, 0, 0), mode="replicate"),
        kernel.view(1, 1, 1, -1).repeat(channels, 1, 1, 1),
        groups=channels,
    )
    return F.conv2d(
        F.pad(field, (0, 0, radius, radius), mode="replicate"),
        kernel.view(1, 1, -1, 1).repeat(channels, 1, 1, 1),
        groups=channels,
    )


def warp(
    images: torch.Tensor,
    masks: torch.Tensor,
    centres: torch.Tensor,
    angles: torch.Tensor,
    flips: torch.Tensor,
    scales: torch.Tensor,
    crop: int,
    elastic: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample [B, 1, crop, crop] views of `images` [B, 1, W, W] float and `masks` [B, 1, W, W] uint8.

    centres [B, 2]: row, column of the source pixel that lands on output pixel (crop // 2, crop // 2);
    angles [B] radians, flips [B] +-1, scales [B] (>1 zooms out), elastic [B, crop, crop, 2]
    displacement in output pixels or None.
    """
    width = images.shape[-1]
    half = scales * crop / width
    cos, sin = torch.cos(angles) * half, torch.sin(angles) * half
    theta = torch.zeros(len(images), 2, 3, dtype=images.dtype)
    theta[:, 0, 0], theta[:, 0, 1] = cos * flips, -sin
    theta[:, 1, 0], theta[:, 1, 1] = sin * flips, cos
    # The centre pixel lands on output pixel (crop // 2, crop // 2), not on a corner between four,
    # so that a one-pixel label at the centre survives any rotation under nearest sampling.
    u0 = (crop // 2 + 0.5) / crop * 2 - 1
    theta[:, 0, 2] = (centres[:, 1] + 0.5) / width * 2 - 1 - (theta[:, 0, 0] + theta[:, 0, 1]) * u0
    theta[:, 1, 2] = (centres[:, 0] + 0.5) / width * 2 - 1 - (theta[:, 1, 0] + theta[:, 1, 1]) * u0
    grid = F.affine_grid(theta, [len(images), 1, crop, crop], align_corners=False)
    if elastic is not None:
        grid = grid + elastic * (2 * scales / width).view(-1, 1, 1, 1)
    x = F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    shifted = masks.to(images.dtype) + 1  # 0 outside the source after sampling
    y = F.grid_sample(shifted, grid, mode="nearest", padding_mode="zeros", align_corners=False)
    y = torch.where(y == 0, torch.full_like(y, UNKNOWN + 1), y) - 1
    return x, y.to(torch.uint8)


def elastic_field(
    count: int, crop: int, config: AugmentConfig, generator: torch.Generator, keep: slice = slice(None)
) -> torch.Tensor | None:
    """Simard displacement fields [count, crop, crop, 2] in pixels: uniform(-1, 1), Gaussian-smoothed, normalised, times alpha
    (only the `keep` rows of the `count` drawn are smoothed and returned: a rank's share of a global batch)."""
    if config.elastic_alpha_px <= 0:
        return None
    noise = (torch.rand(count, 2, crop, crop, generator=generator) * 2 - 1)[keep]
    field = _gaussian_blur(noise, config.elastic_sigma_px)
    field = field / field.abs().amax(dim=(1, 2, 3), keepdim=True).clamp_min(1e-6)
    return (field * config.elastic_alpha_px).permute(0, 2, 3, 1)


class CropSampler:
    """Random training views of a set of scans: crops mostly centred on labelled pixels, augmented in one batch.

    A share `labelled_centre_share` of the centres is drawn from labelled pixels, equally from
    each (group, class) pool: route and not-route labels of each group of scans (e.g. range
    mode), so that neither the rarer class nor a group's look becomes what the model learns
    a class by (in the demo the short-range drive is mostly on gravel, the long-range one
    mostly on grass). The rest are anywhere.
    """

    def __init__(
        self,
        images: torch.Tensor,
        masks: torch.Tensor,
        crop: int,
        config: AugmentConfig,
        seed: int,
        groups: list[str] | None = None,
    ) -> None:
        self.images, self.masks, self.crop, self.config = images, masks, crop, config
        self.generator = torch.Generator().manual_seed(seed)
        self.width = images.shape[-1]
        groups = groups if groups is not None else [""] * len(images)
        flat = masks.reshape(len(masks), -1)
        self.pools = []  # flat indices scan * W * W + pixel
        for group in sorted(set(groups)):
            scans = torch.tensor([k for k, g in enumerate(groups) if g == group])
            for value in (1, 0):
                found = torch.nonzero(flat[scans] == value)
                if len(found):
                    self.pools.append(scans[found[:, 0]] * flat.shape[1] + found[:, 1])

    def sample(self, batch: int, whole: bool = False, rank: int = 0, world: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """A batch of augmented views: crops (default), or whole scans rotated and flipped about their centre.

        In a world of `world` ranks, each with the same seed, every rank draws the same global batch of
        `batch * world` views and warps only its own `batch` of them: together the ranks train on
        exactly the batch one process would draw with `batch * world`.
        """
        g, cfg, width = self.generator, self.config, self.width
        keep = slice(rank * batch, (rank + 1) * batch)
        batch = batch * world
        index = torch.randint(len(self.images), (batch,), generator=g)
        crop = width if whole else self.crop
        if whole:
            centres = torch.full((batch, 2), float(width // 2))  # lands on output pixel W // 2: no shift
            scales = torch.ones(batch)
        else:
            centres = torch.rand(batch, 2, generator=g) * width
            labelled = torch.rand(batch, generator=g) < cfg.labelled_centre_share
            which = torch.randint(max(len(self.pools), 1), (batch,), generator=g)
            for number, pool in enumerate(self.pools):
                rows = torch.nonzero(labelled & (which == number)).flatten()
                if len(rows):
                    picked = pool[torch.randint(len(pool), (len(rows),), generator=g)]
                    index[rows] = picked // (width * width)
                    pixel = picked % (width * width)
                    centres[rows] = torch.stack([pixel // width, pixel % width], dim=1).to(centres.dtype)
            low, high = cfg.scale_range
            scales = torch.exp(torch.empty(batch).uniform_(math.log(low), math.log(high), generator=g))
        angles = torch.rand(batch, generator=g) * 2 * math.pi if cfg.rotate else torch.zeros(batch)
        flips = torch.where(torch.rand(batch, generator=g) < 0.5, -1.0, 1.0) if cfg.flip else torch.ones(batch)
        elastic = None if whole else elastic_field(batch, crop, cfg, g, keep)
        index, centres, angles, flips, scales = (t[keep] for t in (index, centres, angles, flips, scales))
        return warp(self.images[index], self.masks[index], centres, angles, flips, scales, crop, elastic)
