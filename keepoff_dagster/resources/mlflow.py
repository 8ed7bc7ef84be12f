"""A small MLflow resource (dagster-mlflow is legacy and pins pandas < 3).

Tracks into SQLite under the data lake by default, with artifacts beside it; every run is
tagged with the Dagster run id, asset key and partition, so a model leads back to its run.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from dagster import AssetExecutionContext, ConfigurableResource
from pydantic import Field

from keepoff_dagster.resources.lake import DataLake

if TYPE_CHECKING:
    import mlflow

DEFAULT_UI = "http://127.0.0.1:5000"
MODEL_NAME = "keepoff-route-segmenter"
ALIAS = "champion"
CHAMPION_FILE = "stage2_route_model.pt"  # the state_dict + config file inside the registered model's artifacts


def download_champion(tracking_uri: str) -> tuple[Path, str] | None:
    """(local model file, version) of the registry's `MODEL_NAME@ALIAS`, or None when nothing holds the alias."""
    import mlflow

    try:  # no registered model, or none with the alias: an MlflowException
        version = mlflow.MlflowClient(tracking_uri).get_model_version_by_alias(MODEL_NAME, ALIAS)
    except mlflow.exceptions.MlflowException:
        return None
    folder = mlflow.artifacts.download_artifacts(version.source, tracking_uri=tracking_uri)
    return Path(folder) / CHAMPION_FILE, str(version.version)


class MlflowTracking(ConfigurableResource):
    """Where runs and models are tracked, and the experiment they belong to."""

    lake: DataLake
    tracking_uri: str = Field("", description="Empty: sqlite:///<absolute lake>/mlflow/mlflow.db")
    experiment: str = "keepoff"
    ui_url: str = Field(DEFAULT_UI, description="Where `make mlflow` serves the UI; used for links in metadata.")

    def resolved_tracking_uri(self) -> str:
        if self.tracking_uri:
            return self.tracking_uri
        return f"sqlite:///{self.lake.local_path('mlflow', 'mlflow.db')}"

    def artifact_location(self) -> str:
        """Artifacts sit beside the store: under the lake, beside a SQLite file, or wherever a tracking server puts them.

        (MLflow's own default for a database store is ./mlruns under the working directory.)
        """
        if not self.tracking_uri:
            return self.lake.local_path("mlflow", "artifacts").as_uri()
        if self.tracking_uri.startswith("sqlite:///"):
            return (Path(self.tracking_uri.removeprefix("sqlite:///")).resolve().parent / "artifacts").as_uri()
        return ""

    def experiment_id(self) -> str:
        """The experiment's id, created on first use (with its artifacts under the lake)."""
        import mlflow

        if not self.tracking_uri:
            self.lake.local_path("mlflow").mkdir(parents=True, exist_ok=True)
        mlflow.set_tracking_uri(self.resolved_tracking_uri())
        client = mlflow.MlflowClient()
        found = client.get_experiment_by_name(self.experiment)
        if found is not None:
            return found.experiment_id
        return client.create_experiment(self.experiment, artifact_location=self.artifact_location() or None)

    @contextmanager
    def start_run(self, context: AssetExecutionContext, run_name: str | None = None) -> Iterator[mlflow.ActiveRun]:
        """Start a run tagged with the Dagster run id, asset key and partition; end it when the block ends."""
        import mlflow

        experiment_id = self.experiment_id()
        asset = context.asset_key.to_user_string()
        partition = context.partition_key if context.has_partition_key else ""
        tags = {"dagster.run_id": context.run.run_id, "dagster.asset_key": asset, "dagster.partition": partition}
        name = run_name or (f"{asset}[{partition}]" if partition else asset)
        with mlflow.start_run(experiment_id=experiment_id, run_name=name, tags=tags) as run:
            yield run

    def run_link(self, run: mlflow.ActiveRun) -> str:
        """URL of a run in the MLflow UI (for asset metadata)."""
        return f"{self.ui_url}/#/experiments/{run.info.experiment_id}/runs/{run.info.run_id}"
