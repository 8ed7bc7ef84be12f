"""The evaluation of route segmenters on hand-labelled test scans, beside the paper's figures and two floors."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
import pandas as pd
import torch

from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE
from keepoff_dagster.segmentation.data import ScanSet
from keepoff_dagster.segmentation.decision import decide, scan_cuts, share_cuts
from keepoff_dagster.segmentation.goals import Gate, Goals
from keepoff_dagster.segmentation.inference import route_probability
from keepoff_dagster.segmentation.metrics import RANGE_BANDS_M, evaluate, evaluate_bands
from keepoff_dagster.segmentation.threshold import BrightnessCut, LabelFreeCuts, best_threshold_iou, smoothed_ring_normalised
from keepoff_dagster.segmentation.unet import from_artifact

PAPER = {"pixel_accuracy": 0.988, "route_iou": 0.398}


def smoothed_scans(images: np.ndarray, box: int) -> np.ndarray:
    """Each scan smoothed and ring-normalised [n, W, W] (float32): what the brightness baselines cut."""
    return np.stack([smoothed_ring_normalised(image, box) for image in images])


def threshold_predictions(scans: ScanSet, box: int, smoothed: np.ndarray | None = None) -> tuple[np.ndarray, dict[str, float]]:
    """The best single threshold on the smoothed, ring-normalised scans (chosen with the truth in hand: a ceiling)."""
    smoothed = smoothed_scans(scans.images, box) if smoothed is None else smoothed
    best = best_threshold_iou(list(smoothed), list(scans.hand_labels))
    return BrightnessCut(best["threshold"], best["polarity"]).route(smoothed), best


def label_free_threshold_predictions(
    training: Iterable[ScanSet], test: ScanSet, smoothed: np.ndarray, box: int, share: float
) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """The label-free thresholds (`threshold.LabelFreeCuts`: the stored route share, the audio labels' balanced
    accuracy) fitted per range mode on the `training` scans (a set at a time, smoothed with `box`) and applied to the
    test scans (`smoothed`: `smoothed_scans` of them): the route masks by name ("share", "audio") and each cut and
    polarity by name and range mode."""
    cuts = LabelFreeCuts(share)
    for scans in training:
        cuts.add(smoothed_scans(scans.images, box), scans.labels, scans.range_modes)
    fitted = cuts.cuts()
    masks = {name: np.full(test.images.shape, NOT_ROUTE, np.uint8) for name in fitted}
    figures = {}
    for name, by_mode in fitted.items():
        for mode in sorted(set(test.range_modes)):
            if mode not in by_mode:
                raise ValueError(f"no {mode}-range training scans to fit the {name} threshold on")
            pick = test.range_modes == mode
            masks[name][pick] = by_mode[mode].route(smoothed[pick])
            figures |= {f"{name}_threshold_{mode}": by_mode[mode].threshold, f"{name}_polarity_{mode}": by_mode[mode].polarity}
    return masks, figures


def score_table(predictions: dict[str, np.ndarray], scans: ScanSet) -> pd.DataFrame:
    """One row a method: pooled scores over all test scans, and per range mode the route IoU and the recall of the
    never-driven paths its scans see (NaN where none does)."""
    rows = []
    for method, predicted in predictions.items():
        row = {"method": method, **evaluate(predicted, scans.hand_labels, scans.undriven)}
        for mode in sorted(set(scans.range_modes)):
            pick = scans.range_modes == mode
            undriven = None if scans.undriven is None else scans.undriven[pick]
            found = evaluate(predicted[pick], scans.hand_labels[pick], undriven)
            row[f"route_iou_{mode}"] = found["route_iou"]
            if undriven is not None:
                row[f"undriven_route_recall_{mode}"] = found["undriven_route_recall"]
        rows.append(row)
    rows.append({"method": "the paper (Williams et al. 2020, real data)", **PAPER})
    return pd.DataFrame(rows)


BAND_COLUMNS = ["method", "range_mode", "band", "route_iou", "precision", "recall", "undriven_route_recall", "route_pixels"]


def band_table(predictions: dict[str, np.ndarray], scans: ScanSet) -> pd.DataFrame:
    """One row a method, range mode and band of distance from the radar (`metrics.RANGE_BANDS_M`, and `all` for the
    mode's scans pooled): route IoU, precision, recall, never-driven recall, and the band's true route pixels."""
    if scans.resolutions is None:
        raise ValueError("the test scans carry no resolution: no range bands")
    rows = []
    for mode in sorted(set(scans.range_modes)):
        pick = scans.range_modes == mode
        resolutions = set(scans.resolutions[pick].round(6))
        if len(resolutions) > 1:
            raise ValueError(f"{mode}-range test scans of several resolutions {sorted(resolutions)}: bands need one")
        truth, undriven = scans.hand_labels[pick], None if scans.undriven is None else scans.undriven[pick]
        for method, predicted in predictions.items():
            pooled = {"band": "all", **evaluate(predicted[pick], truth, undriven), "route_pixels": int((truth == ROUTE).sum())}
            bands = evaluate_bands(predicted[pick], truth, float(scans.resolutions[pick][0]), RANGE_BANDS_M[mode], undriven)
            rows += [{"method": method, "range_mode": mode, **row} for row in (*bands, pooled)]
    return pd.DataFrame(rows).reindex(columns=BAND_COLUMNS)  # never-driven recall NaN where no scan knows them


def model_probability(
    artifact: dict, images: np.ndarray, device: torch.device | str = "cpu", views: int | None = None
) -> np.ndarray:
    """Route probability [n, W, W] of stored uint8 Cartesian scans by a model artifact, as the product computes it: at
    its training width, averaged over its `views` rotations (or these), scaled up."""
    model, config = from_artifact(artifact)
    chosen = int(config.get("views", 1)) if views is None else views
    return route_probability(model, int(config["train_width"]), images, device, views=chosen)


def route_masks(
    artifact: dict, images: np.ndarray, range_modes: Sequence[str], device: torch.device | str = "cpu", views: int | None = None
) -> np.ndarray:
    """0/1 route masks [n, W, W] of stored uint8 Cartesian scans by a model artifact: `model_probability` at or above
    the cut the artifact stores for each scan's range mode (`decision.scan_cuts`)."""
    return decide(model_probability(artifact, images, device, views), scan_cuts(artifact["config"], range_modes))


def with_route_cuts(artifact: dict, train: ScanSet, share: float, device: torch.device | str = "cpu") -> dict:
    """The artifact as it is where it stores its cuts; else with them fitted on its training scans `train` (at the
    training width) as `curriculum.train_curriculum` stores them: a model saved before models stored a cut."""
    if artifact["config"].get("route_cuts"):
        return artifact
    cuts = share_cuts(model_probability(artifact, train.images, device), train.range_modes, share)
    return {**artifact, "config": {**artifact["config"], "route_cuts": cuts}}


def gate_table(table: pd.DataFrame, method: str, baselines: Sequence[str], all_route: str, gate: Gate) -> pd.DataFrame:
    """One row a baseline and range mode: the method's route IoU, the baseline's plus the gate's margin (the bound),
    whether it is gated (at `gate.gated` modes always; elsewhere only where the baseline beats all route) and passed."""
    by_method = table.set_index("method")
    rows = []
    for mode in ("short", "long"):
        column = f"route_iou_{mode}"
        if column not in by_method:
            continue
        floor = float(by_method.loc[all_route, column])
        for baseline in baselines:
            against = float(by_method.loc[baseline, column])
            rows.append(
                {
                    "bar": f"route IoU, {mode} range, over {baseline}",
                    "figure": float(by_method.loc[method, column]),
                    "baseline": against,
                    "bound": against + gate.margin,
                    "gated": mode in gate.gated or against > floor,
                }
            )
    out = pd.DataFrame(rows, columns=["bar", "figure", "baseline", "bound", "gated"])
    out["passed"] = out["figure"] >= out["bound"]
    return out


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
