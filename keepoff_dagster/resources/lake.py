"""The data lake: a UPath root (local, s3://, memory://) and the IO managers that write under it.

Three IO managers: DataFrames as one Parquet file (`io_manager`), models as torch files
(`model_io_manager`), and dataset folders of Parquet shards (`dataset_io_manager`): the feature
sets, the labelled radar shards and the pseudo-labels, handed downstream as folder paths (local, or
UPaths on the lake's object store, which pyarrow reads through its filesystem).

On an object store (s3://, memory://) what a step writes with file tools (the simulator, the shard
writers, the route maps) is written into a cache folder of the process (`DataLake.local_path`), sent
to the lake (`publish`) and removed from the cache at once; what it reads is read through fsspec.
So a step keeps nothing on local disk, and a killed one leaves no partial folder that readers take
for complete: a published folder ends with `_SUCCESS`, its writer's last file just before.
"""

from __future__ import annotations

import atexit
import hashlib
import io
import os
import shutil
import tempfile
import uuid
from functools import cache
from pathlib import Path, PurePosixPath
from typing import Any

import pandas as pd
from dagster import ConfigurableIOManagerFactory, ConfigurableResource, InputContext, OutputContext, UPathIOManager
from pydantic import Field
from upath import UPath

from keepoff_dagster.formats.errors import BadDataError
from keepoff_dagster.formats.files import is_remote, replace_folder, write_bytes_atomic
from keepoff_dagster.formats.shards import COMPLETE, write_shards
from keepoff_dagster.resources.tables import parquet_metadata

DEFAULT_LAKE = "data_lake"
LAKE_ENV = "KEEPOFF_DATA_LAKE"
# The lake's layout, every place under its root named once (docs/data_lake.md).
RAW = "raw"  # the recordings: train/ and test/ sequence folders, terrain_audio/ sessions
ASSETS = "assets"  # what the IO managers write: assets/<asset>[/<partition>]<extension>
ROUTE_MAPS = (ASSETS, "route_map")  # the map server's layout, a folder a drive
CHECKPOINTS = "checkpoints"  # resumable training state, a folder a model, removed once it trained
LOGS = "logs"  # make demo's log
MLFLOW = "mlflow"  # the local tracking store: mlflow.db and artifacts/
DAGSTER_HOME = "dagster_home"  # a local lake's Dagster instance (make demo's and make ui's default)
STAGING = ".staging"  # datasets being written, moved into place whole


def default_lake_root() -> str:
    """`$KEEPOFF_DATA_LAKE`, else `./data_lake` made absolute (so every process agrees on it)."""
    root = os.environ.get(LAKE_ENV) or DEFAULT_LAKE
    return root if "://" in root else str(Path(root).resolve())


@cache
def process_cache() -> Path:
    """This process's cache folder for a remote lake's files, removed when the process ends (one a step under the
    multiprocess and k8s executors)."""
    folder = Path(tempfile.mkdtemp(prefix="keepoff-lake-cache-"))
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    return folder


def _upload_order(folder: Path) -> list[list[Path]]:
    """Batches of `folder`'s files to upload one after another: every file but the markers, then the markers, deepest
    first, a batch a depth. A marker is what a writer wrote last to mark its folder complete (sequence.json after a
    sequence's scans, audio and truth; route_map.yaml after the map's arrays): a folder's newest file, where it is newer
    than everything else beneath that folder. So a reader never sees a marker before what it marks."""
    newest: dict[Path, int] = {}  # each folder's newest modification time, anything beneath it
    rest: list[Path] = []
    markers: dict[int, list[Path]] = {}
    for root, folders, names in os.walk(folder, topdown=False):  # a folder after everything beneath it
        here = Path(root)
        times = {here / name: (here / name).stat().st_mtime_ns for name in names}
        beneath = [newest[here / name] for name in folders if here / name in newest]
        newest[here] = max([*times.values(), *beneath], default=-1)
        last = max(times, key=times.__getitem__, default=None)
        others = [t for path, t in times.items() if path != last] + beneath
        marker = last if last is not None and others and times[last] > max(others) else None
        if marker is not None:
            markers.setdefault(len(here.relative_to(folder).parts), []).append(marker)
        rest += sorted(path for path in times if path != marker)
    return [batch for batch in [rest, *(markers[depth] for depth in sorted(markers, reverse=True))] if batch]


