"""GPS and visual odometry fused into the vehicle's trajectory: an EKF, then an RTS smoother.

State: east, north (m), heading (rad, CCW from east), speed (m/s), the VO's scale and
yaw-rate bias, which GPS makes observable over a drive, and the GPS's own slowly wandering
error (east, north: a first-order Gauss-Markov process), so that correlated fixes are not
taken for independent ones and the heading's uncertainty stays honest. VO increments drive the
prediction on a time grid that also holds every GPS epoch; GPS fixes correct it with the
receiver's sigmas, after a Mahalanobis gate that rejects outliers. Dropouts
are ridden through on VO alone. Labelling is offline, so the smoothed trajectory is the one to use.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from keepoff_dagster.trajectory.geodesy import LocalFrame
from keepoff_dagster.trajectory.odometry import integrate_vo

X, Y, YAW, SPEED, SCALE, BIAS, GPS_EAST, GPS_NORTH = range(8)


@dataclass(frozen=True)
class FusionConfig:
    """Noise and gating of the filter (units: metres, radians, seconds)."""

    gps_sigma_scale: float = 1.5
    gate_chi2: float = 13.8  # 99.9 % for two degrees of freedom
    vo_step_sigma: float = 0.02  # of each translation step
    vo_step_floor_m: float = 0.005
    vo_yaw_sigma_rad: float = 0.002
    scale_walk: float = 1e-4  # per second
    bias_walk_rad_s: float = 1e-5  # per second
    initial_yaw_sigma_rad: float = 0.2
    initial_scale_sigma: float = 0.03
    initial_bias_sigma_rad_s: float = np.radians(0.2)
    alignment_distance_m: float = 15.0
    gps_bias_sigma_m: float = 1.0  # the receiver's slowly wandering error (first-order Gauss-Markov), per axis
    gps_bias_time_s: float = 15.0


def _wrap(angle: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def _relative_steps(vo_path: pd.DataFrame, grid_us: np.ndarray) -> np.ndarray:
    """VO increments between consecutive grid times: [n - 1, 3] forward, right (m), counter-clockwise yaw (rad)."""
    t = vo_path["timestamp"].to_numpy()
    x, y = np.interp(grid_us, t, vo_path["x"]), np.interp(grid_us, t, vo_path["y"])
    yaw = np.interp(grid_us, t, np.unwrap(vo_path["yaw"]))
    dx, dy = np.diff(x), np.diff(y)
    c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    return np.stack([dx * c + dy * s, -(-dx * s + dy * c), np.diff(yaw)], axis=1)


def _initial_heading(gps_xy: np.ndarray, gps_us: np.ndarray, vo_path: pd.DataFrame, distance: float) -> float:
    """The rotation from the VO's frame to the world: a least-squares (2-D Kabsch) fit of the VO path onto the GPS fixes.

    It uses every fix of the first `distance` metres the VO travels (all of them on a shorter
    drive). Comparing two fixes' course alone is at the mercy of their noise on a short or
    winding drive: 123 degrees off on the tiny preset's 24 s seed-0 drive, where this is 1.
    """
    t = vo_path["timestamp"].to_numpy()
    travelled = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(vo_path["x"]), np.diff(vo_path["y"])))])
    inside = (gps_us >= t[0]) & (gps_us <= t[-1]) & (np.interp(gps_us, t, travelled) <= distance)
    if inside.sum() < 3:
        inside = (gps_us >= t[0]) & (gps_us <= t[-1])
    vo_xy = np.stack([np.interp(gps_us[inside], t, vo_path["x"]), np.interp(gps_us[inside], t, vo_path["y"])], axis=1)
    a, b = vo_xy - vo_xy.mean(axis=0), gps_xy[inside] - gps_xy[inside].mean(axis=0)
    return float(np.arctan2(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])))


def _motion(x: np.ndarray, step: np.ndarray, dt: float, decay: float) -> tuple[np.ndarray, np.ndarray]:
    """Predicted state after a VO step (the GPS bias decaying by `decay`), and the Jacobian of the motion model."""
    forward, right, d_yaw_vo = step
    scale, bias = x[SCALE], x[BIAS]
    d_yaw = d_yaw_vo - bias * dt
    heading = x[YAW] + d_yaw / 2
    c, s = np.cos(heading), np.sin(heading)
    east = scale * (forward * c + right * s)
    north = scale * (forward * s - right * c)
    out = x.copy()
    out[X] += east
    out[Y] += north
    out[YAW] = x[YAW] + d_yaw
    out[SPEED] = scale * np.hypot(forward, right) / max(dt, 1e-6)
    out[[GPS_EAST, GPS_NORTH]] *= decay
    jac = np.eye(len(x))
    jac[GPS_EAST, GPS_EAST] = jac[GPS_NORTH, GPS_NORTH] = decay
    jac[X, YAW], jac[Y, YAW] = -north, east
    jac[X, SCALE], jac[Y, SCALE] = east / max(scale, 1e-6), north / max(scale, 1e-6)
    jac[X, BIAS], jac[Y, BIAS] = north * dt / 2, -east * dt / 2
    jac[YAW, BIAS] = -dt
    jac[SPEED, :] = 0.0
    jac[SPEED, SCALE] = np.hypot(forward, right) / max(dt, 1e-6)
    return out, jac


def fuse(
    gps_xy: np.ndarray, gps_sigma: np.ndarray, gps_us: np.ndarray, vo: pd.DataFrame, config: FusionConfig = FusionConfig()
) -> tuple[pd.DataFrame, pd.DataFrame, dict[str, int]]:
    """Filter and smooth: (filtered, smoothed) trajectories on the VO + GPS time grid, and gate counts.

    gps_xy [n, 2] local east/north, gps_sigma [n, 2] the receiver's sigmas, gps_us [n] timestamps.
    Columns: timestamp, x, y, yaw, speed, scale, yaw_bias, sigma_xy (m), sigma_yaw (rad).
    """
    vo_path = integrate_vo(vo, 0.0, 0.0, 0.0)
    start, end = max(vo_path["timestamp"].iloc[0], gps_us[0]), vo_path["timestamp"].iloc[-1]
    grid = np.unique(np.concatenate([vo_path["timestamp"].to_numpy(), gps_us]))
    grid = grid[(grid >= start) & (grid <= end)]
    steps = _relative_steps(vo_path, grid)
    fix_at = {int(t): k for k, t in enumerate(gps_us)}

    from filterpy.kalman import ExtendedKalmanFilter  # here: filterpy loads scipy.stats, 1 s for every process loading the graph

    states = GPS_NORTH + 1
    ekf = ExtendedKalmanFilter(dim_x=states, dim_z=2)
    first = fix_at.get(int(grid[0]), 0)
    ekf.x = np.array(
        [
            gps_xy[first, 0],
            gps_xy[first, 1],
            _initial_heading(gps_xy, gps_us, vo_path, config.alignment_distance_m),
            0.0,
            1.0,
            0.0,
            0.0,
            0.0,
        ]
    )
    ekf.P = np.diag(
        [
            (config.gps_sigma_scale * gps_sigma[first, 0]) ** 2,
            (config.gps_sigma_scale * gps_sigma[first, 1]) ** 2,
            config.initial_yaw_sigma_rad**2,
            1.0,
            config.initial_scale_sigma**2,
            config.initial_bias_sigma_rad_s**2,
            config.gps_bias_sigma_m**2,
            config.gps_bias_sigma_m**2,
        ]
    )
    h = np.zeros((2, states))
    h[0, X] = h[1, Y] = h[0, GPS_EAST] = h[1, GPS_NORTH] = 1.0
    n = len(grid)
    filtered, covariances = np.zeros((n, states)), np.zeros((n, states, states))
    predicted, predicted_cov, jacobians = np.zeros((n, states)), np.zeros((n, states, states)), np.zeros((n, states, states))
    counts = {"gps_used": 0, "gps_rejected": 0}
    for k in range(n):
        if k > 0:
            dt = (grid[k] - grid[k - 1]) / 1e6
            decay = np.exp(-dt / config.gps_bias_time_s)
            ekf.x, jac = _motion(ekf.x, steps[k - 1], dt, decay)
            step_len = np.hypot(*steps[k - 1, :2])
            q = np.diag(
                [(config.vo_step_sigma * step_len + config.vo_step_floor_m) ** 2] * 2
                + [
                    config.vo_yaw_sigma_rad**2 * max(dt / 0.1, 1e-3),
                    0.05,
                    config.scale_walk**2 * dt,
                    config.bias_walk_rad_s**2 * dt,
                ]
                + [config.gps_bias_sigma_m**2 * (1 - decay**2)] * 2
            )
            ekf.P = jac @ ekf.P @ jac.T + q
            predicted[k], predicted_cov[k], jacobians[k] = ekf.x, ekf.P, jac
        else:
            predicted[k], predicted_cov[k], jacobians[k] = ekf.x, ekf.P, np.eye(states)
        j = fix_at.get(int(grid[k]))
        if j is not None:
            r = np.diag((config.gps_sigma_scale * gps_sigma[j]) ** 2)
            innovation = gps_xy[j] - h @ ekf.x
            s = h @ ekf.P @ h.T + r
            if innovation @ np.linalg.solve(s, innovation) <= config.gate_chi2:
                ekf.update(gps_xy[j], HJacobian=lambda _x: h, Hx=lambda x_: h @ x_, R=r)
                counts["gps_used"] += 1
            else:
                counts["gps_rejected"] += 1
        filtered[k], covariances[k] = ekf.x, ekf.P
    smoothed, smoothed_cov = rts_smooth(filtered, covariances, predicted, predicted_cov, jacobians)
    return _frame(grid, filtered, covariances), _frame(grid, smoothed, smoothed_cov), counts


def rts_smooth(
    filtered: np.ndarray, covariances: np.ndarray, predicted: np.ndarray, predicted_cov: np.ndarray, jacobians: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel smoothing of an EKF pass.

    Written here because filterpy's rts_smoother re-predicts with F @ x (linear dynamics); an EKF
    needs the stored nonlinear predictions, and the heading difference wrapped.
    """
    x, p = filtered.copy(), covariances.copy()
    for k in range(len(x) - 2, -1, -1):
        gain = covariances[k] @ jacobians[k + 1].T @ np.linalg.inv(predicted_cov[k + 1])
        difference = x[k + 1] - predicted[k + 1]
        difference[YAW] = _wrap(difference[YAW])
        x[k] = filtered[k] + gain @ difference
        p[k] = covariances[k] + gain @ (p[k + 1] - predicted_cov[k + 1]) @ gain.T
    return x, p


