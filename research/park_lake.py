"""A second park for the route research: the demo graph materialised with another simulation seed, only as far as the
labelled radar shards (the route trainings, pseudo-labels and evaluation left out: the research trains its own), with
simulator settings of the research's own where given (`--set radar.speckle=false`: issue 41's speckle-free park).

    KEEPOFF_DATA_LAKE=/tmp/keepoff-seed1 .venv/bin/python research/park_lake.py --seed 1
"""

from __future__ import annotations

import argparse
import os
import sys

from dagster import AssetSelection, DagsterInstance

from keepoff_dagster.definitions import build_definitions
from keepoff_dagster.demo import demo_run_config, materialise_graph
from keepoff_dagster.resources import DataLake, default_lake_root
from keepoff_dagster.staleness import Lineage

TARGET = "labelled_radar_shards"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, required=True, help="the simulation seed (the demo's is 0)")
    parser.add_argument("--set", nargs="*", default=[], help="simulator overrides, section.field=value")
    args = parser.parse_args()
    root = default_lake_root()
    os.environ.setdefault("DAGSTER_HOME", str(DataLake(root=root).dagster_home()))
    os.makedirs(os.environ["DAGSTER_HOME"], exist_ok=True)
    defs = build_definitions(root)
    keep = AssetSelection.assets(TARGET).upstream().resolve(defs.resolve_asset_graph())  # it and what it is made from
    leave = tuple(k.to_user_string() for k in Lineage(defs).order if k not in keep)
    run_config = demo_run_config(args.seed)
    run_config["ops"]["simulated_recordings"]["config"]["overrides"] = args.set
    runs = materialise_graph(defs, DagsterInstance.get(), run_config, print, log=None, leave=leave)
    return 0 if all(run.success for _, run in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