class DataLake(ConfigurableResource):
    """Root of the data lake: raw recordings, asset files, the MLflow store and DAGSTER_HOME live under it."""

    root: str = Field(default_factory=default_lake_root, description="Local path or fsspec URL (s3://, memory://).")
    mirror: str = Field(
        "",
        description="Local folder for a non-local lake's files while tools that need a filesystem write or read them "
        "(default: a temporary folder of the process, removed when it ends)",
    )

    def path(self, *parts: str) -> UPath:
        return UPath(self.root).joinpath(*parts)

    @property
    def is_local(self) -> bool:
        return not is_remote(UPath(self.root))

    def local_path(self, *parts: str) -> Path:
        """A local path for `parts`, for tools that need a filesystem to write into (the simulator, pyarrow writers).

        In the lake itself when it is local; for a remote lake, in the cache (`mirror`, else the
        process's temporary folder): `publish` sends what was written there to the lake and clears it,
        `fetch` copies the lake's files there for tools outside a run (the CLI, the research scripts).
        """
        if self.is_local:
            return Path(self.path(*parts).path)
        base = Path(self.mirror) if self.mirror else process_cache()
        return base.joinpath(hashlib.sha1(self.root.encode()).hexdigest()[:12], *parts)

    def readable(self, *parts: str) -> UPath:
        """The lake's file or folder at `parts` for a reader: the UPath that fsspec reads from (for a local lake a
        local one, which is a `pathlib.Path` too)."""
        return UPath(self.local_path(*parts)) if self.is_local else self.path(*parts)

    def staging_folder(self, name: str) -> Path:
        """A new, empty local folder to write a dataset into before an IO manager moves it into place (a rename: it
        is on the lake's local filesystem)."""
        folder = self.local_path(STAGING, f"{name}-{uuid.uuid4().hex[:12]}")
        folder.mkdir(parents=True)
        return folder

    def dagster_home(self) -> Path:
        """The Dagster instance's folder of a local lake (`DAGSTER_HOME`'s default); a remote lake's instance is on
        PostgreSQL, its dagster.yaml local (docs/scale_out.md)."""
        return self.local_path(DAGSTER_HOME)

    def parts_of(self, path: UPath) -> tuple[str, ...]:
        """The parts of a path under the lake's root, e.g. ("assets", "gammatonegrams")."""
        return PurePosixPath(path.path).relative_to(PurePosixPath(self.path().path)).parts

    def remove(self, *parts: str) -> None:
        """Remove the lake's file or folder at `parts`, if there is one."""
        path = self.readable(*parts)
        if path.exists():
            path.fs.rm(path.path, recursive=True)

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

    def partition_folders(self, asset: str) -> dict[str, Path]:
        """A partitioned dataset asset's folders (the dataset IO manager's layout) by partition key, as local paths;
        {} when none was materialised. For scripts that read the lake outside a run (the route study)."""
        base = self.fetch(ASSETS, asset)
        if not base.is_dir():
            return {}
        return {folder.name: folder for folder in sorted(base.iterdir()) if folder.is_dir() and not folder.name.startswith(".")}

    def asset_file(self, asset: str, partition: str | None = None, extension: str = ".parquet") -> Path:
        """An asset's file as its IO manager lays it out (`assets/<asset>[/<partition>]<extension>`; ".pt" for
        models), as a local path (fetched from a remote lake). For the CLI, benchmarks and research scripts."""
        name = f"{partition or asset}{extension}"
        return self.fetch(ASSETS, asset, name) if partition else self.fetch(ASSETS, name)

    def shard_folders(self, split: str) -> list[Path]:
        """The labelled radar shard folders of one split (train, test) as the shards record it, in sequence order."""
        from keepoff_dagster.radar.shards import shard_split

        return [folder for folder in self.partition_folders("labelled_radar_shards").values() if shard_split(folder) == split]

    def publish(self, *parts: str) -> UPath:
        """Send the cache's file or folder at `parts` to a remote lake, replacing what was there, and remove it from the
        cache (local lakes: nothing to do).

        An object store has no rename, so a folder is replaced in an order a reader can trust: the old
        `_SUCCESS` goes first, then the old files; the new files go up (each a complete object or none),
        then each writer's last file (`_upload_order`), then a new `_SUCCESS`. A step killed on the way
        leaves a folder without `_SUCCESS`, which the dataset readers refuse as unfinished.
        """
        remote = self.path(*parts)
        if self.is_local:
            return remote
        local, fs = self.local_path(*parts), remote.fs
        if fs.exists(f"{remote.path}/{COMPLETE}"):
            fs.rm(f"{remote.path}/{COMPLETE}")
        if remote.exists():
            fs.rm(remote.path, recursive=True)
        if local.is_dir():
            for batch in _upload_order(local):
                fs.put([str(p) for p in batch], [f"{remote.path}/{p.relative_to(local).as_posix()}" for p in batch])
            fs.pipe(f"{remote.path}/{COMPLETE}", b"")
            shutil.rmtree(local)
        else:
            fs.put(str(local), remote.path)
            local.unlink()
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
        """The model, validated as the CLI validates a model file (config fields, shapes, finite weights)."""
        import torch

        artifact = torch.load(io.BytesIO(path.read_bytes()), weights_only=True, map_location="cpu")
        config = artifact.get("config", {}) if isinstance(artifact, dict) else {}
        if "unet" in config:
            from keepoff_dagster.segmentation.unet import validate_artifact
        elif "cnn" in config:
            from keepoff_dagster.audio.model import validate_artifact
        else:
            raise BadDataError(path, "not a keepoff model (no state_dict and unet or cnn config)")
        return validate_artifact(artifact, path)


