"""Route segmentation scores over the known pixels of true masks (255 is never judged)."""

from __future__ import annotations

import numpy as np

from keepoff_dagster.formats.masks import ROUTE, UNKNOWN


def confusion(predicted: np.ndarray, truth: np.ndarray, region: np.ndarray | None = None) -> dict[str, int]:
    """Pixel counts of the route class over known pixels (and `region`, when given), of masks of any shape.

    tp, fp, fn, tn, and the known pixels a prediction leaves unknown (255): `unknown_route` (a
    route missed) and `unknown_not_route`. An unknown prediction is never right.
    """
    known = truth != UNKNOWN
    if region is not None:
        known &= region
    p, t = (predicted == ROUTE) & known, (truth == ROUTE) & known
    abstain = (predicted == UNKNOWN) & known
    return {
        "tp": int((p & t).sum()),
        "fp": int((p & ~t).sum()),
        "fn": int((~p & t & ~abstain).sum()),
        "tn": int((~p & ~t & known & ~abstain).sum()),
        "unknown_route": int((abstain & t).sum()),
        "unknown_not_route": int((abstain & ~t).sum()),
    }


def scores(counts: dict[str, int]) -> dict[str, float]:
    """Pixel accuracy, route IoU, precision and recall of pooled counts (NaN where a ratio has no pixels)."""
    tp, fp, fn, tn = counts["tp"], counts["fp"], counts["fn"], counts["tn"]
    missed = fn + counts.get("unknown_route", 0)
    total = tp + fp + missed + tn + counts.get("unknown_not_route", 0)

    def ratio(a: int, b: int) -> float:
        return a / b if b else float("nan")

    return {
        "pixel_accuracy": ratio(tp + tn, total),
        "route_iou": ratio(tp, tp + fp + missed),
        "precision": ratio(tp, tp + fp),
        "recall": ratio(tp, tp + missed),
    }


def evaluate(predicted: np.ndarray, truth: np.ndarray, undriven: np.ndarray | None = None) -> dict[str, float]:
    """Scores of [n, W, W] predictions, pooled over scans; with `undriven`, also never-driven-path IoU, recall, precision.

    Those leave out the pixels of driven paths, so every true route pixel left is one the audio
    never labelled, and pool over the scans that see a never-driven path (NaN when none does).
    """
    out = scores(confusion(predicted, truth))  # counts pool over the whole stack at once
    if undriven is not None:
        seen = undriven.reshape(len(undriven), -1).any(axis=1)
        region = ~((truth[seen] == ROUTE) & (undriven[seen] == 0))
        found = scores(confusion(predicted[seen], truth[seen], region))
        out["undriven_route_iou"], out["undriven_route_recall"] = found["route_iou"], found["recall"]
        out["undriven_route_precision"] = found["precision"]
    out["scans"] = len(predicted)
    return out
