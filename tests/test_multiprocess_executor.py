"""Per-sequence assets under Dagster's multiprocess executor, from the command line as a deployment runs them."""

import json
import os
import subprocess
import sys
import time
from contextlib import ExitStack
from pathlib import Path
from unittest import mock

import pytest
from conftest import TinyGraph
from dagster import (
    AssetKey,
    DagsterInstance,
    Definitions,
    ExecutorDefinition,
    InitExecutorContext,
    JobDefinition,
    asset,
    build_reconstructable_job,
    define_asset_job,
)

from keepoff_dagster.definitions import STEP_PRELOAD, forkserver_multiprocess_executor

HERE = Path(__file__).parent


def _children(parents: set[int]) -> dict[int, str]:
    """The live processes whose parent is one of `parents`: their command lines, by pid."""
    found = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()  # after "pid (name)": state, ppid, ...
            if int(fields[1]) in parents:
                found[int(stat.parent.name)] = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError, IndexError):  # a process that ended meanwhile
            continue
    return found


def test_two_sequence_partitions_at_once_under_the_multiprocess_executor(tiny_graph: TinyGraph, tmp_path: Path) -> None:
    """Two `dagster asset materialize` runs side by side on a persistent instance, each a process a step, over a copy of
    the session's tiny lake as built (its raw recordings and audio classifier; a tracking store of its own). Each run's
    steps fork from one forkserver that preloaded `STEP_PRELOAD`: no step is spawned as a fresh Python."""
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
    command = [str(Path(sys.executable).parent / "dagster"), "asset", "materialize", "-m", "keepoff_dagster.definitions"]
    logs = [tmp_path / f"{key}.log" for key in keys]
    children: dict[int, str] = {}  # every process the runs started, seen while they ran
    with ExitStack() as stack:
        runs = [
            subprocess.Popen(
                [*command, "--select", selection, "--partition", key, "--config-json", config],
                env=env,
                stdout=stack.enter_context(log.open("w")),
                stderr=subprocess.STDOUT,
            )
            for key, log in zip(keys, logs, strict=True)
        ]
        stack.callback(lambda: [run.kill() for run in runs if run.poll() is None])  # a run left by a failed assertion
        deadline = time.monotonic() + 600
        while any(run.poll() is None for run in runs):
            assert time.monotonic() < deadline, "the runs did not end in 10 minutes"
            children |= _children({run.pid for run in runs})
            time.sleep(0.2)
    outputs = [log.read_text() for log in logs]
    assert [run.returncode for run in runs] == [0, 0], outputs[0][-3000:] + outputs[1][-3000:]
    assert all("multiprocess executor" in out for out in outputs)
    assert instance.get_materialized_partitions(AssetKey("labelled_radar_shards")) == set(keys)
    instance.dispose()

    forkservers = [line for line in children.values() if "multiprocessing.forkserver import main" in line]
    assert len(forkservers) == 2 and all(repr(module) in line for line in forkservers for module in STEP_PRELOAD)
    assert not [line for line in children.values() if "spawn_main" in line]  # a step spawned would be listed


@asset
def one_step() -> None:
    """A step for a job to be made of."""


def one_step_job() -> JobDefinition:
    """A job to hand the executor (it resolves the job it is given)."""
    return Definitions(assets=[one_step], jobs=[define_asset_job("one_step_job")]).resolve_job_def("one_step_job")


@pytest.mark.parametrize(
    ("run_config", "start_method"),
    [
        ({}, {"forkserver": {"preload_modules": list(STEP_PRELOAD)}}),
        ({"start_method": {"spawn": {}}}, {"spawn": {}}),
        ({"start_method": {"forkserver": {}}, "max_concurrent": 2}, {"forkserver": {}}),
    ],
    ids=["none named: the preloading forkserver", "spawn named", "a forkserver named without preloads"],
)
def test_the_executor_hands_dagster_its_forkserver_unless_the_run_config_names_a_start_method(
    run_config: dict, start_method: dict
) -> None:
    """What `forkserver_multiprocess_executor` hands Dagster's own multiprocess executor: its start method only where
    the run config names none, the rest of the run config as given."""
    handed = []
    ours = forkserver_multiprocess_executor.executor_creation_fn  # before Dagster's is stood in for
    context = InitExecutorContext(
        job=build_reconstructable_job(__name__, one_step_job.__name__, reconstructor_working_directory=str(HERE)),
        executor_def=forkserver_multiprocess_executor,
        executor_config=run_config,
        instance=DagsterInstance.ephemeral(),
    )
    with mock.patch.object(ExecutorDefinition, "executor_creation_fn", new_callable=mock.PropertyMock) as dagsters:
        dagsters.return_value = lambda given: handed.append(given.executor_config)
        ours(context)
    assert handed == [{**run_config, "start_method": start_method}]
