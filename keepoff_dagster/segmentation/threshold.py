"""The single-threshold baseline: how far brightness alone goes in finding routes.

A scan is range-normalised (each range bin's median over azimuths subtracted, in dB levels),
converted to Cartesian and box-smoothed; one threshold for all scans, chosen with the ground
truth in hand (either polarity), gives the best route IoU brightness can reach.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from keepoff_dagster.formats.cartesian import pixel_ranges, polar_to_cartesian
from keepoff_dagster.formats.masks import ROUTE, UNKNOWN
from keepoff_dagster.formats.radar import RadarScan


def smoothed_normalised_cartesian(
    scan: RadarScan, range_resolution: float, width: int, cart_resolution: float, box: int = 5
) -> np.ndarray:
    """Range-normalised, `box` x `box` box-smoothed Cartesian image of a scan (float32)."""
    power = scan.power.astype(np.float32)
    normalised = power - np.median(power, axis=0, keepdims=True)
    cart = polar_to_cartesian(normalised, scan.azimuths_rad, range_resolution, width, cart_resolution)
    return cv2.blur(cart, (box, box))


def best_threshold_iou(images: list[np.ndarray], masks: list[np.ndarray], bins: int = 1024) -> dict[str, float]:
    """Best route IoU of one threshold over all images (pixels with mask 255 ignored), either polarity."""
    values = np.concatenate([img[m != UNKNOWN] for img, m in zip(images, masks, strict=True)])
    route = np.concatenate([m[m != UNKNOWN] == ROUTE for m in masks])
    edges = np.quantile(values, np.linspace(0, 1, bins + 1))
    edges = np.unique(edges)
    which = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, len(edges) - 2)
    route_hist = np.bincount(which[route], minlength=len(edges) - 1)
    other_hist = np.bincount(which[~route], minlength=len(edges) - 1)
    total_route = route.sum()
    best = {"iou": 0.0, "threshold": float("nan"), "polarity": 0.0}
    for polarity, (r, o) in (("below", (route_hist, other_hist)), ("above", (route_hist[::-1], other_hist[::-1]))):
        tp, fp = np.cumsum(r), np.cumsum(o)
        iou = tp / np.maximum(tp + fp + (total_route - tp), 1)
        k = int(np.argmax(iou))
        if iou[k] > best["iou"]:
            threshold = edges[k + 1] if polarity == "below" else edges[len(edges) - 2 - k]
            best = {"iou": float(iou[k]), "threshold": float(threshold), "polarity": 1.0 if polarity == "above" else -1.0}
    best["route_share"] = float(route.mean())
    best["all_route_iou"] = float(route.mean())  # predicting route everywhere: IoU = route share
    return best


def smoothed_ring_normalised(image: np.ndarray, box: int = 5) -> np.ndarray:
    """The same baseline from a Cartesian scan alone: each one-pixel range ring's median subtracted, then box-smoothed."""
    ring = pixel_ranges(image.shape[0]).astype(np.int64)
    values = image.astype(np.float32)
    medians = ndimage.median(values, labels=ring, index=np.arange(ring.max() + 1))
    return cv2.blur(values - np.asarray(medians, np.float32)[ring], (box, box))
