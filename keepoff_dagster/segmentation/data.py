"""Labelled radar shards as training arrays at the training geometry (no torch here)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE, UNKNOWN


@dataclass(frozen=True)
class ScanSet:
    """Scans of one or more sequences at the training width: uint8 images, weak labels, hand labels, never-driven paths,
    and where each scan lies (its pixel size and the radar pose its frame is drawn in)."""

    sequence_ids: np.ndarray
    timestamps: np.ndarray
    range_modes: np.ndarray
    images: np.ndarray  # [n, W, W] uint8 Cartesian power
    labels: np.ndarray  # [n, W, W] uint8 weak labels
    hand_labels: np.ndarray | None  # [n, W, W] uint8, or None when any scan lacks them
    undriven: np.ndarray | None  # [n, W, W] uint8 1 on never-driven paths, or None
    resolutions: np.ndarray | None = None  # [n] metres a pixel at this width (the range bands need it)
    poses: np.ndarray | None = None  # [n, 3] the radar's (x east, y north, yaw) at the first azimuth: each scan's frame

    def __len__(self) -> int:
        return len(self.timestamps)

    def select(self, which: np.ndarray) -> ScanSet:
        """The scans a boolean or index array picks (every per-scan array sliced alike)."""
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        return ScanSet(**{name: None if v is None else v[which] for name, v in values.items()})

    def leading(self, share: float) -> ScanSet:
        """Each sequence's first `share` of its scans in time order (at least one): a shorter drive over the same
        ground, so a study can weigh more drives against more scans at the same count."""
        if not 0 < share <= 1:
            raise ValueError(f"a share of each drive's scans is in (0, 1], not {share}")
        keep = np.zeros(len(self), bool)
        for sequence in np.unique(self.sequence_ids):
            scans = np.flatnonzero(self.sequence_ids == sequence)
            ordered = scans[np.argsort(self.timestamps[scans], kind="stable")]
            keep[ordered[: max(1, round(share * len(scans)))]] = True
        return self.select(keep)

    @staticmethod
    def joined(sets: Sequence[ScanSet], prefixes: Sequence[str]) -> ScanSet:
        """The scans of several sets, in order, each set's sequence ids prefixed (two parks both have a train-00);
        an optional array stays only where every set has it. The widths must match."""
        widths = {s.images.shape[-1] for s in sets}
        if len(widths) > 1:
            raise ValueError(f"scan sets of widths {sorted(widths)} cannot be joined")
        named = zip(sets, prefixes, strict=True)
        values = {"sequence_ids": np.concatenate([np.char.add(f"{prefix}/", s.sequence_ids.astype(str)) for s, prefix in named])}
        for name in (f.name for f in fields(ScanSet) if f.name != "sequence_ids"):
            parts = [getattr(s, name) for s in sets]
            values[name] = None if any(v is None for v in parts) else np.concatenate(parts)
        return ScanSet(**values)


def _planes(mask: np.ndarray, factor: int) -> list[np.ndarray]:
    """A square mask's factor x factor strided planes [w, w] (w = its width // factor): plane (i, j) holds pixel (i, j)
    of every block. Elementwise operations over them reduce the blocks several times faster than a reduction over a
    [w, factor, w, factor] view's strided axes."""
    w = mask.shape[0] // factor
    return [mask[i : w * factor : factor, j : w * factor : factor] for i in range(factor) for j in range(factor)]


