"""A drive's route map: each scan motion-compensated with the fused poses, segmented, and fused into the grid."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from keepoff_dagster.formats.cartesian import CartesianConfig
from keepoff_dagster.formats.files import atomic_path
from keepoff_dagster.formats.ros_map import write_ros_map
from keepoff_dagster.formats.sequence import GeodeticOrigin, Sequence
from keepoff_dagster.formats.world import read_world_truth
from keepoff_dagster.mapping.grid import PlacedScan, RouteMap, RouteMapConfig, scan_reach
from keepoff_dagster.mapping.truth import ShadowTally, map_scores, truth_on_map
from keepoff_dagster.radar.motion import radar_poses
from keepoff_dagster.radar.scans import compensated_scan, resize_mask
from keepoff_dagster.segmentation.decision import mode_cut, recentred
from keepoff_dagster.segmentation.inference import route_probability
from keepoff_dagster.segmentation.runtime import for_scans
from keepoff_dagster.segmentation.unet import UNet
from keepoff_dagster.viz import route_map_png


@dataclass
class DriveMap:
    """A sequence's route map, the radar's track (x, y per scan) and, with world truth, its scores."""

    sequence_id: str
    range_mode: str
    route_map: RouteMap
    track: np.ndarray
    scores: dict[str, float] | None


def drive_grid(
    track: np.ndarray, width: int, resolution: float, max_range: float, range_mode: str, config: RouteMapConfig
) -> RouteMap:
    """An empty route map over a drive: every radar position of `track` [n, 2] with a W-wide scan's reach about it,
    in cells of the range mode's size (`config`)."""
    reach = scan_reach(width, resolution, max_range)
    return RouteMap.covering(track, reach, config.resolution(range_mode), config.extent_m)


def fuse_scans(
    route_map: RouteMap,
    probabilities: np.ndarray,
    poses: list[tuple[float, float, float]],
    resolution: float,
    max_range: float,
    config: RouteMapConfig,
) -> list:
    """Each scan's route probability [n, W, W] added to `route_map` at its radar pose; each scan's footprint."""
    return [
        route_map.add(PlacedScan(probability, pose, resolution, max_range), config)
        for probability, pose in zip(probabilities, poses, strict=True)
    ]


def map_drive(
    sequence: Sequence,
    fused: pd.DataFrame,
    model: UNet,
    train_width: int,
    cartesian: CartesianConfig,
    config: RouteMapConfig | None = None,
    *,
    device: torch.device | str = "cpu",
    batch_size: int = 8,
    shadow_depth_m: float = 30.0,
    progress: Callable[[int, int], None] | None = None,
    views: int = 1,
    route_cuts: dict[str, float] | None = None,
) -> DriveMap:
    """Fuse every scan of `sequence` into a route map; score it where ground_truth/world/ exists.

    Scans are segmented `batch_size` at a time and never all held at once (a long drive has
    thousands). The shadow figures need the hand-labelled masks too (they mark obstacle shadows).
    `cartesian`: the geometry the model's scans were labelled at (the shards'); `config` defaults to RouteMapConfig;
    `views`: the rotations each scan's prediction averages (the model artifact's); `route_cuts`: its stored cut a
    range mode, on which each scan's probability is recentred in log-odds before it is fused (`decision.recentred`),
    so that a cell is route when the scans that see it decide route on balance (p >= 0.5 where none is stored).
    """
    config = config or RouteMapConfig()
    radar = sequence.config.radar
    resolution = cartesian.resolution(radar.range_mode)
    stamps = sequence.scan_timestamps
    poses = radar_poses(fused, stamps, radar.mount)
    track = poses[["x", "y"]].to_numpy()
    max_range = radar.num_bins * radar.range_resolution_m
    route_map = drive_grid(track, cartesian.width, resolution, max_range, radar.range_mode, config)
    world = read_world_truth(sequence.truth_path("world")) if sequence.has_ground_truth else None
    truth = truth_on_map(route_map, world) if world is not None else None
    shadows = ShadowTally(shadow_depth_m, config.route_threshold)
    cut = mode_cut(route_cuts, radar.range_mode)
    # compiled once for the whole drive's scans, where they pay for it, then segmented a batch at a time
    model = for_scans(model, device, train_width, train_width, pixels=len(stamps) * train_width**2 * views)
    for start in range(0, len(stamps), batch_size):
        batch = [int(t) for t in stamps[start : start + batch_size]]
        compensated = [compensated_scan(sequence.read_scan(t), sequence, fused, cartesian) for t in batch]
        probabilities = route_probability(model, train_width, np.stack([image for image, _ in compensated]), device, views=views)
        poses = [motion.reference for _, motion in compensated]
        footprints = fuse_scans(route_map, recentred(probabilities, cut), poses, resolution, max_range, config)
        for t, footprint in zip(batch, footprints, strict=True):
            if truth is not None and sequence.true_mask_path(t).exists():
                hand = resize_mask(sequence.true_mask(t), cartesian.width)
                shadows.add(footprint, hand, truth["grass"].reshape(-1)[footprint.cells], resolution, max_range)
        if progress is not None:
            progress(min(start + batch_size, len(stamps)), len(stamps))
    scores = None
    if truth is not None:
        scores = {**map_scores(route_map, truth, config.route_threshold), **shadows.counts(route_map)}
    return DriveMap(sequence.sequence_id, radar.range_mode, route_map, track, scores)


MAP_FILES = ("route_map.yaml", "route_map.pgm", "route_probability.npy", "observations.npy", "route_map.png")


def save_drive_map(folder: str | Path, drive: DriveMap, origin: GeodeticOrigin, route_threshold: float = 0.5) -> Path:
    """Write the map as ROS map_server loads it (route free, not route occupied, never observed unknown), the
    probability (float32, NaN unobserved) and look counts (int32) at full precision beside it, both north-up
    like the image, and a picture over the track. Returns the YAML (written last of the map files)."""
    folder = Path(folder)
    route_map = drive.route_map
    for name, array in (("route_probability.npy", route_map.probability), ("observations.npy", route_map.observations)):
        with atomic_path(folder / name) as tmp:
            np.save(tmp, array)
    rows, columns = route_map.shape
    east, north = route_map.origin
    extent = (east, east + columns * route_map.resolution, north, north + rows * route_map.resolution)
    route_map_png(
        {
            "fused route map": (route_map.probability, route_map.observed),
            "each cell's latest scan (no fusion)": (route_map.latest, route_map.observed),
        },
        extent,
        drive.track,
        folder / "route_map.png",
        f"{drive.sequence_id}: route probability ({drive.range_mode} range, {route_map.resolution:g} m cells)",
    )
    comments = [
        f"keepoff route map of {drive.sequence_id} ({drive.range_mode} range)",
        "frame: the local tangent plane (x east, y north, metres) at sequence.json's origin (a transverse Mercator",
        "  plane centred there at scale 1, the fused trajectory's frame: within millimetres of the tangent plane in a park)",
        f"  latitude {origin.latitude:.8f}, longitude {origin.longitude:.8f}, altitude {origin.altitude:.3f} m (WGS84)",
        f"free (254): route, fused probability >= {route_threshold:g}; occupied (0): not route; unknown (205): never observed",
        "beside it: route_probability.npy (float32, NaN unobserved) and observations.npy (int32 looks), row 0 north",
    ]
    return write_ros_map(
        folder / "route_map.yaml",
        route_map.route(route_threshold),
        route_map.observed,
        route_map.resolution,
        route_map.origin,
        comments,
    )
