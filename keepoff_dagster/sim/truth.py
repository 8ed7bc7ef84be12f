"""Ground truth: the "hand-labelled" Cartesian mask of a scan, and the terrain under each wheel."""

from __future__ import annotations

import numpy as np

from keepoff_dagster.formats.cartesian import pixel_coordinates, pixel_ranges
from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE, UNKNOWN
from keepoff_dagster.sim.config import RadarSimConfig
from keepoff_dagster.sim.radar import shadow_and_obstacles
from keepoff_dagster.sim.route import Trajectory
from keepoff_dagster.sim.world import GRAVEL, World
from keepoff_dagster.trajectory.frames import vehicle_to_world


def scan_mask(
    world: World,
    radar: RadarSimConfig,
    pose: tuple[float, float, float],
    t_s: float,
    width: int,
    resolution: float,
    max_range: float,
) -> np.ndarray:
    """Mask in the scan's Cartesian frame at its first-azimuth pose: 1 gravel, 0 other ground,
    255 beyond range, on obstacles (walkers at t_s included) and in radar shadow."""
    x0, y0, yaw = pose
    forward, right = pixel_coordinates(width, resolution)
    east, north = vehicle_to_world(x0, y0, yaw, forward, right)
    terrain = world.sample(world.terrain, east, north)
    mask = np.where(terrain == GRAVEL, ROUTE, NOT_ROUTE).astype(np.uint8)
    obstacle = world.sample(world.footprint.astype(np.uint8), east, north) > 0
    for walker in world.walkers:
        wx, wy = walker.position(np.array([t_s]))[0]
        obstacle |= np.hypot(east - wx, north - wy) < 0.3
    radius = pixel_ranges(width, resolution)
    step = resolution / 2
    shadow_polar, _ = shadow_and_obstacles(world, radar, x0, y0, yaw, t_s, min(max_range, radius.max()) + step, step)
    azimuth = np.mod(np.arctan2(right, forward), 2 * np.pi)
    rows = np.round(azimuth / (2 * np.pi) * shadow_polar.shape[0]).astype(int) % shadow_polar.shape[0]
    cols = np.clip((radius / step - 0.5).round().astype(int), 0, shadow_polar.shape[1] - 1)
    shadow = shadow_polar[rows, cols]
    mask[obstacle | shadow | (radius > max_range)] = UNKNOWN
    return mask


def wheel_terrain(world: World, trajectory: Trajectory, t: np.ndarray, forward: float, right: float) -> np.ndarray:
    """Terrain code under a wheel (a point fixed on the vehicle) at times t."""
    x, y = trajectory.body_points(t, forward, right)
    return world.sample(world.terrain, x, y)
