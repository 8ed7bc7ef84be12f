"""How right the pseudo-labels are, by how they are made: a lake's stage-1 model pseudo-labels its training scans from
the tiles alone and with the drive's route map (`PseudoLabelConfig.route_map`), with and without the ring cuts, and the
labels the audio did not give are scored against the training scans' hand labels (scoring only: nothing is chosen by
them). Pooled per range mode; about a minute a way on one thread.

    .venv/bin/python experiments/pseudo_label_quality.py LAKE [USE ...]   # default: every use, each with and without rings
"""

from __future__ import annotations

import sys
from dataclasses import replace

import numpy as np
import pandas as pd
import torch
from lakes import lake_model, lake_park

from keepoff_dagster.formats.masks import UNKNOWN
from keepoff_dagster.presets import curriculum
from keepoff_dagster.radar.labels import label_precision, summarise_precision
from keepoff_dagster.radar.shards import png_image
from keepoff_dagster.segmentation.config import ROUTE_MAP_USES
from keepoff_dagster.segmentation.pseudo import pseudo_label_scans
from keepoff_dagster.segmentation.unet import from_artifact


def main() -> None:
    torch.set_num_threads(1)
    base = curriculum("demo")
    lake, park = lake_park(sys.argv[1], base.train_width)
    artifact = lake_model(lake, "stage1_route_model", park, base.route_share)
    model, config = from_artifact(artifact)
    cuts = config["route_cuts"]
    rows = []
    for use in sys.argv[2:] or ROUTE_MAP_USES:
        for rings in (0, 8):
            chosen = replace(base.pseudo, route_map=use, rings=rings)
            counts: dict[str, list[dict]] = {}
            for sequence in dict.fromkeys(park.train.sequence_ids):
                scans = park.train.select(park.train.sequence_ids == sequence)
                unscored = replace(scans, hand_labels=None)  # scored here, pooled per range mode, not again inside
                table, _ = pseudo_label_scans(model, unscored, chosen, np.random.default_rng(0), None, "cpu", cuts)
                for k, value in enumerate(table["pseudo_label_png"]):
                    pseudo = np.where(scans.labels[k] == UNKNOWN, png_image(value), UNKNOWN).astype(np.uint8)
                    counts.setdefault(str(scans.range_modes[k]), []).append(label_precision(pseudo, scans.hand_labels[k]))
            for mode, found in counts.items():
                table = pd.DataFrame(found)
                pooled, total = summarise_precision(table), table.sum()
                rows.append(
                    {
                        "range mode": mode,
                        "route map": use,
                        "rings": rings,
                        "route precision": pooled["route_precision"],
                        "route recall": total["route_correct"] / max(total["true_route"], 1),
                        "not-route precision": pooled["non_route_precision"],
                        # the harm of a not-route label: the share of the true route that is called grass
                        "route labelled not route": (total["non_route_labelled"] - total["non_route_correct"])
                        / max(total["true_route"], 1),
                    }
                )
    out = pd.DataFrame(rows)
    print(f"{sys.argv[1]}: the stage-1 model's pseudo-labels where the audio said nothing, cuts {cuts}")
    out = out.sort_values(["range mode", "route map", "rings"], ascending=[False, True, True])
    print(out.to_markdown(index=False, floatfmt=".3f"))


if __name__ == "__main__":
    main()
