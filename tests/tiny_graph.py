"""The tiny graph materialised phase by phase as `make demo` runs it, in this process, on the lake, Dagster instance and
MLflow tracking store that the environment names (KEEPOFF_DATA_LAKE, DAGSTER_HOME, KEEPOFF_MLFLOW_TRACKING_URI); prints what
the evaluation scored as JSON. tests/test_object_store.py runs it on local disk and on the loopback cluster."""

from __future__ import annotations

import json
import sys
import time

from conftest import RUN_CONFIG
from dagster import AssetKey, DagsterInstance

from keepoff_dagster.definitions import build_definitions
from keepoff_dagster.demo import materialise_graph
from keepoff_dagster.records import latest_materialisation
from keepoff_dagster.resources import Compute
from keepoff_dagster.resources.tables import table_frame


def main() -> int:
    started = time.perf_counter()
    defs = build_definitions(compute=Compute(threads=2, training_preset="tiny"))
    with DagsterInstance.get() as instance:
        runs = materialise_graph(defs, instance, RUN_CONFIG, say=lambda _: None)
        evaluation = latest_materialisation(instance, AssetKey("route_segmentation_evaluation"), None)
        metadata = evaluation.asset_materialization.metadata if evaluation else {}
    figures = {k: v.value for k, v in metadata.items() if isinstance(v.value, int | float) and not isinstance(v.value, bool)}
    report = {
        "success": all(run.success for _, run in runs),
        "runs": len(runs),
        "seconds": time.perf_counter() - started,
        "figures": figures,
        "table": table_frame(metadata["evaluation"]).to_dict("records") if "evaluation" in metadata else [],
    }
    print(json.dumps(report, default=str))
    return 0 if report["success"] else 1


if __name__ == "__main__":
    sys.exit(main())
