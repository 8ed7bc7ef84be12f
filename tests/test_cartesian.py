"""Polar to Cartesian in the Oxford SDK convention (docs/formats.md section 5)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from keepoff_dagster.formats import (
    ENCODER_SIZE,
    metric_to_pixel,
    pixel_coordinates,
    polar_to_cartesian,
    read_scan,
    scan_to_cartesian,
)
from keepoff_dagster.formats.cartesian import _polar_grid


def test_pixel_convention() -> None:
    x, y = pixel_coordinates(4, 1.0)
    assert x[0, 0] == 1.5 and y[0, 0] == -1.5  # row 0 is forward, column 0 is left
    assert x[3, 3] == -1.5 and y[3, 3] == 1.5
    rows, cols = metric_to_pixel(x, y, 4, 1.0)
    assert np.allclose(rows, np.arange(4)[:, None]) and np.allclose(cols, np.arange(4)[None, :])


@pytest.mark.parametrize("use_encoder_angles", [False, True])
def test_point_target_on_a_real_scan_lands_on_its_pixel(real_sample: Path, use_encoder_angles: bool) -> None:
    scan = read_scan(sorted((real_sample / "radar").glob("*.png"))[0])
    resolution, width, cart = 0.0432, 512, 0.2
    for row, bin_ in ((100, 1000), (250, 400), (37, 1100)):
        power = np.zeros_like(scan.power)
        power[row, bin_ - 3 : bin_ + 4] = 255  # 0.3 m in range: a pixel's worth, as a real target's point-spread
        image = scan_to_cartesian(replace(scan, power=power), resolution, width, cart, use_encoder_angles=use_encoder_angles)
        azimuth = scan.azimuths_rad[row]
        rng = (bin_ + 0.5) * resolution
        expected = np.array(metric_to_pixel(rng * np.cos(azimuth), rng * np.sin(azimuth), width, cart))
        found = np.array(np.unravel_index(np.argmax(image), image.shape))
        assert np.abs(found - expected).max() <= 1.0, (row, bin_, found, expected)


def test_azimuth_grows_clockwise_from_forward() -> None:
    num_azimuths, num_bins = 400, 100
    azimuths = np.arange(num_azimuths) * 2 * np.pi / num_azimuths
    power = np.zeros((num_azimuths, num_bins), dtype=np.uint8)
    power[100, 80] = 255  # a quarter turn clockwise: to the right (+y)
    image = polar_to_cartesian(power, azimuths, 1.0, 256, 1.0)
    i, j = np.unravel_index(np.argmax(image), image.shape)
    assert abs(i - 127.5) <= 1 and abs(j - (127.5 + 80.5)) <= 1


def test_encoder_angles_follow_uneven_spacing() -> None:
    num_azimuths, num_bins = 400, 200
    counts = (np.arange(num_azimuths) * 14).astype(np.int64)
    counts[200:] += 7  # a half-step jump halfway round the sweep
    azimuths = counts * 2 * np.pi / ENCODER_SIZE
    power = np.zeros((num_azimuths, num_bins), dtype=np.uint8)
    power[300, 100] = 255
    image = polar_to_cartesian(power, azimuths, 0.5, 256, 0.5, use_encoder_angles=True)
    rng = 100.5 * 0.5
    expected = np.array(metric_to_pixel(rng * np.cos(azimuths[300]), rng * np.sin(azimuths[300]), 256, 0.5))
    found = np.array(np.unravel_index(np.argmax(image), image.shape))
    assert np.abs(found - expected).max() <= 1.0


def test_beyond_range_is_zero_and_grid_is_cached() -> None:
    power = np.full((400, 50), 200, dtype=np.uint8)
    azimuths = np.arange(400) * 2 * np.pi / 400
    _polar_grid.cache_clear()
    image = polar_to_cartesian(power, azimuths, 1.0, 200, 1.0)
    assert image[100, 100] == pytest.approx(200) and image[0, 0] == 0  # corner is ~141 m out, range is 50 m
    polar_to_cartesian(power, azimuths, 1.0, 200, 1.0, use_encoder_angles=True)
    polar_to_cartesian(power, azimuths, 1.0, 200, 1.0)
    info = _polar_grid.cache_info()
    assert info.misses == 1 and info.hits >= 2
    bins, _ = _polar_grid(50, 1.0, 200, 1.0)
    assert not bins.flags.writeable
