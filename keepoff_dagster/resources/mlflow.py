"""The MLflow resource: the one template of an asset's run, and the model registry (dagster-mlflow is legacy and pins
pandas < 3).

Tracks into SQLite under the data lake by default, with artifacts beside it; every run is
tagged with the Dagster run id, asset key and partition, so a model leads back to its run.
An asset logs through `MlflowTracking.run` (its params, metrics, files and model) and shows
`TrackedRun.metadata()`; registration and the champion lookup are the resource's too.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from dagster import AssetExecutionContext, ConfigurableResource, MetadataValue
from pydantic import Field

from keepoff_dagster.resources.lake import MLFLOW, DataLake, process_cache

if TYPE_CHECKING:
    import mlflow

DEFAULT_UI = f"http://127.0.0.1:{os.environ.get('MLFLOW_PORT', '5000')}"  # where `make mlflow` serves (its MLFLOW_PORT)
EXPERIMENT_NOTE = (
    "keepoff: permissible driving routes from radar with weak audio supervision. One run a model or evaluation that a "
    "Dagster asset materialised, tagged with its Dagster run id, asset key, code version and (per-sequence assets) "
    "partition, and named by them: asset[partition] v(code version) (the Dagster run id's first 8 characters)."
)
MODEL_NAME = "keepoff-route-segmenter"
ALIAS = "champion"
CHALLENGER = "challenger"  # a registered version that did not beat the champion by the rule's margin
REGISTERED_MODEL_NOTE = "keepoff stage-2 route segmenter (pyfunc: state_dict + config)"
CHAMPION_FILE = "network.pt"  # the state_dict + config file among a logged model's artifacts (log_network)


def _artifact_location(model_uri: str, tracking_uri: str) -> str:
    """Where a logged model's files are (`models:/<model id>`, as the project logs and registers its models), asked of
    `tracking_uri`: MLflow's own `models:/` resolver asks the process's global tracking URI whatever it is given, which
    a fresh `keepoff segment` has never set (it would make ./mlflow.db and find nothing). Other URIs as given."""
    import mlflow

    if not model_uri.startswith("models:/"):
        return model_uri
    return mlflow.MlflowClient(tracking_uri).get_logged_model(model_uri.removeprefix("models:/")).artifact_location


def download_network(model_uri: str, tracking_uri: str) -> Path:
    """The local network file (state_dict + config) of a logged MLflow model (`_artifact_location`), downloaded into the
    process's cache folder (removed when the process ends; MLflow's own default is a temporary folder it leaves)."""
    import tempfile

    import mlflow

    into = tempfile.mkdtemp(prefix="model-", dir=process_cache())
    location = _artifact_location(model_uri, tracking_uri)
    folder = Path(mlflow.artifacts.download_artifacts(artifact_uri=location, tracking_uri=tracking_uri, dst_path=into))
    return next(folder.rglob(CHAMPION_FILE), folder / CHAMPION_FILE)


def download_champion(tracking_uri: str) -> tuple[Path, str] | None:
    """(local model file, version) of the registry's `MODEL_NAME@ALIAS`, or None when nothing holds the alias."""
    import mlflow

    try:  # no registered model, or none with the alias: an MlflowException
        version = mlflow.MlflowClient(tracking_uri).get_model_version_by_alias(MODEL_NAME, ALIAS)
    except mlflow.exceptions.MlflowException:
        return None
    return download_network(version.source, tracking_uri), str(version.version)


