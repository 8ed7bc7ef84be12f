"""Route-map fusion against segmentation on this CPU: scans fused a second and scans segmented a second, in one run.

Segmenting is what `map_drive` does to a scan before fusing it (area-average to the model's width,
normalise, the U-Net, the bilinear scale-up); fusing is `RouteMap.add` (the cell window pulled
from the probability with cv2.remap, the weighted log-odds added). The scans are the data lake's
test drives (motion-compensated at the labelled geometry) with its stage-2 model when they exist,
else random scans along a straight drive with an untrained demo-size U-Net (the speeds are the same).
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from timing import rate

from keepoff_dagster.formats import Sequence
from keepoff_dagster.mapping.drive import drive_grid, fuse_scans
from keepoff_dagster.mapping.grid import RouteMap, RouteMapConfig
from keepoff_dagster.presets import STORED, curriculum
from keepoff_dagster.radar.scans import compensated_scan
from keepoff_dagster.resources.lake import RAW, DataLake
from keepoff_dagster.segmentation.inference import route_probability
from keepoff_dagster.segmentation.unet import UNet, from_artifact, load_artifact

ROOT = Path(__file__).resolve().parents[1]
LAKE = DataLake()  # $KEEPOFF_DATA_LAKE, else ./data_lake (make exports it)
THREADS, SCANS, REPEATS = 2, 24, 3
CONFIG = RouteMapConfig()


def drives() -> list[tuple[str, np.ndarray, list[tuple[float, float, float]], float, float]]:
    """(range mode, images [n, W, W], poses, cart resolution, max range) of the lake's test drives, else a synthetic one."""
    cartesian = STORED
    out = []
    for folder in sorted(LAKE.local_path(RAW, "test").glob("*")):  # the raw layout's test drives
        fused_path = LAKE.asset_file("fused_trajectory", folder.name)
        if not fused_path.is_file():
            continue
        sequence, fused = Sequence(folder), pd.read_parquet(fused_path)
        radar = sequence.config.radar
        stamps = sequence.scan_timestamps[:SCANS]
        scans = [compensated_scan(sequence.read_scan(int(t)), sequence, fused, cartesian) for t in stamps]
        poses = [motion.reference for _, motion in scans]
        max_range = radar.num_bins * radar.range_resolution_m
        out.append((radar.range_mode, np.stack([i for i, _ in scans]), poses, cartesian.resolution(radar.range_mode), max_range))
    if not out:
        rng = np.random.default_rng(0)
        images = rng.integers(0, 255, (SCANS, cartesian.width, cartesian.width), dtype=np.uint8)
        poses = [(2.0 * k, 0.0, 0.0) for k in range(SCANS)]
        out.append(("short", images, poses, cartesian.resolution("short"), 157.0))
    return out


def model() -> tuple[UNet, int, str]:
    path = LAKE.asset_file("stage2_route_model", extension=".pt")
    if path.is_file():
        unet, config = from_artifact(load_artifact(path))
        return unet, int(config["train_width"]), f"stage-2 model {path}"
    torch.manual_seed(0)
    return UNet(curriculum("demo").unet).eval(), curriculum("demo").train_width, "untrained demo-size U-Net"


def fuse_drive(probabilities: np.ndarray, poses: list, resolution: float, max_range: float, mode: str) -> RouteMap:
    """What map_drive does with a drive's probabilities, through the same calls: size the grid, add every scan."""
    track = np.array([p[:2] for p in poses])
    route_map = drive_grid(track, probabilities.shape[-1], resolution, max_range, mode, CONFIG)
    fuse_scans(route_map, probabilities, poses, resolution, max_range, CONFIG)
    return route_map


def main() -> None:
    torch.set_num_threads(THREADS)
    unet, train_width, name = model()
    results = []
    for mode, images, poses, resolution, max_range in drives():
        probabilities = route_probability(unet, train_width, images)
        segmented = rate(functools.partial(route_probability, unet, train_width, images), len(images), REPEATS)
        fused = rate(functools.partial(fuse_drive, probabilities, poses, resolution, max_range, mode), len(images), REPEATS)
        results.append({"range_mode": mode, "scans": len(images), "segmented_per_s": segmented, "fused_per_s": fused})
    print(f"route map: {THREADS} threads, {name}, {CONFIG.resolution_m} m cells")
    print(f"{'range':<6} {'scans':>5} {'segmented/s':>11} {'fused/s':>8} {'fusion x faster':>15}")
    for r in results:
        speedup = r["fused_per_s"] / r["segmented_per_s"]
        print(f"{r['range_mode']:<6} {r['scans']:>5} {r['segmented_per_s']:>11.1f} {r['fused_per_s']:>8.1f} {speedup:>15.1f}")
    out = ROOT / "bench" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "route_map.json").write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
