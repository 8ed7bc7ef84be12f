"""`make demo`: materialise the whole graph into the local data lake and print what it measured.

Runs against a persistent Dagster instance (DAGSTER_HOME under the data lake), so the UI
shows the same runs and a second call can reuse what is up to date.
"""

from __future__ import annotations

import os
import sys

from dagster import DagsterInstance, materialize

from keepoff_dagster.definitions import build_definitions
from keepoff_dagster.resources import default_lake_root

NOT_BUILT_YET = (
    "audio terrain classifier (issue #4)",
    "fused trajectories and labelled radar shards (issue #5)",
    "route segmentation, curriculum and evaluation (issue #6)",
)


def main() -> int:
    lake_root = default_lake_root()
    os.environ.setdefault("DAGSTER_HOME", os.path.join(lake_root, "dagster_home"))
    os.makedirs(os.environ["DAGSTER_HOME"], exist_ok=True)
    defs = build_definitions(lake_root)
    assets = list(defs.assets or [])
    result = materialize(assets, resources=defs.resources, instance=DagsterInstance.get())
    if not result.success:
        print("demo: the run failed; see the Dagster UI (make ui) for the failed step", file=sys.stderr)
        return 1
    catalogue = result.output_for_node("recording_catalogue")
    simulated = result.asset_materializations_for_node("simulated_recordings")[0].metadata
    print(f"data lake:        {lake_root}")
    if simulated["simulated"].value:
        print(
            f"simulated:        preset {simulated['preset'].value}, seed {simulated['seed'].value}, "
            f"{simulated['scans'].value} scans; preview {lake_root}/raw/preview.png"
        )
    print(
        f"raw recordings:   {(catalogue['kind'] == 'terrain_session').sum()} terrain sessions, "
        f"{(catalogue['kind'] == 'sequence').sum()} sequences"
    )
    print(f"Dagster instance: {os.environ['DAGSTER_HOME']} (open with `make ui`, http://127.0.0.1:3000)")
    print("not built yet:")
    for stage in NOT_BUILT_YET:
        print(f"  - {stage}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
