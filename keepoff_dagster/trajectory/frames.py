"""The vehicle frame (x forward, y right) and the local world frame (east, north; yaw counter-clockwise from east)."""

from __future__ import annotations

import numpy as np


def vehicle_to_world(
    x: np.ndarray | float, y: np.ndarray | float, yaw: np.ndarray | float, forward: np.ndarray | float, right: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray]:
    """World (east, north) of vehicle-frame points (forward, right) at poses (x, y, yaw); arrays broadcast."""
    c, s = np.cos(yaw), np.sin(yaw)
    return x + forward * c + right * s, y + forward * s - right * c


def world_to_vehicle(east: np.ndarray, north: np.ndarray, pose: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """(forward, right) metres of world points in the frame of a pose (x, y, yaw): the inverse of vehicle_to_world."""
    x0, y0, yaw = pose
    de, dn = np.asarray(east) - x0, np.asarray(north) - y0
    c, s = np.cos(yaw), np.sin(yaw)
    return de * c + dn * s, de * s - dn * c
