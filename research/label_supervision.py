"""How much of the route-IoU gap is the weak labels' fault: stage 1 trained on different labels, scored on the test scans.

Trains the demo preset's U-Net as stage 1 (crops) on the training scans of the data lake's
labelled shards (run `make demo` first), with the audio labels, with only the audio labels
that are right (checked against the hand labels: an oracle), with the hand labels (full
supervision: an upper bound for this model and budget), each with and without unlabelled
in-range pixels as weak not-route evidence, and at a few crop sizes. Reports, on the
short-range test scans, the route IoU at p >= 0.5 and at the best threshold on the model's
probability (chosen with the truth in hand: how well it ranks pixels), beside the best single
threshold on the smoothed scan. Single seed; a run takes about 10 minutes on two cores.

    .venv/bin/python research/label_supervision.py [--quick]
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

from keepoff_dagster.formats.masks import UNKNOWN
from keepoff_dagster.presets import curriculum
from keepoff_dagster.resources.lake import DataLake
from keepoff_dagster.segmentation.data import normalise
from keepoff_dagster.segmentation.evaluation import threshold_predictions
from keepoff_dagster.segmentation.metrics import evaluate
from keepoff_dagster.segmentation.threshold import best_threshold_iou
from keepoff_dagster.segmentation.training import new_model, predict, train_stage

ROOT = Path(__file__).resolve().parents[1]
LAKE = DataLake()  # $KEEPOFF_DATA_LAKE, else ./data_lake (make exports it)

# (labels, unlabelled weight, crop, iterations): about the same compute per crop size
RUNS = [
    ("audio", 0.0, 32, 1000),
    ("audio", 0.3, 32, 1000),
    ("audio, right ones only", 0.0, 32, 1000),
    ("audio, right ones only", 0.3, 32, 1000),
    ("hand", 0.0, 32, 1000),
    ("audio", 0.0, 64, 700),
    ("audio", 0.3, 64, 700),
    ("hand", 0.0, 64, 700),
    ("hand", 0.0, 128, 250),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a tenth of the iterations (a smoke test)")
    args = parser.parse_args()
    torch.set_num_threads(2)
    preset = curriculum("demo")
    train, test = lake_splits(LAKE, preset.train_width)
    short = test.select(test.range_modes == "short")
    truth = short.hand_labels
    threshold = threshold_predictions(short, preset.threshold_box)[1]["iou"]
    labels = {
        "audio": train.labels,
        "audio, right ones only": np.where(train.labels == train.hand_labels, train.labels, UNKNOWN).astype(np.uint8),
        "hand": train.hand_labels,
    }
    images, test_images = normalise(train.images), normalise(short.images)
    rows = []
    for name, unlabelled, crop, iterations in RUNS:
        iterations = max(iterations // 10, 10) if args.quick else iterations
        stage = replace(preset.stage1, crop=crop, iterations=iterations, unlabelled_weight=unlabelled, log_every=iterations)
        model = new_model(preset.unet, 0)
        start = time.perf_counter()
        train_stage(model, images, labels[name], stage, seed=0, groups=list(train.range_modes))
        probability = predict(model, test_images)
        at_half = evaluate((probability >= 0.5).astype(np.uint8), truth)
        rows.append(
            {
                "labels": name,
                "unlabelled_weight": unlabelled,
                "crop": crop,
                "iterations": iterations,
                "iou_at_0.5": round(at_half["route_iou"], 3),
                "precision_at_0.5": round(at_half["precision"], 3),
                "iou_best_threshold": round(best_threshold_iou(list(probability), list(truth))["iou"], 3),
                "train_s": round(time.perf_counter() - start),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    print(f"\nshort-range test scans: {len(short)}; best single threshold on the smoothed scan: IoU {threshold:.3f}\n")
    print("| labels | unlabelled weight | crop | iterations | IoU at 0.5 | precision at 0.5 | IoU, best threshold |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(
            f"| {r['labels']} | {r['unlabelled_weight']} | {r['crop']} | {r['iterations']} | {r['iou_at_0.5']} "
            f"| {r['precision_at_0.5']} | {r['iou_best_threshold']} |"
        )


if __name__ == "__main__":
    main()
