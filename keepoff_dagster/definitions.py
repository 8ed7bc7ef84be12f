"""The keepoff code location: one Definitions object for `dagster dev -w workspace.yaml` and `dg dev`."""

from __future__ import annotations

from dagster import AssetSelection, Definitions, define_asset_job

from keepoff_dagster.assets import ALL_ASSETS, ALL_CHECKS
from keepoff_dagster.assets.automation import JOBS, SCHEDULES, SENSORS
from keepoff_dagster.resources import Compute, DataLake, LakeParquetIOManager, LakeTorchIOManager, MlflowTracking

audio_job = define_asset_job(
    "audio_job", selection=AssetSelection.groups("audio"), description="Clips, features, classifier, traversal."
)
everything_job = define_asset_job("everything_job", selection=AssetSelection.all(), description="Materialise the whole graph.")


def build_definitions(lake_root: str | None = None, tracking_uri: str = "") -> Definitions:
    """The Definitions over a data lake (default: `$KEEPOFF_DATA_LAKE` or `./data_lake`); tests pass a temporary one."""
    lake = DataLake(root=lake_root) if lake_root else DataLake()
    return Definitions(
        assets=ALL_ASSETS,
        asset_checks=ALL_CHECKS,
        jobs=[*JOBS, audio_job, everything_job],
        schedules=SCHEDULES,
        sensors=SENSORS,
        resources={
            "lake": lake,
            "io_manager": LakeParquetIOManager(lake=lake),
            "model_io_manager": LakeTorchIOManager(lake=lake),
            "mlflow": MlflowTracking(lake=lake, tracking_uri=tracking_uri),
            "compute": Compute(),
        },
    )


defs = build_definitions()
