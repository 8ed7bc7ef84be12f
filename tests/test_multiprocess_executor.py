"""Per-sequence assets under Dagster's multiprocess executor, from the command line as a deployment runs them."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import TinyGraph
from dagster import (
    AssetKey,
    DagsterInstance,
    Definitions,
    MaterializeResult,
    asset,
    build_reconstructable_job,
    define_asset_job,
    execute_job,
)

from keepoff_dagster.definitions import STEP_PRELOAD, forkserver_multiprocess_executor


@asset
def what_a_step_starts_with() -> MaterializeResult:
    """The step's process: which of the preloaded modules it started with (a spawned step has only the graph, which
    this module imports) and its parent."""
    return MaterializeResult(metadata={"loaded": [m for m in STEP_PRELOAD if m in sys.modules], "parent": os.getppid()})


def step_start_job():
    """A one-step job under keepoff's executor: reconstructable, so its step runs in a process of its own."""
    job = define_asset_job("step_start_job", [what_a_step_starts_with.key], executor_def=forkserver_multiprocess_executor)
    return Definitions(assets=[what_a_step_starts_with], jobs=[job]).resolve_job_def("step_start_job")


@pytest.mark.parametrize(
    ("execution", "loaded"),
    [({}, list(STEP_PRELOAD)), ({"execution": {"config": {"start_method": {"spawn": {}}}}}, ["keepoff_dagster.definitions"])],
    ids=["by default, forked from a preloaded forkserver", "spawned when the run config says so"],
)
def test_a_step_starts_with_the_graph_torch_and_pyplot_loaded(tmp_path: Path, execution: dict, loaded: list[str]) -> None:
    job = build_reconstructable_job(__name__, step_start_job.__name__, reconstructor_working_directory=str(Path(__file__).parent))
    with DagsterInstance.local_temp(str(tmp_path)) as instance:
        result = execute_job(job, instance, run_config=execution)
        assert result.success
        metadata = instance.get_latest_materialization_event(what_a_step_starts_with.key).asset_materialization.metadata
    assert metadata["loaded"].value == loaded
    spawned = "torch" not in loaded
    assert (metadata["parent"].value == os.getpid()) == spawned  # spawned by this run's process, or forked by its forkserver


def test_two_sequence_partitions_at_once_under_the_multiprocess_executor(tiny_graph: TinyGraph, tmp_path: Path) -> None:
    """Two `dagster asset materialize` runs side by side on a persistent instance, each a process a step, over a copy of
    the session's tiny lake as built (its raw recordings and audio classifier; a tracking store of its own)."""
    lake, home, instance = tiny_graph.copy_as_built(tmp_path)
    keys = ["train-00-short", "test-01-short"]
    env = {**os.environ, "KEEPOFF_DATA_LAKE": str(lake), "DAGSTER_HOME": str(home)}
    selection = "traversal_terrain,fused_trajectory,terrain_labelled_trajectory,labelled_radar_shards"
    config = json.dumps(
        {
            "ops": {
                "fused_trajectory": {"config": {"ate_ratio_bound": 1.1}},
                "labelled_radar_shards": {"config": {"cart_width": 256}},
            }
        }
    )
    dagster = str(Path(sys.executable).parent / "dagster")
    runs = [
        subprocess.Popen(
            [
                dagster,
                "asset",
                "materialize",
                "-m",
                "keepoff_dagster.definitions",
                "--select",
                selection,
                "--partition",
                key,
                "--config-json",
                config,
            ],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for key in keys
    ]
    outputs = [run.communicate(timeout=600)[0] for run in runs]
    assert [run.returncode for run in runs] == [0, 0], outputs[0][-3000:] + outputs[1][-3000:]
    assert all("multiprocess executor" in out for out in outputs)
    assert instance.get_materialized_partitions(AssetKey("labelled_radar_shards")) == set(keys)
    instance.dispose()
