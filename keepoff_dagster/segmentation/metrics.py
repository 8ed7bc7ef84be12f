"""Route segmentation scores over the known pixels of true masks (255 is never judged)."""

from __future__ import annotations

import numpy as np

from keepoff_dagster.formats.cartesian import pixel_ranges
from keepoff_dagster.formats.masks import ROUTE, UNKNOWN

# Bands of distance from the radar (metres) each range mode's route figures are also given in: near the radar,
# where the wheel tracks are, and beyond them (issue 24). The short-range scan reaches 51 m at its edges.
RANGE_BANDS_M: dict[str, tuple[tuple[float, float], ...]] = {
    "short": ((0.0, 15.0), (15.0, 30.0), (30.0, 50.0)),
    "long": ((0.0, 50.0), (50.0, 100.0), (100.0, 200.0)),
}


def band_name(band: tuple[float, float]) -> str:
    """`15-30 m`: a band as a table shows it."""
    return f"{band[0]:g}-{band[1]:g} m"


def band_key(band: tuple[float, float]) -> str:
    """`15_30m`: a band in a metric's name."""
    return f"{band[0]:g}_{band[1]:g}m"


def _count(mask: np.ndarray) -> int:
    """The set pixels of a bool mask, as a Python int (JSON and tables take it as it is): count_nonzero is a tenth of
    a bool sum's time."""
    return int(np.count_nonzero(mask))


def confusion(predicted: np.ndarray, truth: np.ndarray, region: np.ndarray | None = None) -> dict[str, int]:
    """Pixel counts of the route class over known pixels (and `region`, when given), of masks of any shape.

    tp, fp, fn, tn, and the known pixels a prediction leaves unknown (255): `unknown_route` (a
    route missed) and `unknown_not_route`. An unknown prediction is never right.
    """
    known = truth != UNKNOWN
    if region is not None:
        known &= region
    p, t, abstain = predicted == ROUTE, truth == ROUTE, predicted == UNKNOWN
    for mask in (p, t, abstain):
        mask &= known
    # Counted (`_count`), not summed, and each count of a combination derived from the counts of its parts: a route
    # prediction never abstains, so p and abstain are disjoint within the known pixels.
    tp, missed_unknown = _count(p & t), _count(abstain & t)
    routes, predicted_routes, abstained = _count(t), _count(p), _count(abstain)
    return {
        "tp": tp,
        "fp": predicted_routes - tp,
        "fn": routes - tp - missed_unknown,
        "tn": _count(known) - predicted_routes - routes - abstained + tp + missed_unknown,
        "unknown_route": missed_unknown,
        "unknown_not_route": abstained - missed_unknown,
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


def evaluate(
    predicted: np.ndarray, truth: np.ndarray, undriven: np.ndarray | None = None, region: np.ndarray | None = None
) -> dict[str, float]:
    """Scores of [n, W, W] predictions, pooled over scans; with `undriven`, also never-driven-path IoU, recall, precision.

    Those leave out the pixels of driven paths, so every true route pixel left is one the audio
    never labelled, and pool over the scans that see a never-driven path (NaN when none does).
    With `region` ([W, W] bool), only its pixels are judged (a band of range, say).
    """
    out = scores(confusion(predicted, truth, region))  # counts pool over the whole stack at once
    if undriven is not None:
        seen = undriven.reshape(len(undriven), -1).any(axis=1)
        judged = ~((truth[seen] == ROUTE) & (undriven[seen] == 0))
        found = scores(confusion(predicted[seen], truth[seen], judged if region is None else judged & region))
        out["undriven_route_iou"], out["undriven_route_recall"] = found["route_iou"], found["recall"]
        out["undriven_route_precision"] = found["precision"]
    out["scans"] = len(predicted)
    return out


def band_regions(width: int, resolution: float, bands: tuple[tuple[float, float], ...]) -> dict[str, np.ndarray]:
    """Each band [low, high) of distance from the radar at the centre of [W, W] masks of `resolution` m a pixel, as a
    bool [W, W] region, by `band_name`."""
    distance = pixel_ranges(width, resolution)
    return {band_name(band): (distance >= band[0]) & (distance < band[1]) for band in bands}


def evaluate_bands(
    predicted: np.ndarray,
    truth: np.ndarray,
    resolution: float,
    bands: tuple[tuple[float, float], ...],
    undriven: np.ndarray | None = None,
) -> list[dict[str, float]]:
    """`evaluate` in each band [low, high) of distance from the radar, at the centre of [n, W, W] masks of
    `resolution` metres a pixel; a row a band, with its true route pixels (`route_pixels`)."""
    regions = band_regions(predicted.shape[-1], resolution, bands)
    return [
        {"band": name, **evaluate(predicted, truth, undriven, region), "route_pixels": int(((truth == ROUTE) & region).sum())}
        for name, region in regions.items()
    ]