def _frame(grid: np.ndarray, states: np.ndarray, covariances: np.ndarray) -> pd.DataFrame:
    return pd.DataFrame(
        {
            "timestamp": grid,
            "x": states[:, X],
            "y": states[:, Y],
            "yaw": _wrap(states[:, YAW]),
            "speed": states[:, SPEED],
            "scale": states[:, SCALE],
            "yaw_bias": states[:, BIAS],
            "sigma_xy": np.sqrt(np.maximum(covariances[:, X, X] + covariances[:, Y, Y], 0)),
            "sigma_yaw": np.sqrt(np.maximum(covariances[:, YAW, YAW], 0)),
        }
    )


def interpolate_poses(track: pd.DataFrame, timestamps_us: np.ndarray) -> pd.DataFrame:
    """Poses at any timestamps: position linearly, heading on the circle (SE(2)); clamped at the ends."""
    t = track["timestamp"].to_numpy()
    yaw = np.unwrap(track["yaw"].to_numpy())
    return pd.DataFrame(
        {
            "timestamp": np.asarray(timestamps_us),
            "x": np.interp(timestamps_us, t, track["x"]),
            "y": np.interp(timestamps_us, t, track["y"]),
            "yaw": _wrap(np.interp(timestamps_us, t, yaw)),
        }
    )


def gps_in_frame(gps: pd.DataFrame, frame: LocalFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Oxford gps.csv rows as local fixes: east/north [n, 2], their sigmas [n, 2] (east from longitude), timestamps [n]."""
    east, north = frame.to_local(gps["latitude"].to_numpy(), gps["longitude"].to_numpy())
    sigma = gps[["longitude_sigma", "latitude_sigma"]].to_numpy(dtype=np.float64)
    return np.stack([east, north], axis=1), sigma, gps["timestamp"].to_numpy(dtype=np.int64)


def fuse_recording(
    gps: pd.DataFrame, vo: pd.DataFrame, frame: LocalFrame, config: FusionConfig = FusionConfig()
) -> tuple[pd.DataFrame, dict[str, int]]:
    """One sequence's fused trajectory from its gps.csv and vo.csv: the smoothed columns, plus `filtered_x/y/yaw`."""
    xy, sigma, stamps = gps_in_frame(gps, frame)
    filtered, smoothed, counts = fuse(xy, sigma, stamps, vo, config)
    for column in ("x", "y", "yaw", "sigma_xy"):
        smoothed[f"filtered_{column}"] = filtered[column].to_numpy()
    return smoothed, counts
