"""Polar scans to Cartesian images in the Oxford SDK convention (docs/formats.md section 5).

The radar sits at the image centre, row 0 is the forward (+x) edge and columns grow to the
right (+y); azimuth 0 points up and grows clockwise seen from above. For width W and
resolution c, pixel (i, j) has x = (W/2 - 0.5 - i) c and y = (j - W/2 + 0.5) c.
Written from that convention (the SDK's own code is CC BY-NC-SA and not used).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from keepoff_dagster.formats.limits import check_memory
from keepoff_dagster.formats.radar import ENCODER_SIZE, RadarScan


@dataclass(frozen=True)
class CartesianConfig:
    """The Cartesian geometry scans are stored and labelled at: a width in pixels and metres a pixel per range mode
    (the presets' numbers: keepoff_dagster.presets)."""

    width: int
    resolution_m: dict[str, float]

    def resolution(self, range_mode: str) -> float:
        return float(self.resolution_m[range_mode])


BYTES_A_PIXEL = 64  # the float64 coordinates, ranges and azimuths, the float32 bins and the image a conversion holds


def pixel_coordinates(cart_width: int, cart_resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """Metric (x forward, y right) coordinates of every pixel centre: two [W, W] float64 arrays (refused first, naming
    the estimate, when a W x W geometry would not fit this machine's memory)."""
    check_memory(
        f"a {cart_width} x {cart_width} Cartesian scan", BYTES_A_PIXEL * float(cart_width) ** 2, "choose a smaller cart width"
    )
    offsets = (np.arange(cart_width) - cart_width / 2 + 0.5) * cart_resolution
    return -offsets[:, None] + np.zeros((1, cart_width)), offsets[None, :] + np.zeros((cart_width, 1))


def metric_to_pixel(x: np.ndarray, y: np.ndarray, cart_width: int, cart_resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """Fractional (row, column) of metric points (x forward, y right): the inverse of pixel_coordinates."""
    return cart_width / 2 - 0.5 - np.asarray(x) / cart_resolution, np.asarray(y) / cart_resolution + cart_width / 2 - 0.5


@lru_cache(maxsize=32)
def pixel_ranges(cart_width: int, cart_resolution: float = 1.0) -> np.ndarray:
    """Distance from the radar to every pixel centre [W, W] (metres; pixels at resolution 1). Cached, read-only."""
    x, y = pixel_coordinates(cart_width, cart_resolution)
    return _frozen(np.hypot(x, y))


def within_range(cart_width: int, cart_resolution: float, max_range: float) -> np.ndarray:
    """Pixels whose centre is at most `max_range` metres from the radar: bool [W, W]."""
    return pixel_ranges(cart_width, cart_resolution) <= max_range


@lru_cache(maxsize=32)
def _polar_grid(num_bins: int, range_resolution: float, cart_width: int, cart_resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel: fractional range bin (-1 beyond range) and azimuth in [0, 2 pi). Cached: computed once per geometry."""
    x, y = pixel_coordinates(cart_width, cart_resolution)
    bins = pixel_ranges(cart_width, cart_resolution) / range_resolution - 0.5
    bins = np.where(bins > num_bins - 1, -1.0, np.clip(bins, 0.0, None)).astype(np.float32)
    azimuth = np.mod(np.arctan2(y, x), 2 * np.pi)
    return _frozen(bins), _frozen(azimuth)


def _frozen(array: np.ndarray) -> np.ndarray:
    """Mark a cached array read-only, so no caller can corrupt the cache."""
    array.setflags(write=False)
    return array


@lru_cache(maxsize=32)
def _uniform_rows(
    num_bins: int, range_resolution: float, cart_width: int, cart_resolution: float, num_azimuths: int, first_count: int
) -> np.ndarray:
    """Fractional azimuth row of every pixel, for rows evenly spaced from the first row's angle. Cached."""
    _, azimuth = _polar_grid(num_bins, range_resolution, cart_width, cart_resolution)
    first = first_count * 2 * np.pi / ENCODER_SIZE
    rows = np.mod(azimuth - first, 2 * np.pi) / (2 * np.pi / num_azimuths)
    return _frozen(rows.astype(np.float32))


def polar_to_cartesian(
    power: np.ndarray,
    azimuths_rad: np.ndarray,
    range_resolution: float,
    cart_width: int,
    cart_resolution: float,
    *,
    use_encoder_angles: bool = False,
) -> np.ndarray:
    """Bilinear Cartesian image [W, W] float32 of a polar scan [azimuths, bins]; 0 beyond range.

    By default rows are taken as evenly spaced from the first row's angle (the remap grid is
    then fully cached); with `use_encoder_angles` each row sits at its own encoder angle.
    """
    num_azimuths, num_bins = power.shape
    bins, azimuth = _polar_grid(num_bins, float(range_resolution), int(cart_width), float(cart_resolution))
    source = np.ascontiguousarray(power, dtype=np.float32)
    if use_encoder_angles:
        order = np.argsort(azimuths_rad, kind="stable")
        angles = np.asarray(azimuths_rad, dtype=np.float64)[order]
        source = source[order]
        # Pad one row each side so that interpolation wraps across the start of the sweep.
        source = np.concatenate([source[-1:], source, source[:1]])
        extended = np.concatenate([[angles[-1] - 2 * np.pi], angles, [angles[0] + 2 * np.pi]])
        rows = np.interp(azimuth, extended, np.arange(num_azimuths + 2, dtype=np.float64)).astype(np.float32)
    else:
        first_count = round(float(azimuths_rad[0]) * ENCODER_SIZE / (2 * np.pi))
        rows = _uniform_rows(
            num_bins, float(range_resolution), int(cart_width), float(cart_resolution), num_azimuths, first_count
        )
        source = np.concatenate([source, source[:1]])  # row N wraps to row 0
    return cv2.remap(source, bins, rows, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def scan_to_cartesian(
    scan: RadarScan,
    range_resolution: float,
    cart_width: int,
    cart_resolution: float,
    *,
    use_encoder_angles: bool = False,
) -> np.ndarray:
    """Cartesian image of a RadarScan (see polar_to_cartesian)."""
    return polar_to_cartesian(
        scan.power, scan.azimuths_rad, range_resolution, cart_width, cart_resolution, use_encoder_angles=use_encoder_angles
    )
