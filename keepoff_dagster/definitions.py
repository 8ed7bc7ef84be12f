"""The keepoff code location: one Definitions object for `dagster dev -w workspace.yaml` and `dg dev`."""

from __future__ import annotations

import os

from dagster import (
    AssetSelection,
    Definitions,
    Executor,
    ExecutorDefinition,
    InitExecutorContext,
    define_asset_job,
    executor,
    multiple_process_executor_requirements,
    multiprocess_executor,
)

from keepoff_dagster.assets import ALL_ASSETS, ALL_CHECKS
from keepoff_dagster.assets.automation import JOBS, SCHEDULES, SENSORS
from keepoff_dagster.resources import (
    Compute,
    DataLake,
    LakeDatasetIOManager,
    LakeParquetIOManager,
    LakeTorchIOManager,
    MlflowTracking,
)
from keepoff_dagster.staleness import phases, versioned_by_configuration

audio_job = define_asset_job(
    "audio_job", selection=AssetSelection.groups("audio"), description="Clips, features, classifier, traversal."
)
everything_job = define_asset_job("everything_job", selection=AssetSelection.all(), description="Materialise the whole graph.")


# What a step process starts with: the graph, torch and pyplot (most steps draw a picture), loaded once a run by the
# forkserver that every step is forked from. Spawned, each step imported them again: about 6 s of CPU a step, measured on
# the four per-sequence steps.
STEP_PRELOAD = ("keepoff_dagster.definitions", "torch", "matplotlib.pyplot")


@executor(
    name="multiprocess",
    config_schema=multiprocess_executor.config_field,
    requirements=multiple_process_executor_requirements(),
)
def forkserver_multiprocess_executor(init_context: InitExecutorContext) -> Executor:
    """Dagster's multiprocess executor with its steps forked from a forkserver that preloads `STEP_PRELOAD`, unless the
    run config names a start method (the same config as Dagster's: `execution: config: start_method: spawn:`)."""
    config = {"start_method": {"forkserver": {"preload_modules": list(STEP_PRELOAD)}}, **init_context.executor_config}
    context = InitExecutorContext(
        job=init_context.job, executor_def=init_context.executor_def, executor_config=config, instance=init_context.instance
    )
    return multiprocess_executor.executor_creation_fn(context)


def executor_from_environment() -> ExecutorDefinition:
    """The multiprocess executor (steps forked from a preloaded forkserver), or with KEEPOFF_EXECUTOR=k8s the k8s job
    executor (a pod a step; needs dagster-k8s)."""
    choice = os.environ.get("KEEPOFF_EXECUTOR", "multiprocess")
    if choice == "multiprocess":
        return forkserver_multiprocess_executor
    if choice == "k8s":
        try:
            from dagster_k8s import k8s_job_executor
        except ImportError as error:
            raise RuntimeError("KEEPOFF_EXECUTOR=k8s needs dagster-k8s: pip install -e '.[deploy]'") from error
        return k8s_job_executor
    raise ValueError(f"KEEPOFF_EXECUTOR={choice!r}: expected multiprocess or k8s")


def build_definitions(
    lake_root: str | None = None, tracking_uri: str | None = None, compute: Compute | None = None
) -> Definitions:
    """The Definitions over a data lake (default: `$KEEPOFF_DATA_LAKE` or `./data_lake`), an MLflow tracking URI
    (default: `$KEEPOFF_MLFLOW_TRACKING_URI`, else SQLite under a local lake) and compute settings (default: `Compute()`, the
    demo preset); tests pass a temporary lake and the tiny preset."""
    lake = DataLake(root=lake_root) if lake_root else DataLake()
    tracking = MlflowTracking(lake=lake) if tracking_uri is None else MlflowTracking(lake=lake, tracking_uri=tracking_uri)
    resources = {
        "lake": lake,
        "io_manager": LakeParquetIOManager(lake=lake),
        "model_io_manager": LakeTorchIOManager(lake=lake),
        "dataset_io_manager": LakeDatasetIOManager(lake=lake),
        "mlflow": tracking,
        "compute": compute or Compute(),
    }
    assets = versioned_by_configuration(ALL_ASSETS, resources)  # the preset, seed and defaults in each code version
    demo_phases = phases(Definitions(assets=assets, asset_checks=ALL_CHECKS, resources=resources))
    return Definitions(
        assets=assets,
        asset_checks=ALL_CHECKS,
        jobs=[*JOBS, audio_job, everything_job, *(phase.job() for phase in demo_phases)],  # the demo runs the phase jobs
        schedules=SCHEDULES,
        executor=executor_from_environment(),
        sensors=SENSORS,
        resources=resources,
    )


defs = build_definitions()
