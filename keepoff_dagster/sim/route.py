"""The vehicle's route: long stretches along driven paths, crossings of the grass, and back.

Turned into true poses at 100 Hz with a smooth speed profile in the configured range and
turns no sharper than the yaw-rate limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.special import ndtr

from keepoff_dagster.sim.config import VehicleConfig
from keepoff_dagster.sim.world import GravelPath, raster_at
from keepoff_dagster.trajectory.frames import vehicle_to_world

POSE_RATE_HZ = 100.0
STEP_M = 0.5


@dataclass(frozen=True)
class Trajectory:
    """True vehicle poses: time (s from the sequence start), x east, y north, yaw CCW from east, speed."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Interpolated (x, y, yaw) at times t (seconds); yaw is unwrapped, so interpolation is safe."""
        return np.interp(t, self.t, self.x), np.interp(t, self.t, self.y), np.interp(t, self.t, self.yaw)

    def body_points(self, t: np.ndarray, forward: float, right: float) -> tuple[np.ndarray, np.ndarray]:
        """World position of a point fixed on the vehicle (x forward, y right) at times t."""
        return vehicle_to_world(*self.at(t), forward, right)


def _offset_points(path: GravelPath, offset: float) -> np.ndarray:
    tangent = np.gradient(path.points, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    return path.points + offset * np.stack([-tangent[:, 1], tangent[:, 0]], axis=-1)


def _crosses(path_id: np.ndarray, start: np.ndarray, end: np.ndarray, forbidden: set[int], size: float) -> bool:
    """Whether the straight segment passes over a forbidden (never-driven) path."""
    samples = np.linspace(start, end, max(2, int(np.linalg.norm(end - start) / 0.2)))
    return bool(np.isin(raster_at(path_id, samples, size, size / path_id.shape[0]), list(forbidden)).any())


def plan_route(
    paths: list[GravelPath],
    path_id: np.ndarray,
    rng: np.random.Generator,
    config: VehicleConfig,
    length_m: float,
    size_m: float,
    start_by_undriven: bool = False,
) -> np.ndarray:
    """Centre-line waypoints ([M, 2], 0.5 m apart, smoothed) of a route of about `length_m` metres.

    Follows a driven path for a stretch, then crosses the grass to another driven path (never
    over a never-driven one); at a dead end with nowhere to cross to, it turns round on a U-turn.
    With `start_by_undriven` it starts where a driven path passes closest to a never-driven one,
    so the first scans see a path no wheel labels.
    """
    driven = [k for k, p in enumerate(paths) if p.driven]
    forbidden = {k + 1 for k, p in enumerate(paths) if not p.driven}
    half = size_m / 2 - 15
    pieces: list[np.ndarray] = []
    total = 0.0
    k = driven[rng.integers(len(driven))]
    inside = np.flatnonzero(np.all(np.abs(paths[k].points) < half, axis=1))
    i = int(rng.choice(inside)) if len(inside) else len(paths[k].points) // 2
    direction = int(rng.choice([-1, 1]))
    undriven = [p.points for p in paths if not p.driven]
    if start_by_undriven and undriven:
        k, i = _closest_to(paths, driven, np.concatenate(undriven), half)
    offset = 0.0
    while total < length_m:
        path = paths[k]
        lane = _offset_points(path, offset)
        n = int(rng.uniform(*config.path_stretch_m) / STEP_M)
        idx = np.arange(i, i + direction * n, direction)
        idx = idx[(idx >= 0) & (idx < len(lane))]
        idx = idx[np.cumprod(np.all(np.abs(lane[idx]) < half, axis=1)).astype(bool)]
        at_end = len(idx) < n
        if len(idx) > 1:
            pieces.append(lane[idx])
            total += len(idx) * STEP_M
            i = int(idx[-1])
        here = pieces[-1][-1] if pieces else lane[i]
        crossing = _find_crossing(
            paths, driven, path_id, forbidden, here, config.grass_crossing_m, half, size_m, rng, wide=at_end
        )
        if crossing is not None:
            k, i, line = crossing
            pieces.append(line)
            total += len(line) * STEP_M
            direction = int(rng.choice([-1, 1]))
            offset = rng.uniform(-1, 1) * max(0.0, paths[k].width_m / 2 - 0.6)
        elif at_end or len(idx) <= 1:
            turn = _u_turn(lane, i, direction, radius=2.5)
            pieces.append(turn)
            total += len(turn) * STEP_M
            direction, offset = -direction, -offset
    route = np.vstack(pieces)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))])
    keep = np.concatenate([[True], np.diff(arc) > 1e-6])
    route, arc = route[keep], arc[keep]
    s = np.arange(0, arc[-1], STEP_M)
    route = np.stack([np.interp(s, arc, route[:, 0]), np.interp(s, arc, route[:, 1])], axis=-1)
    return gaussian_filter1d(route, 4.0, axis=0, mode="nearest")  # round the corners: ~2 m


