"""Dead reckoning from Oxford vo.csv relative poses, and the absolute trajectory error."""

from __future__ import annotations

import numpy as np
import pandas as pd


def integrate_vo(vo: pd.DataFrame, x0: float, y0: float, yaw0: float) -> pd.DataFrame:
    """Chain relative poses (x forward, y right, yaw about z down) from a start pose.

    Returns timestamp, x east, y north, yaw CCW from east, one row per frame (the start included).
    Vectorised: headings are a cumulative sum, positions a cumulative sum of rotated steps.
    """
    d_yaw = -vo["yaw"].to_numpy()  # clockwise about z down -> counter-clockwise seen from above
    heading = yaw0 + np.concatenate([[0.0], np.cumsum(d_yaw)])
    forward, right = vo["x"].to_numpy(), vo["y"].to_numpy()
    c, s = np.cos(heading[:-1]), np.sin(heading[:-1])
    east = x0 + np.concatenate([[0.0], np.cumsum(forward * c + right * s)])
    north = y0 + np.concatenate([[0.0], np.cumsum(forward * s - right * c)])
    stamps = np.concatenate([[vo["destination_timestamp"].iloc[0]], vo["source_timestamp"].to_numpy()])
    return pd.DataFrame({"timestamp": stamps, "x": east, "y": north, "yaw": heading})


def absolute_trajectory_error(timestamps_us: np.ndarray, x: np.ndarray, y: np.ndarray, truth: pd.DataFrame) -> float:
    """RMS position error (m) against true poses interpolated at the same timestamps (no alignment)."""
    tx = np.interp(timestamps_us, truth["timestamp"], truth["x"])
    ty = np.interp(timestamps_us, truth["timestamp"], truth["y"])
    return float(np.sqrt(np.mean((np.asarray(x) - tx) ** 2 + (np.asarray(y) - ty) ** 2)))


def trajectory_errors(
    gps_xy: np.ndarray, gps_us: np.ndarray, vo: pd.DataFrame, fused: pd.DataFrame, truth: pd.DataFrame
) -> dict[str, float]:
    """ATE (m) of each way to know where the vehicle was, against the true poses.

    "VO only" is given twice: dead-reckoned from the fused trajectory's first pose (what a
    system without GPS corrections would get) and from the true start pose (a bound no real
    system reaches, since nothing tells it where it starts). Three ratios: the smoothed ATE over
    the GPS alone (the only source whose error stays bounded, so the one a fused trajectory must
    beat on any drive), and over the better single source with either definition of "VO only".
    VO from the fused start borrows the whole drive's GPS through the smoothed start, so on a
    short drive, before VO drifts, it is as good as the fusion by construction.
    """
    stamps = fused["timestamp"].to_numpy()
    start = fused.iloc[0]
    from_fused = integrate_vo(vo, float(start["x"]), float(start["y"]), float(start["yaw"]))
    t0 = truth.iloc[int(np.argmin(np.abs(truth["timestamp"].to_numpy() - vo["destination_timestamp"].iloc[0])))]
    from_truth = integrate_vo(vo, float(t0["x"]), float(t0["y"]), float(t0["yaw"]))
    errors = {
        "gps": absolute_trajectory_error(gps_us, gps_xy[:, 0], gps_xy[:, 1], truth),
        "vo_from_fused_start": absolute_trajectory_error(
            from_fused["timestamp"].to_numpy(), from_fused["x"], from_fused["y"], truth
        ),
        "vo_from_true_start": absolute_trajectory_error(
            from_truth["timestamp"].to_numpy(), from_truth["x"], from_truth["y"], truth
        ),
        "filtered": absolute_trajectory_error(stamps, fused["filtered_x"], fused["filtered_y"], truth),
        "smoothed": absolute_trajectory_error(stamps, fused["x"], fused["y"], truth),
    }
    errors["smoothed_over_gps"] = errors["smoothed"] / errors["gps"]
    errors["smoothed_over_best_single"] = errors["smoothed"] / min(errors["gps"], errors["vo_from_true_start"])
    errors["smoothed_over_best_realisable"] = errors["smoothed"] / min(errors["gps"], errors["vo_from_fused_start"])
    return errors
