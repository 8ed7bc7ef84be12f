"""Parquet shards: a folder of zstd Parquet files that pyarrow.dataset reads as one table.

Written into a temporary sibling folder and renamed into place, so readers never see half a set.
Arrays are stored as raw little-endian bytes with their dtype and shape in columns beside them.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds

from keepoff_dagster.formats.files import replace_folder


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


def read_shards(folder: str | Path, columns: list[str] | None = None) -> pd.DataFrame:
    return ds.dataset(Path(folder), format="parquet").to_table(columns=columns).to_pandas()


def encode_arrays(arrays: np.ndarray, dtype: str) -> list[bytes]:
    """One bytes value a leading index: arrays[i] as little-endian `dtype`."""
    cast = np.ascontiguousarray(arrays, dtype=np.dtype(dtype).newbyteorder("<"))
    return [row.tobytes() for row in cast]


def decode_arrays(values: pd.Series, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    """Inverse of encode_arrays: [n, *shape] float32 (or the stored dtype for integers)."""
    flat = np.frombuffer(b"".join(values.tolist()), dtype=np.dtype(dtype).newbyteorder("<"))
    out = flat.reshape(len(values), *shape)
    return out.astype(np.float32) if np.dtype(dtype).kind == "f" else out
