"""Weak labels painted into a scan's Cartesian frame from the terrain-labelled wheel tracks.

Every confident clip of every wheel, before and after the scan, is drawn as a swath of the
wheel's width along the ground it heard (start, centre and end positions): 1 (route) where the
audio said gravel, 0 where it said grass or asphalt. Where the two disagree, or nothing was
heard, or beyond the radar's range, the mask stays 255 (unknown).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pandas as pd

from keepoff_dagster.formats.cartesian import metric_to_pixel, within_range
from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE, UNKNOWN
from keepoff_dagster.trajectory.frames import world_to_vehicle

ROUTE_TERRAINS = ("gravel",)
QUALITY_COUNTS = (
    "route_labelled",
    "route_correct",
    "non_route_labelled",
    "non_route_correct",
    "true_route",
    "true_route_labelled",
)
_SHIFT = 4  # cv2 fixed-point bits: swaths are placed to 1/16 pixel


@dataclass(frozen=True)
class LabelConfig:
    """How audio predictions become pixels."""

    min_confidence: float = 0.9
    wheel_width_m: float = 0.25
    # A heading error rotates every label about the radar: labels are painted out to the range at
    # which `heading_sigmas` of the scan pose's heading uncertainty would move them `max_misplacement_m`.
    max_misplacement_m: float = 1.5
    heading_sigmas: float = 2.0

    def label_range_m(self, sigma_yaw_rad: float, max_range_m: float) -> float:
        """How far from the radar labels can be trusted, given the heading uncertainty of the scan's pose."""
        spread = np.tan(min(self.heading_sigmas * sigma_yaw_rad, np.pi / 4))
        return float(min(max_range_m, self.max_misplacement_m / spread)) if spread > 0 else max_range_m


def paint_labels(
    track: pd.DataFrame,
    reference: tuple[float, float, float],
    cart_width: int,
    cart_resolution: float,
    max_range_m: float,
    config: LabelConfig = LabelConfig(),
) -> np.ndarray:
    """uint8 [W, W] mask in the frame of `reference` (the radar's world pose at the scan's first azimuth)."""
    confident = track[track["confidence"] >= config.min_confidence]
    thickness = max(1, round(config.wheel_width_m / cart_resolution))
    layers = []
    for is_route in (True, False):
        rows = confident[confident["terrain"].isin(ROUTE_TERRAINS) == is_route]
        points = []
        for suffix in ("_start", "", "_end"):
            forward, right = world_to_vehicle(rows[f"x{suffix}"].to_numpy(), rows[f"y{suffix}"].to_numpy(), reference)
            i, j = metric_to_pixel(forward, right, cart_width, cart_resolution)
            points.append(np.stack([j, i], axis=1))  # cv2 points are (column, row)
        swaths = np.round(np.stack(points, axis=1) * (1 << _SHIFT)).astype(np.int32)  # [clips, 3, 2]
        near = np.abs(swaths).max(axis=(1, 2)) < (4 * cart_width) << _SHIFT  # far-off clips cannot touch the image
        layer = np.zeros((cart_width, cart_width), np.uint8)
        if near.any():
            cv2.polylines(
                layer, list(swaths[near]), isClosed=False, color=1, thickness=thickness, lineType=cv2.LINE_8, shift=_SHIFT
            )
        layers.append(layer.astype(bool))
    route, other = layers
    mask = np.full((cart_width, cart_width), UNKNOWN, np.uint8)
    mask[route & ~other] = ROUTE
    mask[other & ~route] = NOT_ROUTE
    mask[~within_range(cart_width, cart_resolution, max_range_m)] = UNKNOWN
    return mask


def label_precision(labels: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """How right and how sparse the weak labels are, against a true mask (its 255 pixels are not judged).

    route_precision: labelled-1 pixels that are route; non_route_precision: labelled-0 pixels that
    are not; route_coverage: true route pixels that got any label.
    """
    known = truth != UNKNOWN
    route, other = (labels == ROUTE) & known, (labels == NOT_ROUTE) & known
    true_route = truth == ROUTE
    return {
        "route_labelled": int(route.sum()),
        "route_correct": int((route & true_route).sum()),
        "non_route_labelled": int(other.sum()),
        "non_route_correct": int((other & (truth == NOT_ROUTE)).sum()),
        "true_route": int(true_route.sum()),
        "true_route_labelled": int((true_route & (labels != UNKNOWN)).sum()),
    }


def summarise_precision(counts: pd.DataFrame) -> dict[str, float]:
    """Pooled precisions and coverage of per-scan label_precision counts."""
    total = counts.sum(numeric_only=True)

    def ratio(a: str, b: str) -> float:
        return float(total[a] / total[b]) if total[b] else float("nan")

    return {
        "route_precision": ratio("route_correct", "route_labelled"),
        "non_route_precision": ratio("non_route_correct", "non_route_labelled"),
        "route_coverage": ratio("true_route_labelled", "true_route"),
    }
