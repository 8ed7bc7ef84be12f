"""Motion compensation of a scanning-radar sweep in the Cartesian frame (docs/formats.md section 5).

A Navtech sweep takes 250 ms; each azimuth is measured from where the radar was at its own
timestamp. The compensated image is drawn in the frame of the first azimuth's pose (the frame
of the hand-labelled masks): each output pixel p is found in the polar scan by inverting
p = t_a + R(d_a) q, where (t_a, d_a) is azimuth a's pose relative to the first one and q the
point in that azimuth's own frame. a depends on q's direction, so the inversion iterates (the
fixed point is reached in 2-3 steps: the radar moves centimetres per azimuth).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
import pandas as pd

from keepoff_dagster.formats.cartesian import metric_to_pixel, pixel_coordinates
from keepoff_dagster.formats.sequence import Extrinsics
from keepoff_dagster.trajectory.frames import vehicle_to_world, world_to_vehicle
from keepoff_dagster.trajectory.fusion import interpolate_poses


@dataclass(frozen=True)
class SweepMotion:
    """Each azimuth's radar pose in the frame of the first azimuth's: forward, right (m), and CCW heading change (rad)."""

    forward: np.ndarray
    right: np.ndarray
    turn: np.ndarray
    reference: tuple[float, float, float]  # the first azimuth's radar pose in the world: east, north, yaw CCW from east

    @classmethod
    def still(cls, num_azimuths: int, reference: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> SweepMotion:
        zero = np.zeros(num_azimuths)
        return cls(zero, zero, zero, reference)


def radar_poses(fused: pd.DataFrame, timestamps_us: np.ndarray, mount: Extrinsics) -> pd.DataFrame:
    """World poses (x east, y north, yaw CCW) of the radar at the given times, from the vehicle's fused trajectory."""
    vehicle = interpolate_poses(fused, timestamps_us)
    east, north = vehicle_to_world(vehicle["x"].to_numpy(), vehicle["y"].to_numpy(), vehicle["yaw"].to_numpy(), mount.x, mount.y)
    return pd.DataFrame({"timestamp": vehicle["timestamp"], "x": east, "y": north, "yaw": vehicle["yaw"] - mount.yaw})


def sweep_motion(poses: pd.DataFrame, reference: tuple[float, float, float] | None = None) -> SweepMotion:
    """The motion of a sweep from its per-azimuth radar poses (row 0 first), in the frame of `reference` (a radar pose
    in the world: another scan's first azimuth, to register that scan's neighbours; default the sweep's own first).
    A turn off by whole turns from the frame's heading is the same rotation, so the yaw is unwrapped along the sweep."""
    if reference is None:
        reference = (float(poses["x"].iloc[0]), float(poses["y"].iloc[0]), float(poses["yaw"].iloc[0]))
    forward, right = world_to_vehicle(poses["x"].to_numpy(), poses["y"].to_numpy(), reference)
    turn = np.unwrap(poses["yaw"].to_numpy()) - reference[2]
    return SweepMotion(forward, right, turn, reference)


@lru_cache(maxsize=8)
def _pixels(cart_width: int, cart_resolution: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    forward, right = pixel_coordinates(cart_width, cart_resolution)
    return forward, right, np.arctan2(right, forward)


def _rows(direction: np.ndarray, first_azimuth: float, num_azimuths: int) -> np.ndarray:
    return np.mod(direction - first_azimuth, 2 * np.pi) / (2 * np.pi / num_azimuths)


def _pose_at(motion: SweepMotion, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    index = np.arange(len(motion.turn))
    return (np.interp(rows, index, motion.forward), np.interp(rows, index, motion.right), np.interp(rows, index, motion.turn))


def compensated_grid(
    motion: SweepMotion,
    first_azimuth: float,
    num_bins: int,
    range_resolution: float,
    cart_width: int,
    cart_resolution: float,
    iterations: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """Remap grid (fractional bin, fractional row) of every Cartesian pixel of the first azimuth's frame."""
    forward, right, direction = _pixels(int(cart_width), float(cart_resolution))
    num_azimuths = len(motion.turn)
    rows = _rows(direction, first_azimuth, num_azimuths)
    for _ in range(iterations):
        tf, tr, turn = _pose_at(motion, rows)
        df, dr = forward - tf, right - tr
        c, s = np.cos(turn), np.sin(turn)
        qf, qr = df * c - dr * s, df * s + dr * c
        rows = _rows(np.arctan2(qr, qf), first_azimuth, num_azimuths)
    bins = np.hypot(qf, qr) / range_resolution - 0.5
    bins = np.where(bins > num_bins - 1, -1.0, np.clip(bins, 0.0, None))
    return bins.astype(np.float32), rows.astype(np.float32)


def compensated_cartesian(
    power: np.ndarray,
    azimuths_rad: np.ndarray,
    motion: SweepMotion,
    range_resolution: float,
    cart_width: int,
    cart_resolution: float,
) -> np.ndarray:
    """Bilinear Cartesian image [W, W] float32 of a polar scan, each azimuth placed from where the radar was."""
    bins, rows = compensated_grid(motion, float(azimuths_rad[0]), power.shape[1], range_resolution, cart_width, cart_resolution)
    source = np.ascontiguousarray(power, dtype=np.float32)
    source = np.concatenate([source, source[:1]])  # row N wraps to row 0
    return cv2.remap(source, bins, rows, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def uncompensated_view(mask: np.ndarray, motion: SweepMotion, first_azimuth: float, cart_resolution: float) -> np.ndarray:
    """A first-azimuth-frame mask as an uncompensated image shows it: the value of the ground each of its pixels displays.

    An uncompensated pixel p shows, along its azimuth a, the point t_a + R(d_a) p of the
    reference frame; the mask is sampled there (nearest, so labels stay labels).
    """
    width = mask.shape[0]
    forward, right, direction = _pixels(int(width), float(cart_resolution))
    tf, tr, turn = _pose_at(motion, _rows(direction, first_azimuth, len(motion.turn)))
    c, s = np.cos(turn), np.sin(turn)
    pf, pr = tf + forward * c + right * s, tr - forward * s + right * c
    i, j = metric_to_pixel(pf, pr, width, cart_resolution)
    return cv2.remap(
        mask,
        j.astype(np.float32),
        i.astype(np.float32),
        interpolation=cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=255,
    )