def _counts(mask: np.ndarray, value: int, factor: int) -> np.ndarray:
    """How many pixels of each factor x factor block of `mask` are `value` (int64 [w, w])."""
    total = np.zeros([mask.shape[0] // factor] * 2, np.int64)
    for plane in _planes(mask, factor):
        total += plane == value
    return total


def reduce_labels(mask: np.ndarray, factor: int) -> np.ndarray:
    """Weak labels at 1/factor the width: a block takes the one label its pixels carry; conflicting or empty blocks are 255."""
    if factor == 1:
        return mask
    route, other = _counts(mask, ROUTE, factor) > 0, _counts(mask, NOT_ROUTE, factor) > 0
    out = np.full(route.shape, UNKNOWN, np.uint8)
    out[route & ~other], out[other & ~route] = ROUTE, NOT_ROUTE
    return out


def reduce_truth(mask: np.ndarray, factor: int) -> np.ndarray:
    """A true mask at 1/factor the width by majority of the known pixels of a block (ties: not route; none known: 255)."""
    if factor == 1:
        return mask
    route, other = _counts(mask, ROUTE, factor), _counts(mask, NOT_ROUTE, factor)
    out = np.where(route > other, ROUTE, NOT_ROUTE).astype(np.uint8)
    out[route + other == 0] = UNKNOWN
    return out


def reduce_any(mask: np.ndarray, factor: int) -> np.ndarray:
    """A 0/1 mask at 1/factor the width: 1 where any pixel of the block is 1 (the block's largest value)."""
    if factor == 1:
        return mask
    planes = _planes(mask, factor)
    out = planes[0].copy()
    for plane in planes[1:]:
        np.maximum(out, plane, out=out)
    return out


def reduce_image(image: np.ndarray, factor: int) -> np.ndarray:
    return image if factor == 1 else cv2.resize(image, (image.shape[1] // factor,) * 2, interpolation=cv2.INTER_AREA)


def load_scans(folders: list[Path], width: int | None) -> ScanSet:
    """Every scan of the shard folders, reduced to `width` pixels across (an integer factor of the stored width;
    None: the stored width, which must then be the same for every scan)."""
    columns = [
        "sequence_id",
        "timestamp",
        "range_mode",
        "cart_width",
        "cart_resolution_m",
        "x",
        "y",
        "yaw",
        "scan_png",
        "label_png",
        "hand_label_png",
        "undriven_png",
    ]
    # the shards' readers (pyarrow, pandas: 80 MiB and 0.4 s) imported here, not by every user of `normalise`
    from keepoff_dagster.formats.shards import shard_dataset
    from keepoff_dagster.radar.shards import png_image

    dataset = shard_dataset(*folders)
    table = dataset.to_table(columns=columns).to_pandas() if dataset.files else None
    if table is None or table.empty:
        raise ValueError(f"no labelled scans in {', '.join(map(str, folders))}")
    table = table.sort_values(["sequence_id", "timestamp"]).reset_index(drop=True)
    if width is None:
        widths = sorted(set(table["cart_width"]))
        if len(widths) > 1:
            raise ValueError(f"scans of several stored widths {widths} in {', '.join(map(str, folders))}: give a width")
        width = int(widths[0])
    factors = table["cart_width"] // width
    if ((factors * width) != table["cart_width"]).any() or (factors < 1).any():
        raise ValueError(f"training width {width} does not divide the stored widths {sorted(set(table['cart_width']))}")

    def stack(column: str, reduce) -> np.ndarray | None:
        if table[column].isna().any():
            return None
        return np.stack([reduce(png_image(v), int(f)) for v, f in zip(table[column], factors, strict=True)])

    return ScanSet(
        table["sequence_id"].to_numpy(),
        table["timestamp"].to_numpy(),
        table["range_mode"].to_numpy(),
        stack("scan_png", reduce_image),
        stack("label_png", reduce_labels),
        stack("hand_label_png", reduce_truth),
        stack("undriven_png", reduce_any),
        (table["cart_resolution_m"] * factors).to_numpy(np.float64),
        table[["x", "y", "yaw"]].to_numpy(np.float64),
    )


BACKGROUND_SIGMA = 0.1  # of the scan width: 10 m over the 100 m of a short-range scan, 40 m at long range


def normalise(images: np.ndarray) -> np.ndarray:
    """float32 network input: each scan [.., W, W] less its local background, standardised over its pixels.

    The background is a Gaussian blur of `BACKGROUND_SIGMA` of the width: grass brightness
    wanders by about 1.5 dB over tens of metres, as much as a path's contrast, so a path is
    darker than the ground around it, not darker than a fixed level. Measured on the demo (docs/route_segmentation.md):
    the best single threshold 0.242 -> 0.296 at short range, stage 1 on hand labels 0.290 -> 0.402,
    on the weak labels 0.258 -> 0.258 (within the spread between runs). The PNG is log power; the whole square
    counts (the radar reaches its corners, and the labels mark anything beyond its reach 255).
    """
    images = np.asarray(images, dtype=np.float32)
    sigma = BACKGROUND_SIGMA * images.shape[-1]
    background = ndimage.gaussian_filter(images, (0,) * (images.ndim - 2) + (sigma, sigma), mode="reflect", truncate=3.0)
    detail = images - background
    std = detail.std(axis=(-2, -1), keepdims=True) + 1e-3
    return (detail / std).astype(np.float32)
