"""The route-learning levers, one at a time: stage 1 (and stage 2) trained on the demo's shards, scored per range mode.

Each run trains the demo preset's U-Net (depth 3, width 8, 256 px) from the data lake's labelled
training shards (run `make demo` first) and scores it on the hand-labelled test scans at the
training width: route IoU, precision and recall at p >= 0.5 and the IoU at the model's best
threshold (chosen with the truth in hand: how well it ranks pixels), at short and long range.
The rows are the levers of issue 17 as they were tried: the loss (class-balanced masked
cross-entropy, weighted unlabelled negatives, nnPU with a route prior), the input (standardised
scan, or less its local background), crop size and iterations, and the stage-2 fine-tuning on
pseudo-labels. Single seed (0); about 25 minutes on two cores (`--quick`: a smoke test).

    .venv/bin/python research/route_learning.py [--quick] [--only NAME ...]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from lakes import lake_splits

from keepoff_dagster.presets import curriculum
from keepoff_dagster.radar.shards import png_image
from keepoff_dagster.resources.lake import DataLake
from keepoff_dagster.segmentation.data import ScanSet, normalise
from keepoff_dagster.segmentation.evaluation import band_table
from keepoff_dagster.segmentation.metrics import evaluate
from keepoff_dagster.segmentation.pseudo import pseudo_label_scans
from keepoff_dagster.segmentation.threshold import best_threshold_iou
from keepoff_dagster.segmentation.training import new_model, predict, train_stage

ROOT = Path(__file__).resolve().parents[1]
LAKE = DataLake()  # $KEEPOFF_DATA_LAKE, else ./data_lake (make exports it)


def standardised(images: np.ndarray) -> np.ndarray:
    """The input before the local background was removed: each scan standardised over its pixels (for comparison)."""
    images = np.asarray(images, dtype=np.float32)
    return (images - images.mean(axis=(-2, -1), keepdims=True)) / (images.std(axis=(-2, -1), keepdims=True) + 1e-3)


# name: (labels, input, stage-1 overrides, with stage 2)
RUNS = {
    "masked, balanced (before)": ("audio", standardised, {"route_prior": 0.0}, False),
    "weighted unlabelled 0.3": ("audio", standardised, {"route_prior": 0.0, "unlabelled_weight": 0.3}, False),
    "nnPU prior 0.05": ("audio", standardised, {"route_prior": 0.05}, False),
    "nnPU prior 0.10": ("audio", standardised, {}, False),
    "nnPU prior 0.10, less local background": ("audio", normalise, {}, False),
    "  ... prior 0.15": ("audio", normalise, {"route_prior": 0.15}, False),
    "  ... 96 px crops, 310 iterations": ("audio", normalise, {"crop": 96, "iterations": 310}, False),
    "  ... 1400 iterations": ("audio", normalise, {"iterations": 1400}, False),
    "  ... then stage 2 (the demo preset)": ("audio", normalise, {}, True),
    "hand labels (full supervision), standardised": ("hand", standardised, {}, False),
    "hand labels (full supervision), less local background": ("hand", normalise, {}, False),
}


def scores(probability: np.ndarray, test: ScanSet) -> dict[str, float]:
    out = {}
    for mode in ("short", "long"):
        pick = test.range_modes == mode
        truth = test.hand_labels[pick]
        at_half = evaluate((probability[pick] >= 0.5).astype(np.uint8), truth)
        out |= {
            f"{mode}_iou": round(at_half["route_iou"], 3),
            f"{mode}_precision": round(at_half["precision"], 3),
            f"{mode}_recall": round(at_half["recall"], 3),
            f"{mode}_iou_best_threshold": round(best_threshold_iou(list(probability[pick]), list(truth))["iou"], 3),
        }
    bands = band_table({"run": (probability >= 0.5).astype(np.uint8)}, test)  # and per band of range, at p >= 0.5
    for row in bands[bands["band"] != "all"].itertuples():
        out[f"{row.range_mode}_{row.band.replace(' ', '')}_iou"] = round(row.route_iou, 3)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a tenth of the iterations (a smoke test)")
    parser.add_argument("--only", nargs="*", help="run only these rows (by name)")
    args = parser.parse_args()
    torch.set_num_threads(2)
    preset = curriculum("demo")
    train, test = lake_splits(LAKE, preset.train_width)
    groups = list(train.range_modes)
    rows = []
    for name, (labels, prepare, overrides, curriculum_too) in RUNS.items():
        if args.only and name not in args.only:
            continue
        stage1 = replace(preset.stage1, **overrides)
        truth = train.labels if labels == "audio" else train.hand_labels  # hand: as full_supervision_reference trains
        stage2 = preset.stage2
        if args.quick:
            stage1, stage2 = (replace(s, iterations=max(s.iterations // 10, 5)) for s in (stage1, stage2))
        images = prepare(train.images)
        model = new_model(preset.unet, 0)
        start = time.perf_counter()
        train_stage(model, images, truth, stage1, 0, groups=groups)
        if curriculum_too:
            table, _ = pseudo_label_scans(model, train, preset.pseudo, np.random.default_rng(0))
            merged = np.stack([png_image(v) for v in table["pseudo_label_png"]])
            train_stage(model, images, merged, stage2, 0, groups=groups)
        row = {"run": name, **scores(predict(model, prepare(test.images)), test), "train_s": round(time.perf_counter() - start)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    print("\n| run | short IoU | precision | recall | best-threshold IoU | long IoU | best-threshold IoU |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(
            f"| {r['run']} | {r['short_iou']} | {r['short_precision']} | {r['short_recall']} | {r['short_iou_best_threshold']} "
            f"| {r['long_iou']} | {r['long_iou_best_threshold']} |"
        )


if __name__ == "__main__":
    main()