class MlflowTracking(ConfigurableResource):
    """Where runs and models are tracked, and the experiment they belong to."""

    lake: DataLake
    tracking_uri: str = Field(
        # not MLflow's MLFLOW_TRACKING_URI, which mlflow.set_tracking_uri sets for the whole process
        default_factory=lambda: os.environ.get("KEEPOFF_MLFLOW_TRACKING_URI", ""),
        description="A tracking server (http://...) or database; empty ($KEEPOFF_MLFLOW_TRACKING_URI unset): "
        "sqlite:///<absolute lake>/mlflow/mlflow.db, for a local lake only",
    )
    experiment: str = "keepoff"
    ui_url: str = Field(
        "", description="The MLflow UI for links in metadata; empty: the tracking server, else where `make mlflow` serves"
    )

    def ui_address(self) -> str:
        """Where the MLflow UI is: `ui_url`, else a tracking server's own address, else `make mlflow`'s."""
        if self.ui_url:
            return self.ui_url
        return self.tracking_uri.rstrip("/") if self.tracking_uri.startswith(("http://", "https://")) else DEFAULT_UI

    def resolved_tracking_uri(self) -> str:
        if self.tracking_uri:
            return self.tracking_uri
        if not self.lake.is_local:  # SQLite wants a local file; a remote lake's steps share nothing local
            raise ValueError(
                f"the lake {self.lake.root} is on an object store: MLflow needs a tracking server there "
                "(mlflow.tracking_uri or $KEEPOFF_MLFLOW_TRACKING_URI, e.g. http://127.0.0.1:5000; docs/scale_out.md)"
            )
        return f"sqlite:///{self._default_store()}"

    def _default_store(self) -> Path:
        return self.lake.local_path(MLFLOW, "mlflow.db")

    def has_store(self) -> bool:
        """Whether anything can have been tracked: a tracking URI is set, or the lake's default store exists."""
        return bool(self.tracking_uri) or self._default_store().is_file()

    def artifact_location(self) -> str:
        """Artifacts sit beside the store: under the lake, beside a SQLite file, or wherever a tracking server puts them.

        (MLflow's own default for a database store is ./mlruns under the working directory.)
        """
        if not self.tracking_uri:
            return self.lake.local_path(MLFLOW, "artifacts").as_uri()
        if self.tracking_uri.startswith("sqlite:///"):
            return (Path(self.tracking_uri.removeprefix("sqlite:///")).resolve().parent / "artifacts").as_uri()
        return ""

    def experiment_id(self) -> str:
        """The experiment's id, created on first use (with its artifacts under the lake)."""
        import mlflow

        if not self.tracking_uri:
            self.lake.local_path(MLFLOW).mkdir(parents=True, exist_ok=True)
        mlflow.set_tracking_uri(self.resolved_tracking_uri())
        client = mlflow.MlflowClient()
        found = client.get_experiment_by_name(self.experiment)
        if found is not None:
            note = found.tags.get("mlflow.note.content", "")
            if note != EXPERIMENT_NOTE and (not note or note.startswith(EXPERIMENT_NOTE[:20])):  # none, or an older one of ours
                client.set_experiment_tag(found.experiment_id, "mlflow.note.content", EXPERIMENT_NOTE)
            return found.experiment_id
        return client.create_experiment(
            self.experiment,
            artifact_location=self.artifact_location() or None,
            tags={"mlflow.note.content": EXPERIMENT_NOTE},
        )

    @contextmanager
    def start_run(self, context: AssetExecutionContext) -> Iterator[mlflow.ActiveRun]:
        """Start a run tagged with the Dagster run id, asset key, code version and (if any) partition; end it with the block.

        The name, `<asset>[<partition>] v<code version> <run id prefix>`, tells reruns apart in the runs list.
        """
        import mlflow

        experiment_id = self.experiment_id()
        asset = context.asset_key.to_user_string()
        version = context.assets_def.code_versions_by_key.get(context.asset_key) or "unversioned"
        tags = {"dagster.run_id": context.run.run_id, "dagster.asset_key": asset, "dagster.code_version": version}
        where = asset
        if context.has_partition_key:
            tags["dagster.partition"] = context.partition_key
            where = f"{asset}[{context.partition_key}]"
        name = f"{where} v{version} {context.run.run_id[:8]}"
        with mlflow.start_run(experiment_id=experiment_id, run_name=name, tags=tags) as run:
            yield run

    @contextmanager
    def run(self, context: AssetExecutionContext) -> Iterator[TrackedRun]:
        """The asset's MLflow run (`start_run`), as the template every asset logs through."""
        with self.start_run(context) as run:
            yield TrackedRun(self, run)

    def run_link(self, run: mlflow.ActiveRun | mlflow.entities.Run) -> str:
        """URL of a run in the MLflow UI (`ui_address`), for asset metadata."""
        return f"{self.ui_address()}/#/experiments/{run.info.experiment_id}/runs/{run.info.run_id}"

    def champion(self) -> tuple[Path, str] | None:
        """(local model file, version) of the registry's champion (`MODEL_NAME@ALIAS`), or None when none is."""
        return download_champion(self.resolved_tracking_uri())

    def network(self, model_uri: str) -> Path:
        """The local network file of a logged model (`models:/<model id>`, which a registered version's source is)."""
        return download_network(model_uri, self.resolved_tracking_uri())

    def register(self, model_uri: str, alias: str, description: str, tags: dict[str, str]) -> dict[str, Any]:
        """A new version of `MODEL_NAME` from a logged model, holding `alias` (the registered model made on first use);
        the metadata the registering asset shows: version, alias, URIs, the model's run and links to both."""
        import mlflow

        client = mlflow.MlflowClient(self.resolved_tracking_uri())
        model_id = model_uri.removeprefix("models:/")
        run_id = client.get_logged_model(model_id).source_run_id
        if not client.search_registered_models(filter_string=f"name = '{MODEL_NAME}'"):
            client.create_registered_model(MODEL_NAME, description=REGISTERED_MODEL_NOTE)
        version = client.create_model_version(
            MODEL_NAME, source=model_uri, run_id=run_id, model_id=model_id, description=description, tags=tags
        )
        client.set_registered_model_alias(MODEL_NAME, alias, version.version)
        return {
            "name": MODEL_NAME,
            "version": str(version.version),
            "alias": alias,
            "uri": f"models:/{MODEL_NAME}@{alias}",
            "logged_model": model_uri,
            "run_id": run_id,
            "mlflow_run": MetadataValue.url(self.run_link(client.get_run(run_id))),
            "mlflow_model": MetadataValue.url(f"{self.ui_address()}/#/models/{MODEL_NAME}/versions/{version.version}"),
        }


