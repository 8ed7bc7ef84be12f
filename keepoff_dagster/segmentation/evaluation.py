"""The evaluation of route segmenters on hand-labelled test scans, beside the paper's figures and two floors."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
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


def upsampled_predictions(probability: np.ndarray, width: int, threshold: float = 0.5) -> np.ndarray:
    """Route masks [n, width, width] from probabilities at the training width, scaled up bilinearly before the decision."""
    if probability.shape[-1] == width:
        return (probability >= threshold).astype(np.uint8)
    size = (width, width)
    return np.stack([cv2.resize(p, size, interpolation=cv2.INTER_LINEAR) >= threshold for p in probability]).astype(np.uint8)


@dataclass(frozen=True)
class Goals:
    """What the registered model must reach on the test scans, at each range mode (issue 17's goals)."""

    iou: dict[str, float] = field(default_factory=lambda: {"short": 0.40, "long": 0.15})
    over_threshold: dict[str, float] = field(default_factory=lambda: {"short": 0.15, "long": 0.10})
    share_of_reference: float = 0.85
    undriven_recall: float = 0.5


def goal_table(table: pd.DataFrame, method: str, reference: str, threshold: str, goals: Goals) -> pd.DataFrame:
    """One row a goal: the method's figure, the bound it must reach and whether it does."""
    by_method = table.set_index("method")
    rows = []
    for mode in goals.iou:
        column = f"route_iou_{mode}"
        if column not in by_method:
            continue
        figure = float(by_method.loc[method, column])
        bounds = {
            f"route IoU, {mode} range": goals.iou[mode],
            f"route IoU, {mode} range, over the best single threshold": by_method.loc[threshold, column]
            + goals.over_threshold[mode],
            f"route IoU, {mode} range, share of full supervision": goals.share_of_reference * by_method.loc[reference, column],
        }
        rows += [{"goal": name, "figure": figure, "bound": float(bound)} for name, bound in bounds.items()]
    recall = by_method.loc[method].get("undriven_route_recall", float("nan"))
    if pd.notna(recall):
        rows.append({"goal": "never-driven path recall", "figure": float(recall), "bound": goals.undriven_recall})
    out = pd.DataFrame(rows, columns=["goal", "figure", "bound"])
    out["passed"] = out["figure"] >= out["bound"]
    return out
