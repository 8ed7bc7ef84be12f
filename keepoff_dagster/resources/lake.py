"""The data lake: a UPath root (local, s3://, memory://) and the IO managers that write under it."""

from __future__ import annotations

import hashlib
import io
import os
import tempfile
from pathlib import Path
from typing import Any

import pandas as pd
from dagster import ConfigurableIOManagerFactory, ConfigurableResource, InputContext, OutputContext, UPathIOManager
from pydantic import Field
from upath import UPath

from keepoff_dagster.formats.files import write_bytes_atomic
from keepoff_dagster.resources.tables import parquet_metadata

DEFAULT_LAKE = "data_lake"
LAKE_ENV = "KEEPOFF_DATA_LAKE"


def default_lake_root() -> str:
    """`$KEEPOFF_DATA_LAKE`, else `./data_lake` made absolute (so every process agrees on it)."""
    root = os.environ.get(LAKE_ENV) or DEFAULT_LAKE
    return root if "://" in root else str(Path(root).resolve())


class DataLake(ConfigurableResource):
    """Root of the data lake: raw recordings, asset files, the MLflow store and DAGSTER_HOME live under it."""

    root: str = Field(default_factory=default_lake_root, description="Local path or fsspec URL (s3://, memory://).")
    mirror: str = Field(
        "", description="Local folder mirroring a non-local lake's files for the tools that need a filesystem (default: temp)"
    )

    def path(self, *parts: str) -> UPath:
        return UPath(self.root).joinpath(*parts)

    @property
    def is_local(self) -> bool:
        return UPath(self.root).protocol in ("", "file", "local")

    def local_path(self, *parts: str) -> Path:
        """A local path for `parts`, for tools that need a filesystem (the sensor readers, pyarrow writers, SQLite).

        In the lake itself when it is local; for a remote lake, in the local mirror: `fetch` fills it
        from the lake, `publish` sends what was written there to the lake.
        """
        if self.is_local:
            return Path(self.path(*parts).path)
        base = Path(self.mirror) if self.mirror else Path(tempfile.gettempdir()) / "keepoff-lake-mirror"
        return base.joinpath(hashlib.sha1(self.root.encode()).hexdigest()[:12], *parts)

    def fetch(self, *parts: str) -> Path:
        """The lake's file or folder at `parts` as a local path (for a remote lake, downloaded over the mirror's copy).

        Files are overwritten in place rather than the folder replaced, so that a reader in another
        process never finds the folder missing; files deleted from the lake stay in the mirror.
        """
        local = self.local_path(*parts)
        remote = self.path(*parts)
        if not self.is_local and remote.exists():
            if remote.is_dir():
                local.mkdir(parents=True, exist_ok=True)
                remote.fs.get(remote.path.rstrip("/") + "/", str(local) + "/", recursive=True)
            else:
                local.parent.mkdir(parents=True, exist_ok=True)
                remote.fs.get(remote.path, str(local))
        return local

    def publish(self, *parts: str) -> UPath:
        """Send the mirror's file or folder at `parts` to a remote lake, replacing what was there (local lakes: nothing to do)."""
        remote = self.path(*parts)
        if not self.is_local:
            local = self.local_path(*parts)
            if remote.exists():
                remote.fs.rm(remote.path, recursive=True)
            if local.is_dir():
                remote.fs.put(str(local) + "/", remote.path.rstrip("/") + "/", recursive=True)
            else:
                remote.fs.put(str(local), remote.path)
        return remote


class ParquetIOManager(UPathIOManager):
    """pandas DataFrames as zstd Parquet files, one per asset (or per partition)."""

    extension = ".parquet"

    def dump_to_path(self, context: OutputContext, obj: pd.DataFrame, path: UPath) -> None:
        buffer = io.BytesIO()
        obj.to_parquet(buffer, compression="zstd", index=False)
        write_bytes_atomic(path, buffer.getvalue())
        context.add_output_metadata(parquet_metadata(obj, len(obj)))  # the asset's Columns view and row count

    def load_from_path(self, context: InputContext, path: UPath) -> pd.DataFrame:
        with path.open("rb") as handle:
            return pd.read_parquet(handle)


class TorchModelIOManager(UPathIOManager):
    """Models as {"state_dict": ..., "config": {...}} torch files, loaded with weights_only=True."""

    extension = ".pt"

    def dump_to_path(self, context: OutputContext, obj: dict[str, Any], path: UPath) -> None:
        import torch

        if set(obj) != {"state_dict", "config"}:
            raise TypeError(f"{context.asset_key.to_user_string()}: a model output is a dict with keys state_dict and config")
        buffer = io.BytesIO()
        torch.save(obj, buffer)
        write_bytes_atomic(path, buffer.getvalue())

    def load_from_path(self, context: InputContext, path: UPath) -> dict[str, Any]:
        import torch

        return torch.load(io.BytesIO(path.read_bytes()), weights_only=True, map_location="cpu")


class LakeParquetIOManager(ConfigurableIOManagerFactory):
    """ParquetIOManager writing `assets/<asset key>[/<partition>].parquet` under the lake."""

    lake: DataLake

    def create_io_manager(self, context: Any) -> ParquetIOManager:
        return ParquetIOManager(base_path=self.lake.path("assets"))


class LakeTorchIOManager(ConfigurableIOManagerFactory):
    """TorchModelIOManager writing `assets/<asset key>.pt` under the lake."""

    lake: DataLake

    def create_io_manager(self, context: Any) -> TorchModelIOManager:
        return TorchModelIOManager(base_path=self.lake.path("assets"))
