"""The lake's trained route models scored at p >= 0.5 and at their stored cut (`decision.share_cuts`, computed here on
the park's training scans for a model saved before it stored one), short and long range pooled: a one-seed look, for a
model the study does not retrain (the full-supervision reference).

    .venv/bin/python research/share_cut_on_lake_models.py data_lake [data_lake_seed1 ...]

About a minute a lake on two cores.
"""

from __future__ import annotations

import sys

import numpy as np
import pandas as pd
import torch
from lakes import lake_model, lake_park
from study import DECISION, share_cut_label

from keepoff_dagster import presets
from keepoff_dagster.resources.lake import default_lake_root
from keepoff_dagster.segmentation.decision import decide, scan_cuts
from keepoff_dagster.segmentation.evaluation import band_table, model_probability

MODELS = ("stage1_route_model", "stage2_route_model", "full_supervision_reference")


def main() -> None:
    torch.set_num_threads(2)
    base = presets.curriculum("demo")
    label = share_cut_label(base)
    rows = []
    for given in sys.argv[1:] or [default_lake_root()]:
        lake, park = lake_park(given, base.train_width)
        for name in MODELS:
            artifact = lake_model(lake, name, park, base.route_share)
            probability = model_probability(artifact, park.test.images)
            stored = decide(probability, scan_cuts(artifact["config"], park.test.range_modes))
            for cut, decided in ((DECISION, (probability >= 0.5).astype(np.uint8)), (label, stored)):
                table = band_table({name: decided}, park.test)
                for _, row in table[table["band"] == "all"].iterrows():
                    rows.append(
                        {"lake": given, "model": name, "cut": cut, **row[["range_mode", "route_iou", "precision", "recall"]]}
                    )
    print(pd.DataFrame(rows).to_markdown(index=False, floatfmt=".3f"))


if __name__ == "__main__":
    main()
