"""Parquet shards: a folder of zstd Parquet files that pyarrow.dataset reads as one table.

Written into a temporary sibling folder and renamed into place, so readers never see half a set; on an object store,
which has no rename, a folder is complete once its `_SUCCESS` object, written last, is there (see `DataLake.publish`).
Arrays are stored as raw little-endian bytes with their dtype and shape in columns beside them.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds

from keepoff_dagster.formats.errors import BadDataError
from keepoff_dagster.formats.files import is_remote, replace_folder, source

COMPLETE = "_SUCCESS"  # the object a folder published to an object store ends with (pyarrow skips names starting "_")


def write_shards(frame: pd.DataFrame, folder: str | Path, rows_per_file: int = 512) -> list[Path]:
    """Write `frame` as part-*.parquet files (at most `rows_per_file` rows each) under `folder`, atomically."""
    folder = Path(folder)
    staging = folder.with_name(f".{folder.name}.staging")
    shutil.rmtree(staging, ignore_errors=True)
    ds.write_dataset(
        pa.Table.from_pandas(frame, preserve_index=False),
        staging,
        format="parquet",
        basename_template="part-{i}.parquet",
        max_rows_per_file=rows_per_file,
        max_rows_per_group=rows_per_file,
        file_options=ds.ParquetFileFormat().make_write_options(compression="zstd"),
    )
    replace_folder(staging, folder)
    return sorted(folder.glob("part-*.parquet"))


def shard_dataset(*folders: str | Path) -> ds.Dataset:
    """One pyarrow dataset over the Parquet files of shard folders: local ones, or a lake's on an object store read
    through its filesystem a file at a time, never downloaded whole. A remote folder without `_SUCCESS` is refused:
    its writer did not finish, and its files may be a part of the set."""
    files = []
    for folder in map(source, folders):
        if is_remote(folder):
            folder.fs.invalidate_cache(folder.path)  # a listing this process cached may predate another's publish
            if not (folder / COMPLETE).exists():
                raise BadDataError(folder, f"an unfinished dataset folder (no {COMPLETE}): its writer stopped before the end")
        files += sorted(folder.glob("*.parquet"), key=lambda p: p.name)
    if not files or not is_remote(files[0]):
        return ds.dataset([str(p) for p in files], format="parquet")
    return ds.dataset([p.path for p in files], format="parquet", filesystem=files[0].fs)


def read_shards(folder: str | Path, columns: list[str] | None = None) -> pd.DataFrame:
    return shard_dataset(folder).to_table(columns=columns).to_pandas()


def encode_arrays(arrays: np.ndarray, dtype: str) -> list[bytes]:
    """One bytes value a leading index: arrays[i] as little-endian `dtype`."""
    cast = np.ascontiguousarray(arrays, dtype=np.dtype(dtype).newbyteorder("<"))
    return [row.tobytes() for row in cast]


def decode_arrays(values: pd.Series, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    """Inverse of encode_arrays: [n, *shape] float32 (or the stored dtype for integers)."""
    flat = np.frombuffer(b"".join(values.tolist()), dtype=np.dtype(dtype).newbyteorder("<"))
    out = flat.reshape(len(values), *shape)
    return out.astype(np.float32) if np.dtype(dtype).kind == "f" else out
