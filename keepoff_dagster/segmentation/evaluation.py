"""The evaluation of route segmenters on hand-labelled test scans, beside the paper's figures and two floors."""

from __future__ import annotations

import numpy as np
import pandas as pd

from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE
from keepoff_dagster.segmentation.data import ScanSet
from keepoff_dagster.segmentation.metrics import evaluate
from keepoff_dagster.segmentation.threshold import best_threshold_iou, smoothed_ring_normalised

PAPER = {"pixel_accuracy": 0.988, "route_iou": 0.398}


def threshold_predictions(scans: ScanSet, box: int) -> tuple[np.ndarray, dict[str, float]]:
    """The best single threshold on the smoothed, ring-normalised scans (chosen with the truth in hand: a ceiling)."""
    smoothed = [smoothed_ring_normalised(image, box) for image in scans.images]
    best = best_threshold_iou(smoothed, list(scans.hand_labels))
    above = np.stack(smoothed) > best["threshold"]
    route = above if best["polarity"] > 0 else ~above
    return np.where(route, ROUTE, NOT_ROUTE).astype(np.uint8), best


def score_table(predictions: dict[str, np.ndarray], scans: ScanSet) -> pd.DataFrame:
    """One row a method: pooled scores over all test scans, and the route IoU per range mode."""
    rows = []
    for method, predicted in predictions.items():
        row = {"method": method, **evaluate(predicted, scans.hand_labels, scans.undriven)}
        for mode in sorted(set(scans.range_modes)):
            pick = scans.range_modes == mode
            row[f"route_iou_{mode}"] = evaluate(predicted[pick], scans.hand_labels[pick])["route_iou"]
        rows.append(row)
    rows.append({"method": "the paper (Williams et al. 2020, real data)", **PAPER})
    return pd.DataFrame(rows)
