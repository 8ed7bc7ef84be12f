"""GPS (Oxford gps.csv) and visual odometry (Oxford vo.csv) from the true trajectory."""

from __future__ import annotations

import numpy as np
import pandas as pd

from keepoff_dagster.sim.config import GpsConfig, VoConfig
from keepoff_dagster.sim.route import Trajectory
from keepoff_dagster.trajectory.geodesy import LocalFrame


def nominal_gps_times(config: GpsConfig, duration_s: float) -> np.ndarray:
    """Every epoch of the receiver, before dropouts (seconds from the start)."""
    return np.arange(0.5, duration_s, 1 / config.rate_hz)


def simulate_gps(
    trajectory: Trajectory, config: GpsConfig, frame: LocalFrame, start_us: int, rng: np.random.Generator
) -> pd.DataFrame:
    """Fixes with white noise, an Ornstein-Uhlenbeck bias, rare outliers, dropouts and varying satellites."""
    t = nominal_gps_times(config, trajectory.t[-1])
    x, y, _ = trajectory.at(t)
    n = len(t)
    dt = 1 / config.rate_hz
    decay = np.exp(-dt / config.bias_time_constant_s)
    shocks = rng.normal(0, config.bias_sigma_m * np.sqrt(1 - decay**2), (n, 2))
    bias = np.zeros((n, 2))
    bias[0] = rng.normal(0, config.bias_sigma_m, 2)
    for k in range(1, n):  # a first-order recursion: sequential by nature, n is ~100s
        bias[k] = decay * bias[k - 1] + shocks[k]
    satellites = np.clip(np.round(9 + np.cumsum(rng.normal(0, 0.35, n)) * 0.5 + rng.normal(0, 0.6, n)), 3, 14).astype(int)
    sigma = np.clip(1.6 * 9 / np.maximum(satellites, 4) + rng.normal(0, 0.1, n), 0.8, 4.0)
    white = rng.normal(0, 1, (n, 2)) * (config.white_sigma_m * sigma / 1.6)[:, None]
    outlier = rng.random(n) < config.outlier_probability
    angle = rng.uniform(0, 2 * np.pi, n)
    jump = rng.uniform(*config.outlier_m, n) * outlier
    east = x + bias[:, 0] + white[:, 0] + jump * np.cos(angle)
    north = y + bias[:, 1] + white[:, 1] + jump * np.sin(angle)
    keep = np.ones(n, dtype=bool)
    for _ in range(rng.poisson(config.dropouts_per_min * trajectory.t[-1] / 60)):
        start = rng.uniform(0, t[-1])
        keep &= ~((t >= start) & (t < start + rng.uniform(*config.dropout_s)))
    lat, lon = frame.to_geodetic(east, north)
    northing, easting, zone = frame.to_utm(lat, lon)
    altitude = frame.altitude + rng.normal(0, 1.5, n) + 0.3 * bias[:, 0]
    gps = pd.DataFrame(
        {
            "timestamp": start_us + np.round(t * 1e6).astype(np.int64),
            "num_satellites": satellites,
            "latitude": lat,
            "longitude": lon,
            "altitude": altitude,
            "latitude_sigma": sigma,
            "longitude_sigma": sigma * rng.uniform(0.85, 1.15, n),
            "altitude_sigma": sigma * 1.6,
            "northing": northing,
            "easting": easting,
            "down": -altitude,
            "utm_zone": zone,
        }
    )
    return gps.loc[keep].reset_index(drop=True)


def simulate_vo(trajectory: Trajectory, config: VoConfig, start_us: int, rng: np.random.Generator) -> pd.DataFrame:
    """Frame-to-frame relative poses (source in destination; x forward, y right, z down) with drift.

    A per-sequence scale error and yaw-rate bias make the integrated path drift; dropped frames
    give a row that spans two intervals.
    """
    t = np.arange(0.0, trajectory.t[-1], 1 / config.rate_hz)
    keep = rng.random(len(t)) >= config.drop_probability
    keep[0] = keep[-1] = True
    t = t[keep]
    x, y, yaw = trajectory.at(t)
    dxw, dyw = np.diff(x), np.diff(y)
    c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    forward = dxw * c + dyw * s
    right = -(-dxw * s + dyw * c)
    scale = 1 + rng.choice([-1, 1]) * rng.uniform(*config.scale_error)
    bias = rng.choice([-1, 1]) * np.radians(rng.uniform(*config.yaw_rate_bias_dps))
    n = len(forward)
    d_yaw_world = np.diff(yaw) + bias * np.diff(t) + rng.normal(0, config.yaw_noise_rad, n)
    return pd.DataFrame(
        {
            "source_timestamp": start_us + np.round(t[1:] * 1e6).astype(np.int64),
            "destination_timestamp": start_us + np.round(t[:-1] * 1e6).astype(np.int64),
            "x": forward * scale + rng.normal(0, config.translation_noise_m, n),
            "y": right * scale + rng.normal(0, config.translation_noise_m, n),
            "z": rng.normal(0, config.translation_noise_m / 2, n),
            "roll": rng.normal(0, 0.001, n),
            "pitch": rng.normal(0, 0.001, n),
            "yaw": -d_yaw_world,  # about z down: clockwise seen from above
        }
    )
