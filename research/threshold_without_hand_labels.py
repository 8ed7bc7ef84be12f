"""How far brightness goes when its threshold is chosen without hand labels.

The evaluation's "best single threshold" picks its cut with the test scans' hand labels in hand (a ceiling for
brightness, `segmentation/evaluation.threshold_predictions`). Here the same smoothed, ring-normalised scans are cut
at the threshold that best fits the training scans' audio labels instead (the only labels the weak model has), and
both are scored on the test scans per range band, as the evaluation scores every method.

    .venv/bin/python research/threshold_without_hand_labels.py --lake data_lake [--lake data_lake_seed1]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd

from keepoff_dagster import presets
from keepoff_dagster.formats.files import write_text_atomic
from keepoff_dagster.resources.lake import DataLake
from keepoff_dagster.segmentation.data import load_scans
from keepoff_dagster.segmentation.evaluation import band_table, smoothed_scans, threshold_predictions
from keepoff_dagster.segmentation.threshold import BrightnessCut, best_threshold_iou

ROOT = Path(__file__).resolve().parents[1]


def park_rows(lake: DataLake, preset: str) -> pd.DataFrame:
    """Both thresholds on one lake's test scans, by range band; the weak one chosen on its training scans. The box
    scales with the stored width, as the evaluation's does."""
    train = load_scans(lake.shard_folders("train"), None)
    test = load_scans(lake.shard_folders("test"), None)
    config = presets.curriculum(preset)
    box = config.threshold_box * (test.images.shape[-1] // config.train_width)
    smoothed = smoothed_scans(test.images, box)
    oracle, chosen = threshold_predictions(test, box, smoothed)
    weak = best_threshold_iou(list(smoothed_scans(train.images, box)), list(train.labels))
    predictions = {
        "threshold chosen on the test hand labels": oracle,
        "threshold chosen on the training audio labels": BrightnessCut(weak["threshold"], weak["polarity"]).route(smoothed),
    }
    table = band_table(predictions, test)
    table.insert(0, "lake", lake.root)
    table["threshold"] = table["method"].map(
        {
            "threshold chosen on the test hand labels": chosen["threshold"],
            "threshold chosen on the training audio labels": weak["threshold"],
        }
    )
    return table


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lake", action="append", required=True, help="a data lake with labelled_radar_shards (repeat)")
    parser.add_argument("--preset", default="demo", choices=presets.NAMES)
    parser.add_argument("--out", default=str(ROOT / "research" / "results" / "threshold_without_hand_labels"))
    args = parser.parse_args()
    table = pd.concat([park_rows(DataLake(root=str(Path(root).resolve())), args.preset) for root in args.lake])
    write_text_atomic(Path(args.out).with_suffix(".csv"), table.to_csv(index=False))
    print(table.to_markdown(index=False, floatfmt=".3f"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
