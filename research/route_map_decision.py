"""What the stored cut does to a route map: a model's maps of a lake's short-range test drives with one view at
p >= 0.5, with its views at p >= 0.5, and with its views at its stored cut (`decision.recentred`), as
`keepoff route-map` maps (looks weighed by range). Cuts are fitted on the lake's training scans for a model saved
before it stored them. About 4 minutes a lake on two cores.

    .venv/bin/python research/route_map_decision.py LAKE [MODEL_ASSET]   # default stage2_route_model
"""

from __future__ import annotations

import sys

import pandas as pd
import torch
from lakes import lake_model, lake_park

from keepoff_dagster.formats import Sequence
from keepoff_dagster.mapping.drive import map_drive
from keepoff_dagster.mapping.grid import RouteMapConfig
from keepoff_dagster.presets import STORED, curriculum
from keepoff_dagster.resources.lake import RAW
from keepoff_dagster.segmentation.unet import from_artifact


def main() -> None:
    torch.set_num_threads(2)
    name = sys.argv[2] if len(sys.argv) > 2 else "stage2_route_model"
    base = curriculum("demo")
    lake, park = lake_park(sys.argv[1], base.train_width)
    model, config = from_artifact(lake_model(lake, name, park, base.route_share))
    views, width = int(config.get("views", 1)), int(config["train_width"])
    decisions = {
        "1 view, p >= 0.5": (1, None),
        f"{views} views, p >= 0.5": (views, None),
        f"{views} views, stored cut": (views, config["route_cuts"]),
    }
    rows = []
    for folder in sorted(lake.local_path(RAW, "test").glob("*short")):
        sequence, fused = Sequence(folder), pd.read_parquet(lake.asset_file("fused_trajectory", folder.name))
        for decision, (seen, cuts) in decisions.items():
            scores = map_drive(sequence, fused, model, width, STORED, RouteMapConfig(), views=seen, route_cuts=cuts).scores
            rows.append({"drive": folder.name, "decision": decision, **scores})
    table = pd.DataFrame(rows).groupby("decision", sort=False)
    out = table[["single_scan_route_iou", "fused_route_iou"]].mean()
    out["gain"] = out["fused_route_iou"] - out["single_scan_route_iou"]
    out["shadow_ratio"] = table["shadow_false_routes_fused"].sum() / table["shadow_false_routes_single"].sum()
    print(f"{name}, cuts {config['route_cuts']}, the short-range test drives' means:")
    print(out.reset_index().to_markdown(index=False, floatfmt=".3f"))


if __name__ == "__main__":
    main()
