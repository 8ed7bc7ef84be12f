"""Route masks of Oxford-format scans with a trained model (the `keepoff segment` command's library side)."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from keepoff_dagster.formats.cartesian import scan_to_cartesian, within_range
from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE, UNKNOWN
from keepoff_dagster.formats.radar import RadarScan
from keepoff_dagster.segmentation.data import normalise
from keepoff_dagster.segmentation.decision import UNCUT
from keepoff_dagster.segmentation.runtime import CompiledUNet
from keepoff_dagster.segmentation.training import predict
from keepoff_dagster.segmentation.unet import UNet


def segment(
    model: UNet | CompiledUNet,
    train_width: int,
    scan: RadarScan,
    range_resolution: float,
    cart_width: int,
    cart_resolution: float,
    views: int = 1,
    cut: float = UNCUT,
) -> tuple[np.ndarray, np.ndarray]:
    """(mask, Cartesian image) of one scan at the requested geometry.

    The scan is converted at the requested geometry (cart_width x cart_resolution), then
    area-averaged down to the model's training width, as the training scans were from their
    stored Cartesian form (sampling the polar scan at the coarser width directly keeps more
    speckle, and a model trained on averaged pixels mistakes it: demo short-range test IoU 0.04
    instead of 0.27 with the model it was measured on). The probability is scaled back up (bilinear) before the decision
    (p >= `cut`, the model's stored cut for the scan's range mode), as in the evaluation, averaged over `views`
    rotations of the scan (the model artifact's `views`); beyond range is 255.
    """
    full = np.clip(np.round(scan_to_cartesian(scan, range_resolution, cart_width, cart_resolution)), 0, 255).astype(np.uint8)
    route = route_probability(model, train_width, full[None], views=views)[0] >= cut  # scaled up, then cut
    mask = np.where(route, ROUTE, NOT_ROUTE).astype(np.uint8)
    max_range = scan.num_bins * range_resolution
    mask[~within_range(cart_width, cart_resolution, max_range)] = UNKNOWN
    return mask, full


def route_probability(
    model: UNet | CompiledUNet,
    train_width: int,
    images: np.ndarray,
    device: torch.device | str = "cpu",
    batch_size: int = 8,
    views: int = 1,
) -> np.ndarray:
    """Route probability [n, W, W] float32 of uint8 Cartesian scans [n, W, W], as the evaluation computes it: the
    scans area-averaged to the training width, predicted on `device` (averaged over `views` rotations), the
    probability scaled back up bilinearly."""
    width = images.shape[-1]
    if width == train_width:
        return predict(model, normalise(images), batch_size=batch_size, device=device, views=views)
    size = (train_width, train_width)
    reduced = normalise(np.stack([cv2.resize(image, size, interpolation=cv2.INTER_AREA) for image in images]))
    probability = predict(model, reduced, batch_size=batch_size, device=device, views=views)
    return np.stack([cv2.resize(p, (width, width), interpolation=cv2.INTER_LINEAR) for p in probability])