@dataclass
class TrackedRun:
    """The MLflow run of one materialisation: what the asset logs into it, and the links its metadata then shows."""

    tracking: MlflowTracking
    active: mlflow.ActiveRun
    model_uri: str = ""

    def log(
        self,
        params: dict[str, Any] | None = None,
        metrics: dict[str, float] | None = None,
        tags: dict[str, str] | None = None,
        files: Iterable[Path] = (),
        step: int | None = None,
    ) -> None:
        """Params, metrics (at `step`), tags and files (artifacts) into the run."""
        import mlflow

        if params:
            mlflow.log_params(params)
        if metrics:
            mlflow.log_metrics(metrics, step=step)
        if tags:
            mlflow.set_tags(tags)
        for file in files:
            mlflow.log_artifact(str(file))

    def log_model(self, artifact: dict, example: np.ndarray) -> str:
        """The network (state_dict + config) as the run's MLflow model (`log_network`); its URI."""
        self.model_uri = log_network(artifact, example)
        return self.model_uri

    def metadata(self) -> dict[str, Any]:
        """What an asset shows of its run: the link, the run id and, where one was logged, the model's URI."""
        shown = {"mlflow_run": MetadataValue.url(self.tracking.run_link(self.active)), "mlflow_run_id": self.active.info.run_id}
        return shown | ({"mlflow_model": self.model_uri} if self.model_uri else {})


def log_network(artifact: dict, example: np.ndarray, name: str = "model") -> str:
    """Log a state_dict + config network as an MLflow model of the active run, with an input example and the
    signature inferred from it and the output on it; returns the logged model's URI.

    The model is `mlflow_model.py` run as code and the network file read with weights_only (nothing pickled).
    """
    import tempfile

    import mlflow
    import torch
    from mlflow.models import infer_signature

    from keepoff_dagster.resources.mlflow_networks import network_of, probabilities

    output = probabilities(*network_of(artifact), example)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "network.pt"
        torch.save(artifact, path)
        info = mlflow.pyfunc.log_model(
            name=name,
            python_model=str(Path(__file__).with_name("mlflow_model.py")),
            artifacts={"model": str(path)},
            signature=infer_signature(example, output),
            input_example=example,
            pip_requirements=[f"torch=={torch.__version__.split('+')[0]}", f"mlflow=={mlflow.__version__}", "keepoff-dagster"],
        )
    return info.model_uri
