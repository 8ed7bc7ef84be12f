"""The single-threshold baseline: how far brightness alone goes in finding routes.

A scan is range-normalised (each range bin's median over azimuths subtracted, in dB levels),
converted to Cartesian and box-smoothed; one threshold for all scans, chosen with the ground
truth in hand (either polarity), gives the best route IoU brightness can reach.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from keepoff_dagster.formats.cartesian import pixel_ranges, polar_to_cartesian
from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE, UNKNOWN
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


@functools.cache
def _rings(width: int) -> tuple[np.ndarray, int]:
    """Each pixel's one-pixel range ring [W, W] (int64, read-only), the rings the baselines normalise by, and how many
    there are."""
    ring = pixel_ranges(width).astype(np.int64)
    ring.flags.writeable = False
    return ring, int(ring.max()) + 1


def ring_medians(image: np.ndarray) -> np.ndarray:
    """The median level of each one-pixel range ring of a uint8 Cartesian scan [W, W], ring 0 outwards (float64; the
    mean of the middle two where a ring has an even count, as numpy's median). From each ring's histogram of the 256
    levels: a count a pixel and a pass over 256 levels a ring, where scipy's `ndimage.median` sorts every ring (about
    25 times as long at 512 pixels)."""
    if image.dtype != np.uint8:
        raise TypeError(f"ring medians are of uint8 scans, not {image.dtype}")
    ring, rings = _rings(image.shape[0])
    counts = np.bincount((ring * 256 + image).ravel(), minlength=rings * 256).reshape(rings, 256).cumsum(axis=1)
    total = counts[:, -1:]
    lower = (counts > (total - 1) // 2).argmax(axis=1)
    upper = (counts > total // 2).argmax(axis=1)
    return (lower + upper) / 2


def smoothed_ring_normalised(image: np.ndarray, box: int = 5) -> np.ndarray:
    """The same baseline from a stored (uint8) Cartesian scan alone: each one-pixel range ring's median subtracted,
    then box-smoothed."""
    values = image.astype(np.float32)
    return cv2.blur(values - ring_medians(image).astype(np.float32)[_rings(image.shape[0])[0]], (box, box))


@dataclass(frozen=True)
class BrightnessCut:
    """A threshold on the smoothed, ring-normalised scan: route where the value is above it (`polarity` 1) or below
    it (-1)."""

    threshold: float
    polarity: float

    def route(self, smoothed: np.ndarray) -> np.ndarray:
        """0/1 route masks of smoothed scans."""
        above = smoothed > self.threshold
        return np.where(above if self.polarity > 0 else ~above, ROUTE, NOT_ROUTE).astype(np.uint8)


class LabelFreeCuts:
    """The brightness cuts a user can set without hand labels, from training scans added a batch at a time (constant
    memory but for the audio-labelled pixels' values), per range mode:

    - `share`: the cut that calls `share` of the training scans' disc route (the share every model's stored cut
      calls), on the side where the audio's route pixels are brighter on average;
    - `audio`: the cut, either polarity, that best separates the audio's route and not-route pixels by balanced
      accuracy (the mean of the two recalls; IoU on sparse labels would reward calling everything route).
    """

    EDGES = np.linspace(-256.0, 256.0, (1 << 16) + 1)  # smoothed differences of uint8 powers lie within

    def __init__(self, share: float) -> None:
        self.share = share
        self.disc: dict[str, np.ndarray] = {}
        self.route: dict[str, list[np.ndarray]] = {}
        self.other: dict[str, list[np.ndarray]] = {}

    def add(self, smoothed: np.ndarray, labels: np.ndarray, range_modes: np.ndarray) -> None:
        """Smoothed training scans [n, W, W], their audio labels and range modes."""
        disc = pixel_ranges(smoothed.shape[-1]) < smoothed.shape[-1] / 2
        modes = np.asarray(range_modes)
        for mode in set(modes.tolist()):
            values, audio = smoothed[modes == mode], labels[modes == mode]
            self.disc[mode] = self.disc.get(mode, 0) + np.histogram(values[:, disc], self.EDGES)[0]
            self.route.setdefault(mode, []).append(values[audio == ROUTE])
            self.other.setdefault(mode, []).append(values[audio == NOT_ROUTE])

    def cuts(self) -> dict[str, dict[str, BrightnessCut]]:
        """{"share": {mode: cut}, "audio": {mode: cut}}."""
        out: dict[str, dict[str, BrightnessCut]] = {"share": {}, "audio": {}}
        for mode in sorted(self.disc):
            route, other = np.concatenate(self.route[mode]), np.concatenate(self.other[mode])
            if not len(route) or not len(other):
                raise ValueError(f"the {mode}-range training scans' audio labels need route and not-route pixels")
            out["share"][mode] = self._share_cut(self.disc[mode], route.mean() >= other.mean())
            out["audio"][mode] = balanced_accuracy_cut(route, other)
        return out

    def _share_cut(self, counts: np.ndarray, brighter: bool) -> BrightnessCut:
        cumulative = np.cumsum(counts[::-1] if brighter else counts) / counts.sum()
        k = int(np.searchsorted(cumulative, self.share))  # the first bin that reaches the share, from the route side
        edge = self.EDGES[len(counts) - k - 1] if brighter else self.EDGES[k + 1]
        return BrightnessCut(float(edge), 1.0 if brighter else -1.0)


def balanced_accuracy_cut(route: np.ndarray, other: np.ndarray, bins: int = 1024) -> BrightnessCut:
    """The cut, either polarity, with the best balanced accuracy between route values and not-route values."""
    edges = np.unique(np.quantile(np.concatenate([route, other]), np.linspace(0, 1, bins + 1)))
    below_route = np.searchsorted(np.sort(route), edges, side="right") / len(route)  # share at or below each edge
    below_other = np.searchsorted(np.sort(other), edges, side="right") / len(other)
    above = ((1 - below_route) + below_other) / 2  # balanced accuracy of "route above the edge"; below: 1 - above
    k = int(np.argmax(np.abs(above - 0.5)))
    return BrightnessCut(float(edges[k]), 1.0 if above[k] >= 0.5 else -1.0)
