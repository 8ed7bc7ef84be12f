"""Resources and IO managers: the lake on a non-local filesystem, torch models, MLflow tags, seeds."""

import uuid
from pathlib import Path

import mlflow
import numpy as np
import pandas as pd
import torch
from conftest import empty_tracking_store
from dagster import AssetExecutionContext, DagsterInstance, DynamicPartitionsDefinition, asset, materialize
from upath import UPath

from keepoff_dagster.formats.shards import read_shards, write_shards
from keepoff_dagster.resources import (
    Compute,
    DataLake,
    LakeDatasetIOManager,
    LakeParquetIOManager,
    LakeTorchIOManager,
    MlflowTracking,
)
from keepoff_dagster.segmentation.unet import UNet, UNetConfig, to_artifact


def test_lake_paths_follow_the_environment(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.setenv("KEEPOFF_DATA_LAKE", str(tmp_path / "elsewhere"))
    assert DataLake().root == str(tmp_path / "elsewhere")
    monkeypatch.delenv("KEEPOFF_DATA_LAKE")
    monkeypatch.chdir(tmp_path)
    assert DataLake().local_path("raw") == tmp_path / "data_lake" / "raw"
    assert not DataLake(root="memory://lake").is_local


def test_parquet_and_torch_io_managers_on_a_memory_lake() -> None:
    lake = DataLake(root=f"memory://lake-{uuid.uuid4().hex}")

    @asset
    def table() -> pd.DataFrame:
        return pd.DataFrame({"a": [1, 2, 3]})

    @asset(io_manager_key="model_io_manager")
    def model(table: pd.DataFrame) -> dict:  # a route model: the model IO manager validates what it loads
        return to_artifact(UNet(UNetConfig(depth=1, width=int(table["a"].sum()))), {"train_width": 8})

    @asset
    def reloaded(model: dict) -> pd.DataFrame:
        width = model["config"]["unet"]["width"]
        return pd.DataFrame({"out": [width], "rows": [model["state_dict"]["down.0.0.weight"].shape[0]]})

    resources = {"io_manager": LakeParquetIOManager(lake=lake), "model_io_manager": LakeTorchIOManager(lake=lake)}
    result = materialize([table, model, reloaded], resources=resources)
    assert result.success
    assert result.output_for_node("reloaded").to_dict("records") == [{"out": 6, "rows": 6}]
    assert lake.path("assets", "table.parquet").exists() and lake.path("assets", "model.pt").exists()
    assert not [p for p in lake.path("assets").iterdir() if p.name.startswith(".")]  # no temporaries left


def test_dataset_folders_on_a_memory_lake_are_read_where_they_lie(tmp_path: Path) -> None:
    """DataFrames and streamed folders go into the lake as shard folders, their cache copies removed; readers get the
    lake's folders (read through fsspec), one per partition or a dict of them where an unpartitioned asset reads every
    partition (even when there is only one)."""
    lake = DataLake(root=f"memory://lake-{uuid.uuid4().hex}", mirror=str(tmp_path / "mirror"))
    parts = DynamicPartitionsDefinition(name="drive")

    @asset(io_manager_key="dataset_io_manager", partitions_def=parts, metadata={"rows_per_file": 2})
    def rows(context: AssetExecutionContext) -> pd.DataFrame:
        return pd.DataFrame({"drive": [context.partition_key] * 5, "k": range(5)})

    @asset(io_manager_key="dataset_io_manager", partitions_def=parts)
    def streamed(context: AssetExecutionContext, rows: UPath) -> Path:
        assert rows.protocol == "memory"
        folder = lake.staging_folder("streamed")
        write_shards(read_shards(rows).assign(k=lambda f: f["k"] * 10), folder)
        return folder

    @asset
    def summed(streamed: dict[str, UPath]) -> pd.DataFrame:
        return pd.DataFrame({"drive": list(streamed), "total": [int(read_shards(f)["k"].sum()) for f in streamed.values()]})

    resources = {"io_manager": LakeParquetIOManager(lake=lake), "dataset_io_manager": LakeDatasetIOManager(lake=lake)}
    with DagsterInstance.ephemeral() as instance:
        instance.add_dynamic_partitions("drive", ["a"])
        first = materialize([rows, streamed], partition_key="a", resources=resources, instance=instance)
        assert first.success
        assert first.asset_materializations_for_node("rows")[0].metadata["shard_files"].value == 3
        single = materialize([rows, streamed, summed], selection=[summed], resources=resources, instance=instance)
        assert single.output_for_node("summed").to_dict("records") == [{"drive": "a", "total": 100}]
        instance.add_dynamic_partitions("drive", ["b"])
        assert materialize([rows, streamed], partition_key="b", resources=resources, instance=instance).success
        both = materialize([rows, streamed, summed], selection=[summed], resources=resources, instance=instance)
        assert both.output_for_node("summed")["drive"].tolist() == ["a", "b"]
    assert len(list(lake.path("assets", "rows", "a").glob("part-*.parquet"))) == 3  # rows_per_file from the metadata
    assert sorted(p.name for p in lake.path("assets", "streamed", "b").iterdir()) == ["_SUCCESS", "part-0.parquet"]
    assert [p for p in (tmp_path / "mirror").rglob("*") if p.is_file()] == []  # the cache holds nothing


def test_mlflow_runs_are_tagged_with_run_asset_and_partition(tmp_path: Path) -> None:
    lake = DataLake(root=str(tmp_path / "lake"))
    tracking = MlflowTracking(lake=lake)
    assert tracking.resolved_tracking_uri() == f"sqlite:///{tmp_path / 'lake' / 'mlflow' / 'mlflow.db'}"
    empty_tracking_store(tmp_path / "lake")

    @asset
    def tracked(context: AssetExecutionContext, mlflow_tracking: MlflowTracking) -> None:
        with mlflow_tracking.start_run(context) as run:
            mlflow.log_metric("score", 0.5)
            context.add_output_metadata({"mlflow_run": mlflow_tracking.run_link(run)})

    with DagsterInstance.ephemeral() as instance:
        result = materialize([tracked], resources={"mlflow_tracking": tracking}, instance=instance)
        assert result.success
        client = mlflow.MlflowClient(tracking.resolved_tracking_uri())
        (run,) = client.search_runs([tracking.experiment_id()])
        assert run.data.tags["dagster.run_id"] == result.run_id
        assert run.data.tags["dagster.asset_key"] == "tracked"
        assert run.data.metrics["score"] == 0.5
        assert run.info.artifact_uri.startswith((tmp_path / "lake" / "mlflow" / "artifacts").as_uri())
        link = result.asset_materializations_for_node("tracked")[0].metadata["mlflow_run"].value
        assert link.endswith(run.info.run_id) and link.startswith("http://127.0.0.1:")  # make mlflow's UI
        assert "dagster.partition" not in run.data.tags  # an unpartitioned asset: no empty partition tag
        assert run.info.run_name == f"tracked vunversioned {result.run_id[:8]}"  # reruns are told apart
        experiment = client.get_experiment(tracking.experiment_id())
        assert experiment.tags["mlflow.note.content"].startswith("keepoff: permissible driving routes")
    ui = MlflowTracking(lake=DataLake(root=str(tmp_path / "lake")), ui_url="http://127.0.0.1:5123")
    assert ui.run_link(run).startswith("http://127.0.0.1:5123/#/experiments/")  # the link follows the configured UI
    served = MlflowTracking(lake=DataLake(root="s3://bucket/lake"), tracking_uri="http://mlflow.cluster:5000/")
    assert served.run_link(run).startswith("http://mlflow.cluster:5000/#/experiments/")  # else the tracking server's


def test_compute_seeds_are_reproducible() -> None:
    compute = Compute(seed=7, threads=1)
    assert compute.torch_device() == torch.device("cpu") and torch.get_num_threads() == 1
    assert np.array_equal(compute.rng(3).random(4), Compute(seed=7).rng(3).random(4))
    assert not np.array_equal(compute.rng(3).random(4), compute.rng(4).random(4))
    in_memory = DataLake(root="memory://x").path("a")  # a lake on any fsspec protocol: its paths are UPaths there
    assert isinstance(in_memory, UPath) and in_memory.protocol == "memory" and in_memory.parts[-2:] == ("x", "a")


def test_a_sqlite_tracking_uri_keeps_its_artifacts_beside_the_database(tmp_path: Path) -> None:
    """Not in MLflow's default ./mlruns, which would be wherever the process happens to run."""
    lake = DataLake(root=str(tmp_path / "lake"))
    tracking = MlflowTracking(lake=lake, tracking_uri=f"sqlite:///{tmp_path / 'store' / 'mlflow.db'}")
    assert tracking.artifact_location() == (tmp_path / "store" / "artifacts").as_uri()
    assert MlflowTracking(lake=lake, tracking_uri="http://mlflow.example:5000").artifact_location() == ""
