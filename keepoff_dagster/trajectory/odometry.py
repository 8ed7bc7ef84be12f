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
