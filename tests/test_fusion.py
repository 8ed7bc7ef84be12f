"""GPS + VO fusion: gating, dropouts, the VO scale, and smoothing, on a synthetic drive with known truth."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from keepoff_dagster.sim.config import VoConfig
from keepoff_dagster.sim.navigation import simulate_vo
from keepoff_dagster.sim.route import Trajectory
from keepoff_dagster.trajectory.fusion import FusionConfig, fuse, interpolate_poses
from keepoff_dagster.trajectory.odometry import absolute_trajectory_error


def drive(seconds: float = 300.0) -> Trajectory:
    t = np.arange(0, seconds, 0.01)
    yaw = 0.3 * np.sin(t / 40)
    speed = np.full_like(t, 1.0)
    x = np.cumsum(np.cos(yaw)) * 0.01
    y = np.cumsum(np.sin(yaw)) * 0.01
    return Trajectory(t, x, y, yaw, speed)


def test_fusion_gates_outliers_rides_dropouts_and_smooths() -> None:
    truth = drive()
    rng = np.random.default_rng(0)
    t_gps = np.arange(0.5, truth.t[-1], 1.0)
    keep = ~((t_gps > 100) & (t_gps < 115))  # a 15 s dropout
    t_gps = t_gps[keep]
    x, y, _ = truth.at(t_gps)
    xy = np.stack([x, y], axis=1) + rng.normal(0, 2.0, (len(t_gps), 2))
    xy[50] += [25.0, 0.0]  # one outlier of 25 m
    sigma = np.full((len(t_gps), 2), 2.0)
    vo = simulate_vo(truth, VoConfig(scale_error=(0.03, 0.03)), 0, rng)
    truth_frame = pd.DataFrame({"timestamp": np.round(truth.t * 1e6).astype(np.int64), "x": truth.x, "y": truth.y})
    stamps = np.round(t_gps * 1e6).astype(np.int64)
    filtered, smoothed, counts = fuse(xy, sigma, stamps, vo)
    assert counts["gps_rejected"] >= 1 and counts["gps_used"] >= len(t_gps) - 3
    gps_ate = absolute_trajectory_error(stamps, xy[:, 0], xy[:, 1], truth_frame)
    smooth_ate = absolute_trajectory_error(smoothed["timestamp"].to_numpy(), smoothed["x"], smoothed["y"], truth_frame)
    filter_ate = absolute_trajectory_error(filtered["timestamp"].to_numpy(), filtered["x"], filtered["y"], truth_frame)
    assert smooth_ate < filter_ate < gps_ate
    assert smooth_ate < gps_ate / 2  # white GPS noise averages out along the drive
    vo_error = np.hypot(vo["x"], vo["y"]).sum() / np.hypot(np.diff(truth.x), np.diff(truth.y)).sum() - 1  # +-3 %
    assert smoothed["scale"].iloc[-1] * (1 + vo_error) == pytest.approx(1.0, abs=0.01)  # the filter learnt the VO's scale
    inside = (smoothed["timestamp"] > 100e6) & (smoothed["timestamp"] < 115e6)
    assert inside.sum() > 100  # the dropout is ridden through on VO
    half = interpolate_poses(smoothed, np.array([int(50.25e6)]))
    assert half["x"].iloc[0] == pytest.approx(np.interp(50.25e6, smoothed["timestamp"], smoothed["x"]))


def test_heading_interpolates_on_the_circle() -> None:
    track = pd.DataFrame({"timestamp": [0, 10], "x": [0.0, 1.0], "y": [0.0, 0.0], "yaw": [np.pi - 0.1, -np.pi + 0.1]})
    mid = interpolate_poses(track, np.array([5]))
    assert abs(abs(mid["yaw"].iloc[0]) - np.pi) < 1e-9  # through pi, not through 0


def test_correlated_gps_error_is_modelled_and_the_heading_uncertainty_is_honest() -> None:
    """GPS with a slowly wandering bias: the Gauss-Markov states keep the heading within its stated uncertainty."""
    truth = drive(240.0)
    rng = np.random.default_rng(3)
    t_gps = np.arange(0.5, truth.t[-1], 1.0)
    bias = np.zeros((len(t_gps), 2))
    for k in range(1, len(t_gps)):  # first-order Gauss-Markov, 1.5 m, 20 s
        bias[k] = bias[k - 1] * np.exp(-1 / 20) + rng.normal(0, 1.5 * np.sqrt(1 - np.exp(-2 / 20)), 2)
    x, y, _ = truth.at(t_gps)
    xy = np.stack([x, y], axis=1) + bias + rng.normal(0, 1.0, (len(t_gps), 2))
    vo = simulate_vo(truth, VoConfig(), 0, rng)
    stamps = np.round(t_gps * 1e6).astype(np.int64)
    _, smoothed, _ = fuse(
        xy,
        np.full((len(t_gps), 2), 1.0),
        stamps,
        vo,
        FusionConfig(gps_sigma_scale=1.0, gps_bias_sigma_m=1.5, gps_bias_time_s=20.0),
    )
    true_yaw = np.interp(smoothed["timestamp"] / 1e6, truth.t, truth.yaw)
    error = np.abs(np.angle(np.exp(1j * (smoothed["yaw"].to_numpy() - true_yaw))))
    # Fixes taken as independent (gps_bias_sigma_m ~ 0) give 2.3 deg RMS here, half of it outside 2 sigma.
    assert np.degrees(np.sqrt(np.mean(error**2))) < 1.2
    assert (error <= 2 * smoothed["sigma_yaw"].to_numpy()).mean() > 0.95
