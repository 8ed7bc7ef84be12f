"""Per-sequence assets under Dagster's multiprocess executor, from the command line as a deployment runs them."""

import json
import os
import subprocess
import sys
from pathlib import Path

from conftest import TinyGraph
from dagster import AssetKey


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
