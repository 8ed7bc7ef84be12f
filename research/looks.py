"""Registered looks (issue 41, item 3): each labelled scan's input as K consecutive scans of its drive (the radar turns
at 4 Hz), each motion-compensated with the fused poses into the labelled scan's own frame and averaged in linear
power, so what one scan's speckle and texture hide is averaged over K looks at the same ground. A real input the
product could use; K = 1 gives the shards' images exactly (the registration's check).

The levels are 0.5 dB each (the Navtech convention the simulator writes: docs/simulated_park.md), so a level's
linear power is 10 ** (level / 20). The window is centred on the scan, shifted inwards at a drive's ends.
The ladder keeps them in the lake's `research_looks/` (a `.npz` per K, width and scan set).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from keepoff_dagster.formats.cartesian import CartesianConfig
from keepoff_dagster.formats.sequence import Sequence
from keepoff_dagster.radar.motion import compensated_cartesian, radar_poses, sweep_motion
from keepoff_dagster.radar.shards import shard_geometry
from keepoff_dagster.resources.lake import RAW, DataLake
from keepoff_dagster.segmentation.data import ScanSet, reduce_image

DB_PER_LEVEL = 0.5


def window(index: int, count: int, looks: int) -> range:
    """The `looks` consecutive scan indices about `index` of a drive of `count` scans (shifted inwards at its ends)."""
    start = min(max(index - looks // 2, 0), max(count - looks, 0))
    return range(start, min(start + looks, count))


def drive_looks(sequence: Sequence, fused: pd.DataFrame, cartesian: CartesianConfig, timestamps: np.ndarray, looks: int):
    """uint8 [len(timestamps), W, W] at the stored width: each scan at `timestamps` averaged with its neighbours."""
    radar = sequence.config.radar
    resolution = cartesian.resolution(radar.range_mode)
    every = np.asarray(sequence.scan_timestamps)
    scans, poses = {}, {}

    def scan(k: int):
        if k not in scans:
            scans[k] = sequence.read_scan(int(every[k]))
            poses[k] = radar_poses(fused, scans[k].timestamps_us, radar.mount)
        return scans[k], poses[k]

    out = []
    for timestamp in timestamps:
        index = int(np.flatnonzero(every == timestamp)[0])
        reference = sweep_motion(scan(index)[1]).reference  # the labelled scan's first azimuth: its frame
        power = np.zeros((cartesian.width, cartesian.width), np.float64)
        members = window(index, len(every), looks)
        for k in members:
            look, at = scan(k)
            motion = sweep_motion(at, reference)
            levels = compensated_cartesian(
                look.power, look.azimuths_rad, motion, radar.range_resolution_m, cartesian.width, resolution
            )
            power += 10.0 ** (levels.astype(np.float64) * DB_PER_LEVEL / 10)
        levels = 10 * np.log10(power / len(members)) / DB_PER_LEVEL
        out.append(np.clip(np.round(levels), 0, 255).astype(np.uint8))
        for k in [k for k in scans if k < members.start]:  # a drive's scans in memory a window at a time
            del scans[k], poses[k]
    return np.stack(out)


def looks_images(lake: DataLake, scans: ScanSet, looks: int, cache_folder: Path | None = None) -> np.ndarray:
    """uint8 [n, W, W] inputs of `scans` (at their width) from `looks` registered scans each, from the lake's raw
    sequences and fused trajectories; kept in `cache_folder` where given (read back when the same scans ask again)."""
    width = scans.images.shape[-1]
    cache = None
    if cache_folder is not None:
        cache = cache_folder / f"looks{looks}_w{width}_{len(scans)}_{int(scans.timestamps.sum())}.npz"
        if cache.is_file():
            return np.load(cache)["images"]
    shards = lake.partition_folders("labelled_radar_shards")
    images = np.empty_like(scans.images)
    for sequence_id in np.unique(scans.sequence_ids):
        which = np.flatnonzero(scans.sequence_ids == sequence_id)
        folder = next(Path(lake.local_path(RAW)).glob(f"*/{sequence_id}"))
        cartesian = shard_geometry(shards[sequence_id])
        fused = pd.read_parquet(lake.asset_file("fused_trajectory", sequence_id))
        stored = drive_looks(Sequence(folder), fused, cartesian, scans.timestamps[which], looks)
        factor = cartesian.width // width
        images[which] = np.stack([reduce_image(image, factor) for image in stored])
        print(f"looks {looks}: {sequence_id} ({len(which)} scans)", flush=True)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(cache, images=images)
    return images