def _closest_to(paths: list[GravelPath], driven: list[int], points: np.ndarray, half: float) -> tuple[int, int]:
    """(path, point index) of the driven paths' point inside `half` of the centre nearest to any of `points`."""
    best = (np.inf, driven[0], len(paths[driven[0]].points) // 2)
    for k in driven:
        inside = np.flatnonzero(np.all(np.abs(paths[k].points) < half, axis=1))
        if len(inside):
            d = np.min(np.linalg.norm(paths[k].points[inside, None] - points[None, ::4], axis=-1), axis=1)
            m = int(np.argmin(d))
            best = min(best, (float(d[m]), k, int(inside[m])))
    return best[1], best[2]


def _find_crossing(
    paths: list[GravelPath],
    driven: list[int],
    path_id: np.ndarray,
    forbidden: set[int],
    here: np.ndarray,
    distance_m: tuple[float, float],
    half: float,
    size_m: float,
    rng: np.random.Generator,
    wide: bool,
) -> tuple[int, int, np.ndarray] | None:
    """A straight run over the grass from `here` to a point on a driven path, or None."""
    lo, hi = distance_m
    hi = 2 * hi if wide else hi
    candidates = []
    for j in driven:
        d = np.linalg.norm(paths[j].points - here, axis=1)
        near = np.flatnonzero((d > lo) & (d < hi) & np.all(np.abs(paths[j].points) < half, axis=1))
        candidates += [(j, int(m)) for m in near[:: max(1, len(near) // 8)]]
    rng.shuffle(candidates)
    for j, m in candidates:
        target = paths[j].points[m]
        if not _crosses(path_id, here, target, forbidden, size_m) and not _touches_others(path_id, here, target, size_m):
            return j, m, np.linspace(here, target, max(2, int(np.linalg.norm(target - here) / STEP_M)))
    return None


def _u_turn(lane: np.ndarray, i: int, direction: int, radius: float) -> np.ndarray:
    """A half circle from the lane point i, turning left, ending heading back the other way."""
    forward = direction * (lane[min(i + 1, len(lane) - 1)] - lane[max(i - 1, 0)])
    forward /= max(np.linalg.norm(forward), 1e-9)
    left = np.array([-forward[1], forward[0]])
    centre = lane[i] + radius * left
    angles = np.linspace(0, np.pi, max(3, int(np.pi * radius / STEP_M)))
    return centre - radius * (np.cos(angles)[:, None] * left - np.sin(angles)[:, None] * forward)


def _touches_others(path_id: np.ndarray, start: np.ndarray, end: np.ndarray, size: float) -> bool:
    """Whether a grass crossing runs along gravel for more than a few metres (it should cross grass)."""
    samples = np.linspace(start, end, max(2, int(np.linalg.norm(end - start) / 0.5)))[4:-4]
    if len(samples) == 0:
        return False
    return float(np.mean(raster_at(path_id, samples, size, size / path_id.shape[0]) > 0)) > 0.5


def drive(route: np.ndarray, config: VehicleConfig, duration_s: float, rng: np.random.Generator) -> Trajectory:
    """True poses at 100 Hz along the route: speed wanders smoothly in range and slows for bends."""
    seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    heading = np.unwrap(np.arctan2(np.gradient(route[:, 1]), np.gradient(route[:, 0])))
    curvature = np.abs(np.gradient(heading) / np.maximum(np.gradient(arc), 1e-6))
    lo, hi = config.speed_mps
    wander = gaussian_filter1d(rng.standard_normal(len(arc)), 24.0)  # changes over ~12 m
    speed = lo + (hi - lo) * ndtr(wander / wander.std())
    speed = np.minimum(speed, np.radians(config.max_yaw_rate_dps) / np.maximum(curvature, 1e-6))
    speed = np.clip(gaussian_filter1d(speed, 4.0), lo, hi)
    time_at = np.concatenate([[0.0], np.cumsum(seg / (0.5 * (speed[1:] + speed[:-1])))])
    if time_at[-1] < duration_s:
        raise ValueError(f"route of {arc[-1]:.0f} m lasts {time_at[-1]:.0f} s, shorter than {duration_s} s")
    t = np.arange(0.0, duration_s, 1 / POSE_RATE_HZ)
    s = np.interp(t, time_at, arc)
    return Trajectory(
        t, np.interp(s, arc, route[:, 0]), np.interp(s, arc, route[:, 1]), np.interp(s, arc, heading), np.interp(s, arc, speed)
    )
