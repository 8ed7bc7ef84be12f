"""Labelled radar shards: one Parquet row a scan, images as PNG bytes, zstd, at most about 128 MB a file.

Schema (docs/formats.md section 8): sequence_id, split (train or test), timestamp (us, first azimuth), range_mode,
x, y, yaw (the radar's pose at the first azimuth: metres east and north of the sequence origin,
radians counter-clockwise from east), pose_sigma_m, range_resolution_m, cart_resolution_m,
cart_width, scan_png (8-bit Cartesian power), label_png (weak labels: 1 route, 0 not, 255
unknown), hand_label_png (the hand-labelled mask, null where there is none: evaluation only),
undriven_png (1 on paths the vehicle never drove: simulator truth, evaluation only, else null),
route_pixels, non_route_pixels.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from keepoff_dagster.formats.cartesian import CartesianConfig
from keepoff_dagster.formats.files import replace_folder
from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE
from keepoff_dagster.formats.png import encode_image
from keepoff_dagster.formats.shards import shard_dataset
from keepoff_dagster.radar.scans import LabelledScan

MAX_SHARD_BYTES = 128 * 1024 * 1024
SCHEMA = pa.schema(
    [
        ("sequence_id", pa.string()),
        ("split", pa.string()),
        ("timestamp", pa.int64()),
        ("range_mode", pa.string()),
        ("x", pa.float64()),
        ("y", pa.float64()),
        ("yaw", pa.float64()),
        ("pose_sigma_m", pa.float64()),
        ("range_resolution_m", pa.float64()),
        ("cart_resolution_m", pa.float64()),
        ("cart_width", pa.int32()),
        ("scan_png", pa.binary()),
        ("label_png", pa.binary()),
        ("hand_label_png", pa.binary()),
        ("undriven_png", pa.binary()),
        ("route_pixels", pa.int32()),
        ("non_route_pixels", pa.int32()),
    ]
)


def png_bytes(image: np.ndarray) -> bytes:
    """An 8-bit single-channel image as PNG bytes (lossless; what cv2.imdecode or PIL read back)."""
    return encode_image(np.asarray(image, dtype=np.uint8), "an image")


def png_image(data: bytes) -> np.ndarray:
    """Inverse of png_bytes: uint8 [H, W]."""
    return cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)


def shard_row(
    scan: LabelledScan, sequence_id: str, split: str, range_mode: str, range_resolution_m: float, cart_resolution_m: float
) -> dict:
    """One labelled scan of a sequence of the `split` (train or test) as a shard row."""
    return {
        "sequence_id": sequence_id,
        "split": split,
        "timestamp": scan.timestamp_us,
        "range_mode": range_mode,
        "x": scan.pose[0],
        "y": scan.pose[1],
        "yaw": scan.pose[2],
        "pose_sigma_m": scan.pose_sigma_m,
        "range_resolution_m": range_resolution_m,
        "cart_resolution_m": cart_resolution_m,
        "cart_width": scan.image.shape[0],
        "scan_png": png_bytes(scan.image),
        "label_png": png_bytes(scan.labels),
        "hand_label_png": None if scan.hand_labels is None else png_bytes(scan.hand_labels),
        "undriven_png": None if scan.undriven is None else png_bytes(scan.undriven),
        "route_pixels": int((scan.labels == ROUTE).sum()),
        "non_route_pixels": int((scan.labels == NOT_ROUTE).sum()),
    }


class ShardWriter:
    """Streams rows into part-NNNNN.parquet files of at most about `max_bytes`, in a staging folder renamed on success.

    Rows are buffered into row groups of `group_rows`; a new file starts once the current one
    would pass `max_bytes` (estimated from the PNG bytes, which dominate). Memory stays at one group.
    """

    def __init__(self, folder: str | Path, max_bytes: int = MAX_SHARD_BYTES, group_rows: int = 32) -> None:
        self.folder = Path(folder)
        self.staging = self.folder.with_name(f".{self.folder.name}.staging")
        self.max_bytes, self.group_rows = max_bytes, group_rows
        self._rows: list[dict] = []
        self._writer: pq.ParquetWriter | None = None
        self._file_bytes = 0
        self.files: list[Path] = []
        self.rows = 0

    def __enter__(self) -> ShardWriter:
        shutil.rmtree(self.staging, ignore_errors=True)
        self.staging.mkdir(parents=True)
        return self

    def add(self, row: dict) -> None:
        self._rows.append(row)
        if len(self._rows) >= self.group_rows:
            self._flush()

    def _flush(self) -> None:
        if not self._rows:
            return
        table = pa.Table.from_pylist(self._rows, schema=SCHEMA)
        size = sum(len(r[c] or b"") for r in self._rows for c in ("scan_png", "label_png", "hand_label_png", "undriven_png"))
        if self._writer is not None and self._file_bytes + size > self.max_bytes:
            self._writer.close()
            self._writer = None
        if self._writer is None:
            path = self.staging / f"part-{len(self.files):05d}.parquet"
            self._writer, self._file_bytes = pq.ParquetWriter(path, SCHEMA, compression="zstd"), 0
            self.files.append(self.folder / path.name)
        self._writer.write_table(table)
        self._file_bytes += size
        self.rows += len(self._rows)
        self._rows = []

    def __exit__(self, kind: type[BaseException] | None, *_: object) -> None:
        if kind is None:
            self._flush()
        if self._writer is not None:
            self._writer.close()
        if kind is not None or not self.rows:
            shutil.rmtree(self.staging, ignore_errors=True)
            if kind is None:
                raise ValueError(f"no labelled scans to write to {self.folder}")
            return
        replace_folder(self.staging, self.folder)


def shard_geometry(folder: str | Path) -> CartesianConfig:
    """The Cartesian geometry a sequence's shards were labelled at (its width, and its range mode's resolution)."""
    table = shard_dataset(folder).head(1, columns=["range_mode", "cart_width", "cart_resolution_m"])
    if table.num_rows == 0:
        raise ValueError(f"no labelled scans in {folder}")
    row = table.to_pylist()[0]
    return CartesianConfig(int(row["cart_width"]), {row["range_mode"]: float(row["cart_resolution_m"])})


def shard_split(folder: str | Path) -> str:
    """The split (train or test) of the sequence a shard folder holds."""
    table = shard_dataset(folder).head(1, columns=["split"])
    if table.num_rows == 0:
        raise ValueError(f"no labelled scans in {folder}")
    return str(table.column("split")[0].as_py())
