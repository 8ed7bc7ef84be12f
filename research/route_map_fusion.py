"""What fusing a drive's scans into a route map gains over placing each scan alone, per model and weighting.

For every test drive of a data lake (run `make demo` first; `LAKE=... make demo SEED=1` for
another park) and every trained route model there, the drive is mapped as `keepoff route-map`
maps it (the lake's fused trajectory, the labelled geometry, the model's views and stored cuts,
fitted on the lake's training scans for a model saved before it stored them) with the looks
weighed equally and by range (the default), and scored on the world truth: the route IoU of the
fused map and of the single-scan placement (each cell its latest scan) on the same observed
cells, and the shadow false routes (true grass within 30 m behind an obstacle that a scan calls
route) of each. About 10 minutes a lake on two cores.

    .venv/bin/python research/route_map_fusion.py [LAKE]
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import pandas as pd
import torch
from lakes import lake_model, lake_park

from keepoff_dagster.formats import Sequence
from keepoff_dagster.mapping.drive import map_drive
from keepoff_dagster.mapping.grid import RouteMapConfig
from keepoff_dagster.presets import STORED, curriculum
from keepoff_dagster.resources.lake import RAW, default_lake_root
from keepoff_dagster.segmentation.unet import from_artifact

ROOT = Path(__file__).resolve().parents[1]
MODELS = ("stage2_route_model", "stage1_route_model", "no_curriculum_baseline", "full_supervision_reference")
WEIGHTINGS = {"equal": dataclasses.replace(RouteMapConfig(), range_decay=None), "by range": RouteMapConfig()}


def main() -> None:
    torch.set_num_threads(2)
    base = curriculum("demo")
    lake, park = lake_park(sys.argv[1] if len(sys.argv) > 1 else default_lake_root(), base.train_width)
    artifacts = {name: lake_model(lake, name, park, base.route_share) for name in MODELS}
    rows = []
    for folder in sorted(lake.local_path(RAW, "test").glob("*")):  # the raw layout's test drives
        sequence = Sequence(folder)
        fused = pd.read_parquet(lake.asset_file("fused_trajectory", folder.name))
        for name in MODELS:
            model, config = from_artifact(artifacts[name])
            views, cuts, width = int(config.get("views", 1)), config["route_cuts"], int(config["train_width"])
            for weighting, route_config in WEIGHTINGS.items():
                scores = map_drive(sequence, fused, model, width, STORED, route_config, views=views, route_cuts=cuts).scores
                rows.append({"drive": folder.name, "model": name, "looks weigh": weighting, **scores})
                print(f"{folder.name} {name} {weighting}: fused {scores['fused_route_iou']:.3f}", flush=True)
    table = pd.DataFrame(rows)
    table["gain"] = table["fused_route_iou"] - table["single_scan_route_iou"]
    table["shadow_ratio"] = table["shadow_false_routes_fused"] / table["shadow_false_routes_single"]
    columns = ["drive", "model", "looks weigh", "single_scan_route_iou", "fused_route_iou", "gain", "shadow_ratio"]
    print(table[columns].to_markdown(index=False, floatfmt=".3f"))
    out = ROOT / "research" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / f"route_map_fusion_{Path(lake.root).name}.json").write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
