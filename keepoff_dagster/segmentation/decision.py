"""Where a route model's probability is cut into route and not route: a cut a range mode, stored with the model.

A model learnt from sparse positive labels ranks pixels better than its p = 0.5 places the boundary: that point
swings between seeds and parks (issue 25's study). So each trained model carries, per range mode, the probability
above which its training scans' `route_share` of the radar's disc lies (`share_cuts`): chosen from the model's own
ranking and the parks' path share, no hand label. Everything that decides (the evaluation, `keepoff segment`, the
route map) reads that cut; a model saved without one is cut at p = 0.5.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from keepoff_dagster.formats.cartesian import pixel_ranges

UNCUT = 0.5  # the decision of a model that carries no cut for a range mode
EPS = 1e-6


class ShareCuts:
    """Per range mode, the probability above which `share` of the pixels within the radar's disc lie, over the
    scans added (the training scans), kept inside (0, 1) so that some pixel is route and some is not.

    Counted in a histogram of `BINS` equal bins, read with linear interpolation within the bin: constant memory, so
    a preset's thousands of training scans are predicted and counted a batch at a time (np.quantile needs them all).
    """

    BINS = 1 << 16

    def __init__(self, share: float) -> None:
        self.share = share
        self.counts: dict[str, np.ndarray] = {}

    def add(self, probability: np.ndarray, range_modes: Sequence[str]) -> None:
        width = probability.shape[-1]
        disc = pixel_ranges(width) < width / 2
        modes = np.asarray(range_modes)
        for mode in set(modes.tolist()):
            values = probability[modes == mode][:, disc]
            counts = np.bincount(np.clip((values * self.BINS).astype(np.int64), 0, self.BINS - 1).ravel(), minlength=self.BINS)
            self.counts[mode] = self.counts.get(mode, 0) + counts

    def cuts(self) -> dict[str, float]:
        out = {}
        for mode, counts in sorted(self.counts.items()):
            above = np.cumsum(counts[::-1])[::-1]  # above[k]: pixels in bin k or higher
            wanted = self.share * above[0]
            k = int(np.flatnonzero(above >= wanted)[-1])  # the bin the cut falls in
            inside = (above[k] - wanted) / max(counts[k], 1)  # the share of bin k below the cut
            out[str(mode)] = float(np.clip((k + inside) / self.BINS, EPS, 1 - EPS))  # plain str: weights_only loads
        return out


def share_cuts(probability: np.ndarray, range_modes: Sequence[str], share: float) -> dict[str, float]:
    """`ShareCuts` over one array of scans [n, W, W]."""
    counter = ShareCuts(share)
    counter.add(probability, range_modes)
    return counter.cuts()


def mode_cut(route_cuts: dict[str, float] | None, range_mode: str) -> float:
    """A range mode's cut from a model's stored `route_cuts` (`UNCUT` where it stores none)."""
    return float((route_cuts or {}).get(range_mode, UNCUT))


def scan_cuts(model_config: dict, range_modes: Sequence[str]) -> np.ndarray:
    """The cut of each scan [n] by its range mode, from a model artifact's config (`mode_cut`)."""
    return np.array([mode_cut(model_config.get("route_cuts"), mode) for mode in range_modes], np.float32)


def decide(probability: np.ndarray, cuts: np.ndarray | float) -> np.ndarray:
    """0/1 route masks [n, W, W] (uint8): probability [n, W, W] at or above each scan's cut [n] (or one cut)."""
    at = np.asarray(cuts, np.float32).reshape(-1, *([1] * (probability.ndim - 1))) if np.ndim(cuts) else cuts
    return (probability >= at).astype(np.uint8)


def recentred(probability: np.ndarray, cut: float, eps: float = EPS) -> np.ndarray:
    """The probability shifted in log-odds so that `cut` falls at 0.5, order kept: fused as log-odds over many scans
    (the route map), each scan then votes by its own decision."""
    p = np.clip(probability, eps, 1 - eps)
    c = float(np.clip(cut, eps, 1 - eps))
    logit = np.log(p / (1 - p)) - np.log(c / (1 - c))
    return (1 / (1 + np.exp(-logit))).astype(np.float32)
