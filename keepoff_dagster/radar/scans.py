"""A sequence's scans made into weakly labelled Cartesian images, one shard row a scan."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pandas as pd

from keepoff_dagster.formats.cartesian import CartesianConfig, pixel_coordinates
from keepoff_dagster.formats.radar import RadarScan
from keepoff_dagster.formats.sequence import Sequence
from keepoff_dagster.formats.world import read_world_truth
from keepoff_dagster.radar.labels import LabelConfig, label_precision, paint_labels
from keepoff_dagster.radar.motion import SweepMotion, compensated_cartesian, radar_poses, sweep_motion, uncompensated_view
from keepoff_dagster.trajectory.frames import vehicle_to_world


@dataclass(frozen=True)
class LabelledScan:
    """One scan in the first azimuth's frame: its image, weak labels, hand labels (if any) and how good the labels are."""

    timestamp_us: int
    pose: tuple[float, float, float]
    pose_sigma_m: float
    image: np.ndarray
    labels: np.ndarray
    hand_labels: np.ndarray | None
    undriven: np.ndarray | None
    quality: dict[str, int]
    quality_without_compensation: dict[str, int]
    sweep_turn_deg: float
    sweep_travel_m: float


def resize_mask(mask: np.ndarray, width: int) -> np.ndarray:
    """A mask at another Cartesian width covering the same ground (nearest, so 0, 1 and 255 stay themselves)."""
    if mask.shape[0] == width:
        return mask
    return cv2.resize(mask, (width, width), interpolation=cv2.INTER_NEAREST)


def undriven_paths(
    sequence: Sequence, reference: tuple[float, float, float], cart_width: int, cart_resolution: float
) -> np.ndarray | None:
    """uint8 [W, W], 1 where the scan sees a path the vehicle never drove (simulator truth; None without it)."""
    world = read_world_truth(sequence.truth_path("world"))
    if world is None:
        return None
    forward, right = pixel_coordinates(cart_width, cart_resolution)
    return world.sample(world.undriven, *vehicle_to_world(*reference, forward, right), outside=0)


def compensated_scan(
    scan: RadarScan, sequence: Sequence, fused: pd.DataFrame, cartesian: CartesianConfig
) -> tuple[np.ndarray, SweepMotion]:
    """A scan's motion-compensated Cartesian image (uint8, in its first azimuth's frame) and its sweep's motion."""
    radar = sequence.config.radar
    motion = sweep_motion(radar_poses(fused, scan.timestamps_us, radar.mount))
    image = compensated_cartesian(
        scan.power, scan.azimuths_rad, motion, radar.range_resolution_m, cartesian.width, cartesian.resolution(radar.range_mode)
    )
    return np.clip(np.round(image), 0, 255).astype(np.uint8), motion


def label_scan(
    scan: RadarScan,
    sequence: Sequence,
    fused: pd.DataFrame,
    track: pd.DataFrame,
    cartesian: CartesianConfig,
    labels: LabelConfig,
) -> LabelledScan:
    """Motion-compensate one scan with the fused poses and paint the sequence's wheel tracks into its frame."""
    radar = sequence.config.radar
    resolution = cartesian.resolution(radar.range_mode)
    image, motion = compensated_scan(scan, sequence, fused, cartesian)
    sigma_yaw = float(np.interp(scan.timestamp_us, fused["timestamp"], fused["sigma_yaw"]))
    label_range = labels.label_range_m(sigma_yaw, scan.num_bins * radar.range_resolution_m)
    mask = paint_labels(track, motion.reference, cartesian.width, resolution, label_range, labels)
    has_truth = sequence.true_mask_path(scan.timestamp_us).exists()
    truth = resize_mask(sequence.true_mask(scan.timestamp_us), cartesian.width) if has_truth else None
    undriven = undriven_paths(sequence, motion.reference, cartesian.width, resolution) if truth is not None else None
    quality, uncompensated = {}, {}
    if truth is not None:
        quality = label_precision(mask, truth)
        # Without compensation the image shows each pixel's ground displaced along the sweep; judge the labels on that.
        uncompensated = label_precision(mask, uncompensated_view(truth, motion, float(scan.azimuths_rad[0]), resolution))
    sigma = float(np.interp(scan.timestamp_us, fused["timestamp"], fused["sigma_xy"]))
    return LabelledScan(
        scan.timestamp_us,
        motion.reference,
        sigma,
        image,
        mask,
        truth,
        undriven,
        quality,
        uncompensated,
        float(np.degrees(motion.turn[-1])),
        float(np.hypot(motion.forward[-1], motion.right[-1])),
    )