class DatasetFolderIOManager(UPathIOManager):
    """Dataset folders: Parquet shards under `assets/<asset key>[/<partition>]`, read by pyarrow.dataset as one table.

    An asset returns a DataFrame (written here as shards of `rows_per_file` rows, from the asset's
    definition metadata, default 512), or the local folder it wrote its shards into (from
    `DataLake.staging_folder`, e.g. through the streaming ShardWriter), which is moved into place
    whole; None writes nothing (a partition with no dataset). Downstream assets get the folder's
    path (local, or the UPath on a remote lake, which `formats.shards.shard_dataset` reads through
    fsspec), or a dict of them, a partition each, when an unpartitioned asset reads a partitioned one.
    """

    def __init__(self, lake: DataLake) -> None:
        super().__init__(base_path=lake.path(ASSETS))
        self.lake = lake

    def dump_to_path(self, context: OutputContext, obj: pd.DataFrame | Path | None, path: UPath) -> None:
        parts = self.lake.parts_of(path)
        target = self.lake.local_path(*parts)
        if obj is None:  # no dataset for this partition: none left from before either
            shutil.rmtree(target, ignore_errors=True)
            remote = self.lake.path(*parts)
            if not self.lake.is_local and remote.exists():
                remote.fs.rm(remote.path, recursive=True)
            return
        if isinstance(obj, pd.DataFrame):
            rows = int((context.definition_metadata or {}).get("rows_per_file", 512))
            write_shards(obj, target, rows_per_file=rows)
        elif isinstance(obj, Path):
            if not obj.is_dir():
                raise FileNotFoundError(f"{context.asset_key.to_user_string()}: no dataset folder at {obj}")
            replace_folder(obj, target)
        else:
            raise TypeError(f"{context.asset_key.to_user_string()}: a dataset output is a DataFrame, a folder Path or None")
        context.add_output_metadata({"shard_files": len(list(target.glob("*.parquet")))})
        self.lake.publish(*parts)

    def load_from_path(self, context: InputContext, path: UPath) -> UPath:
        folder = self.lake.readable(*self.lake.parts_of(path))
        if not folder.is_dir():
            raise FileNotFoundError(f"{path}: no dataset folder here; materialise {context.asset_key.to_user_string()} first")
        return folder

    def load_partitions(self, context: InputContext) -> UPath | dict[str, UPath]:
        """One partition's folder for a partitioned reader; a dict, a partition each, for an unpartitioned one (even
        when there is only one partition, where UPathIOManager would hand over the folder alone)."""
        loaded = super().load_partitions(context)
        if context.has_partition_key or isinstance(loaded, dict):
            return loaded
        keys = context.asset_partition_keys
        return {keys[0]: loaded} if loaded is not None else {}

    def get_metadata(self, context: OutputContext, obj: pd.DataFrame | Path | None) -> dict[str, Any]:
        return {} if obj is not None else {"dataset": "none for this partition"}


class LakeParquetIOManager(ConfigurableIOManagerFactory):
    """ParquetIOManager writing `assets/<asset key>[/<partition>].parquet` under the lake."""

    lake: DataLake

    def create_io_manager(self, context: Any) -> ParquetIOManager:
        return ParquetIOManager(base_path=self.lake.path(ASSETS))


class LakeTorchIOManager(ConfigurableIOManagerFactory):
    """TorchModelIOManager writing `assets/<asset key>.pt` under the lake."""

    lake: DataLake

    def create_io_manager(self, context: Any) -> TorchModelIOManager:
        return TorchModelIOManager(base_path=self.lake.path(ASSETS))


class LakeDatasetIOManager(ConfigurableIOManagerFactory):
    """DatasetFolderIOManager writing dataset folders `assets/<asset key>[/<partition>]` under the lake."""

    lake: DataLake

    def create_io_manager(self, context: Any) -> DatasetFolderIOManager:
        return DatasetFolderIOManager(self.lake)
