"""The tiny graph materialised phase by phase as `make demo` runs it, and what the evaluation scored as JSON.

Run as a script, it materialises on the lake, Dagster instance and MLflow tracking store that the environment names
(KEEPOFF_DATA_LAKE, DAGSTER_HOME, KEEPOFF_MLFLOW_TRACKING_URI) and prints the report: tests/test_object_store.py runs it on
the loopback cluster. conftest's session fixture `tiny_graph` calls `materialise` in process on a temporary lake.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable

from conftest import RUN_CONFIG
from dagster import AssetKey, DagsterInstance, Definitions

from keepoff_dagster.definitions import build_definitions
from keepoff_dagster.demo import materialise_graph
from keepoff_dagster.records import latest_materialisation
from keepoff_dagster.resources import Compute
from keepoff_dagster.resources.tables import table_frame

COMPUTE = Compute(threads=1, training_preset="tiny")  # one thread: the suite runs one test process a core


def materialise(defs: Definitions, instance: DagsterInstance, say: Callable[[str], None] = lambda _: None) -> dict:
    """Materialise the whole graph of `defs` on `instance` with the tests' run config; the report: success, the runs
    (partition and run id, in order), seconds, the evaluation's numeric figures and its table."""
    started = time.perf_counter()
    runs = materialise_graph(defs, instance, RUN_CONFIG, say=say)
    evaluation = latest_materialisation(instance, AssetKey("route_segmentation_evaluation"), None)
    metadata = evaluation.asset_materialization.metadata if evaluation else {}
    figures = {k: v.value for k, v in metadata.items() if isinstance(v.value, int | float) and not isinstance(v.value, bool)}
    return {
        "success": all(run.success for _, run in runs),
        "runs": len(runs),
        "run_ids": [[partition, run.run_id] for partition, run in runs],
        "seconds": time.perf_counter() - started,
        "figures": figures,
        "table": table_frame(metadata["evaluation"]).to_dict("records") if "evaluation" in metadata else [],
    }


def main() -> int:
    with DagsterInstance.get() as instance:
        report = materialise(build_definitions(compute=COMPUTE), instance)
    print(json.dumps(report, default=str))
    return 0 if report["success"] else 1


if __name__ == "__main__":
    sys.exit(main())
