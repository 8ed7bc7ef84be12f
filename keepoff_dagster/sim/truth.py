"""Ground truth: the "hand-labelled" Cartesian mask of a scan, and the terrain under each wheel."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from keepoff_dagster.formats.cartesian import metric_to_pixel, pixel_coordinates, pixel_ranges
from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE, UNKNOWN
from keepoff_dagster.sim.config import RadarSimConfig
from keepoff_dagster.sim.radar import shadow_and_obstacles
from keepoff_dagster.sim.route import Trajectory
from keepoff_dagster.sim.world import GRAVEL, World
from keepoff_dagster.trajectory.frames import vehicle_to_world, world_to_vehicle

WALKER_RADIUS_M = 0.3  # a pedestrian's footprint in the mask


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
    obstacle = world.sample(world.footprint, east, north) > 0
    for walker in world.walkers:
        wx, wy = walker.position(np.array([t_s]))[0]
        near = _pixels_near(world_to_vehicle(wx, wy, pose), width, resolution)  # a pedestrian covers a few pixels
        obstacle[near] |= np.hypot(east[near] - wx, north[near] - wy) < WALKER_RADIUS_M
    radius = pixel_ranges(width, resolution)
    step = resolution / 2
    shadow_polar, _ = shadow_and_obstacles(world, radar, x0, y0, yaw, t_s, min(max_range, radius.max()) + step, step)
    shadow = shadow_polar[_polar_cells(width, resolution, *shadow_polar.shape)]
    mask[obstacle | shadow | (radius > max_range)] = UNKNOWN
    return mask


def _pixels_near(point: tuple[float, float], width: int, resolution: float) -> tuple[slice, slice]:
    """The block of pixels of a W x W scan within WALKER_RADIUS_M (and a pixel more) of a point (forward, right)."""
    row, col = metric_to_pixel(*point, width, resolution)
    reach = WALKER_RADIUS_M / resolution + 1
    return tuple(slice(max(0, int(np.floor(c - reach))), max(0, int(np.ceil(c + reach)) + 1)) for c in (row, col))


@lru_cache(maxsize=8)
def _polar_cells(width: int, resolution: float, azimuths: int, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """(azimuth, range bin) of a polar map at half the pixel's step nearest each pixel of a W x W scan: the same for
    every scan of a geometry, so computed once."""
    forward, right = pixel_coordinates(width, resolution)
    azimuth = np.mod(np.arctan2(right, forward), 2 * np.pi)
    rows = np.round(azimuth / (2 * np.pi) * azimuths).astype(int) % azimuths
    cols = np.clip((pixel_ranges(width, resolution) / (resolution / 2) - 0.5).round().astype(int), 0, bins - 1)
    return rows, cols


def wheel_terrain(world: World, trajectory: Trajectory, t: np.ndarray, forward: float, right: float) -> np.ndarray:
    """Terrain code under a wheel (a point fixed on the vehicle) at times t."""
    x, y = trajectory.body_points(t, forward, right)
    return world.sample(world.terrain, x, y)
