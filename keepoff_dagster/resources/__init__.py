"""Dagster resources and IO managers: the data lake, MLflow tracking and compute settings."""

from keepoff_dagster.resources.compute import Compute
from keepoff_dagster.resources.lake import (
    DataLake,
    DatasetFolderIOManager,
    LakeDatasetIOManager,
    LakeParquetIOManager,
    LakeTorchIOManager,
    ParquetIOManager,
    TorchModelIOManager,
    default_lake_root,
)
from keepoff_dagster.resources.mlflow import MlflowTracking

__all__ = [
    "Compute",
    "DataLake",
    "DatasetFolderIOManager",
    "LakeDatasetIOManager",
    "LakeParquetIOManager",
    "LakeTorchIOManager",
    "MlflowTracking",
    "ParquetIOManager",
    "TorchModelIOManager",
    "default_lake_root",
]
