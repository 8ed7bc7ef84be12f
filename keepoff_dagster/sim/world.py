"""The park tile: grass crossed by spline gravel paths, an asphalt edge, obstacles and walkers.

Local frame: x east, y north (metres), the tile centred on (0, 0). Rasters are indexed
[row, col] = [(y + size/2) / res, (x + size/2) / res], so row 0 is the south edge.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
from scipy.interpolate import splev, splprep
from scipy.ndimage import gaussian_filter
from scipy.special import gammaincinv, gammaln, ndtr

from keepoff_dagster.formats.sequence import TERRAINS
from keepoff_dagster.sim.config import RadarSimConfig, WorldConfig

GRASS, GRAVEL, ASPHALT = (TERRAINS.index(name) for name in ("grass", "gravel", "asphalt"))  # raster codes
HEDGE, BENCH = 1, 2
TREE, LAMP = 1, 2
TEXTURE_RESOLUTION_M = 0.25
VEGETATION_RESOLUTION_M = 2.0
QUANTILE_REACH = 5.5  # the texture's quantile table covers standard normal values within this; scipy beyond (rare)
QUANTILE_KNOTS = 1 << 14
QUANTILE_BLOCK = 1 << 18


@dataclass(frozen=True)
class GravelPath:
    """A gravel path: dense centre-line points (POINT_SPACING_M apart) and a constant width."""

    points: np.ndarray
    width_m: float
    kind: str  # main | side
    driven: bool = True


@dataclass(frozen=True)
class Walker:
    """A pedestrian pacing a polyline back and forth at constant speed."""

    points: np.ndarray
    speed_mps: float
    phase_m: float

    def position(self, t_s: np.ndarray) -> np.ndarray:
        """[len(t), 2] positions at times t (seconds)."""
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        s = np.mod(self.phase_m + self.speed_mps * np.asarray(t_s), 2 * arc[-1])
        s = np.where(s > arc[-1], 2 * arc[-1] - s, s)  # back and forth
        return np.stack([np.interp(s, arc, self.points[:, 0]), np.interp(s, arc, self.points[:, 1])], axis=-1)


@dataclass
class World:
    """Everything true about a tile; the sensors sample it, ground truth is drawn from it."""

    size_m: float
    resolution_m: float
    terrain: np.ndarray  # uint8 GRASS | GRAVEL | ASPHALT
    path_id: np.ndarray  # uint8: 0 none, k = paths[k - 1]
    paths: list[GravelPath]
    blockers: np.ndarray  # uint8 raster obstacles: HEDGE | BENCH
    circles: np.ndarray  # [N, 4]: x, y, radius, kind (TREE | LAMP)
    walkers: list[Walker]
    texture: np.ndarray  # float32 gamma texture (mean 1) at TEXTURE_RESOLUTION_M
    vegetation_db: np.ndarray  # float32 slow grass backscatter variation at VEGETATION_RESOLUTION_M
    footprint: np.ndarray = field(init=False)  # uint8 1 on any obstacle (hedge, bench, trunk, post)

    def __post_init__(self) -> None:
        footprint = self.blockers > 0
        canvas = footprint.astype(np.uint8)
        for x, y, radius, _ in self.circles:
            row, col = self.to_pixel(np.array([x]), np.array([y]))
            cv2.circle(
                canvas, (int(col[0] * 16), int(row[0] * 16)), max(1, int(radius / self.resolution_m * 16)), 1, -1, cv2.LINE_8, 4
            )
        self.footprint = canvas

    @property
    def cells(self) -> int:
        return self.terrain.shape[0]

    def to_pixel(self, x: np.ndarray, y: np.ndarray, resolution: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Fractional (row, col) of local points in a raster of `resolution` (default the tile's)."""
        res = resolution or self.resolution_m
        return (np.asarray(y) + self.size_m / 2) / res - 0.5, (np.asarray(x) + self.size_m / 2) / res - 0.5

    def sample(
        self,
        raster: np.ndarray,
        x: np.ndarray,
        y: np.ndarray,
        *,
        resolution: float | None = None,
        nearest: bool = True,
        outside: float = 0.0,
    ) -> np.ndarray:
        """Look a raster up at local points (nearest or bilinear), `outside` beyond the tile."""
        source = raster if raster.dtype in (np.uint8, np.float32) else raster.astype(np.float32)
        interpolation = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        return self._remap(source, x, y, resolution or self.resolution_m, interpolation, cv2.BORDER_CONSTANT, outside)

    def sample_ground(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(terrain, grass beyond the tile; blockers, none beyond it) at local points: the same cells, found once."""
        col, row = self._maps(x, y, self.resolution_m)
        terrain = cv2.remap(self.terrain, col, row, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=GRASS)
        blockers = cv2.remap(self.blockers, col, row, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return terrain.reshape(np.shape(x)), blockers.reshape(np.shape(x))

    def sample_texture(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(gamma texture, linear mean 1; vegetation variation, dB) at local points; both repeat beyond the tile."""
        texture = self._remap(self.texture, x, y, TEXTURE_RESOLUTION_M, cv2.INTER_LINEAR, cv2.BORDER_WRAP)
        vegetation = self._remap(self.vegetation_db, x, y, VEGETATION_RESOLUTION_M, cv2.INTER_LINEAR, cv2.BORDER_WRAP)
        return texture, vegetation

    def _maps(self, x: np.ndarray, y: np.ndarray, resolution: float) -> tuple[np.ndarray, np.ndarray]:
        """cv2.remap's float32 (column, row) maps of local points of any shape (OpenCV wants 2-D maps)."""
        x = np.asarray(x)
        row, col = self.to_pixel(x, np.asarray(y), resolution)
        flat = (-1, 1) if x.ndim != 2 else x.shape
        return col.astype(np.float32, copy=False).reshape(flat), row.astype(np.float32, copy=False).reshape(flat)

    def _remap(
        self,
        source: np.ndarray,
        x: np.ndarray,
        y: np.ndarray,
        resolution: float,
        interpolation: int,
        border: int,
        value: float = 0.0,
    ) -> np.ndarray:
        """cv2.remap of points of any shape."""
        col, row = self._maps(x, y, resolution)
        return cv2.remap(source, col, row, interpolation, borderMode=border, borderValue=value).reshape(np.shape(x))


def raster_at(raster: np.ndarray, points: np.ndarray, size_m: float, cell_m: float) -> np.ndarray:
    """Nearest-cell values of a tile raster at local points [n, 2] (x east, y north); edges clamp."""
    n = raster.shape[0]
    idx = np.clip(((points + size_m / 2) / cell_m).astype(int), 0, n - 1)
    return raster[idx[:, 1], idx[:, 0]]


POINT_SPACING_M = 0.5  # a path's centre-line points


def _spline(control: np.ndarray, spacing: float = POINT_SPACING_M) -> np.ndarray:
    """A smooth cubic B-spline through control points, sampled every `spacing` metres."""
    keep = np.concatenate([[True], np.linalg.norm(np.diff(control, axis=0), axis=1) > 1e-3])
    control = control[keep]
    tck, _ = splprep(control.T, s=0, k=min(3, len(control) - 1))
    dense = np.stack(splev(np.linspace(0, 1, 4000), tck), axis=-1)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    s = np.arange(0.0, arc[-1], spacing)
    return np.stack([np.interp(s, arc, dense[:, 0]), np.interp(s, arc, dense[:, 1])], axis=-1)


def _wandering_line(
    rng: np.random.Generator, start: np.ndarray, heading: float, length: float, step: float = 15.0, turn_sigma: float = 0.3
) -> np.ndarray:
    """Control points of a smoothly wandering line: a random walk of the heading."""
    n = max(3, int(length / step) + 1)
    headings = heading + np.cumsum(rng.normal(0, turn_sigma, n - 1))
    steps = np.stack([np.cos(headings), np.sin(headings)], axis=-1) * (length / (n - 1))
    return np.vstack([start, start + np.cumsum(steps, axis=0)])


def _main_path(rng: np.random.Generator, half: float) -> np.ndarray:
    """A path crossing the tile from one edge to another, bending on the way."""
    side = rng.integers(4)
    t = rng.uniform(-0.8, 0.8) * half
    starts = [(-half - 5, t), (half + 5, t), (t, -half - 5), (t, half + 5)]
    headings = [0.0, np.pi, np.pi / 2, -np.pi / 2]
    start = np.array(starts[side])
    return _wandering_line(rng, start, headings[side] + rng.normal(0, 0.35), 2 * half * rng.uniform(1.0, 1.3), turn_sigma=0.22)


def _nearest_on(paths: list[GravelPath], point: np.ndarray) -> tuple[float, np.ndarray]:
    best = (np.inf, point)
    for path in paths:
        d = np.linalg.norm(path.points - point, axis=1)
        i = int(np.argmin(d))
        if d[i] < best[0]:
            best = (float(d[i]), path.points[i])
    return best


def generate_paths(config: WorldConfig, rng: np.random.Generator) -> list[GravelPath]:
    """Main paths across the tile, then side paths branching off them: junctions, bends, dead ends."""
    half = config.size_m / 2
    paths = [
        GravelPath(_spline(_main_path(rng, half)), float(rng.uniform(*config.path_width_m)), "main")
        for _ in range(config.main_paths)
    ]
    for _ in range(config.side_paths):
        parent = paths[rng.integers(len(paths))]
        inside = np.all(np.abs(parent.points) < half * 0.8, axis=1)
        candidates = np.flatnonzero(inside[1:-1]) + 1
        if len(candidates) == 0:
            continue
        i = int(rng.choice(candidates))
        tangent = parent.points[i + 1] - parent.points[i - 1]
        heading = np.arctan2(tangent[1], tangent[0]) + rng.choice([-1, 1]) * rng.uniform(0.7, 1.6)
        control = _wandering_line(rng, parent.points[i], heading, rng.uniform(40, 130), step=12.0, turn_sigma=0.35)
        distance, target = _nearest_on(paths, control[-1])
        if rng.random() < 0.5 and distance < 30:
            control = np.vstack([control, target])  # ends at a junction; otherwise a dead end
        paths.append(GravelPath(_spline(control), float(rng.uniform(*config.path_width_m)), "side"))
    return paths


def _draw_polyline(canvas: np.ndarray, points: np.ndarray, width_m: float, value: int, world_size: float, res: float) -> None:
    pixels = np.round(((points + world_size / 2) / res - 0.5) * 16).astype(np.int32)
    cv2.polylines(canvas, [pixels.reshape(-1, 1, 2)], False, value, max(1, round(width_m / res)), cv2.LINE_8, 4)


def rasterise_ground(config: WorldConfig, paths: list[GravelPath], rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Terrain and path-id rasters; never-driven paths are drawn first so shared junctions count as driven."""
    n = round(config.size_m / config.resolution_m)
    terrain = np.zeros((n, n), np.uint8)
    path_id = np.zeros((n, n), np.uint8)
    if rng.random() < config.asphalt_probability:
        width = round(rng.uniform(*config.asphalt_width_m) / config.resolution_m)
        edge = rng.integers(4)
        wobble = (np.sin(np.linspace(0, rng.uniform(1, 3) * np.pi, n)) * rng.uniform(0, 4) / config.resolution_m).astype(int)
        for k in range(n):
            w = max(1, width + wobble[k])
            if edge == 0:
                terrain[:w, k] = ASPHALT
            elif edge == 1:
                terrain[n - w :, k] = ASPHALT
            elif edge == 2:
                terrain[k, :w] = ASPHALT
            else:
                terrain[k, n - w :] = ASPHALT
    order = sorted(range(len(paths)), key=lambda k: paths[k].driven)
    for k in order:
        _draw_polyline(path_id, paths[k].points, paths[k].width_m, k + 1, config.size_m, config.resolution_m)
    terrain[path_id > 0] = GRAVEL
    return terrain, path_id


def _gamma_field(rng: np.random.Generator, shape: tuple[int, int], correlation_cells: float, gamma_shape: float) -> np.ndarray:
    """A spatially correlated field with gamma(shape k, mean 1) marginals (Gaussian copula)."""
    gaussian = gaussian_filter(rng.standard_normal(shape), correlation_cells, mode="wrap")
    gaussian /= gaussian.std()
    return gamma_quantiles(gaussian, gamma_shape)


@lru_cache(maxsize=4)
def _quantile_table(shape: float) -> tuple[np.ndarray, ...]:
    """Cubic Hermite pieces of log(gammaincinv(shape, ndtr(g)) / shape) between knots of g, each (value, slope, and
    the t**2 and t**3 coefficients in t, the step's fraction), and each step's relative margin: where ndtr's rounding
    near 1 (a float64 the quantile is steep in) strays the ufuncs' own value, and 1e-12 for the table's error and the
    ufuncs' own, both far below that (tests/test_sim_fast_paths.py)."""
    g = np.linspace(-QUANTILE_REACH, QUANTILE_REACH, QUANTILE_KNOTS + 1)
    x = gammaincinv(shape, ndtr(g))
    log_density = (shape - 1) * np.log(x) - x - gammaln(shape)  # the gamma pdf at x
    slope = np.exp(-0.5 * g**2 - 0.5 * np.log(2 * np.pi) - log_density) / x * (g[1] - g[0])  # d log x per step
    value = np.log(x / shape)
    rise = np.diff(value)
    square = 3 * rise - 2 * slope[:-1] - slope[1:]
    cube = slope[:-1] + slope[1:] - 2 * rise
    stray = 8 * np.finfo(np.float64).eps / (np.exp(log_density) * x)  # ndtr's rounding, through the quantile's slope
    return value[:-1], slope[:-1], square, cube, np.maximum(stray[:-1], stray[1:]) + 1e-12


def _table_quantiles(gaussian: np.ndarray, shape: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The table's float64 quantiles of standard normal values, the relative margin within which the ufuncs' value
    lies (`_quantile_table`), and the values the table does not cover."""
    value, slope, square, cube, margin = _quantile_table(float(shape))
    step = (gaussian + QUANTILE_REACH) * (QUANTILE_KNOTS / (2 * QUANTILE_REACH))
    knot = np.clip(np.floor(step), 0, QUANTILE_KNOTS - 1).astype(np.intp)
    t = step - knot
    quantile = np.exp(value[knot] + t * (slope[knot] + t * (square[knot] + t * cube[knot])))
    return quantile, margin[knot], (t < 0) | (t > 1) | ~np.isfinite(quantile)


def gamma_quantiles(gaussian: np.ndarray, shape: float) -> np.ndarray:
    """float32 (gammaincinv(shape, ndtr(g)) / shape) of standard normal values, the same to the bit as those ufuncs
    (a microsecond a value) at a tenth of their cost: a table, and the ufuncs themselves for the values whose float32
    the margin leaves in doubt (1 in 10**4 or so) and those beyond the table. In blocks of QUANTILE_BLOCK values, so
    that the table's temporaries take no more memory than the ufuncs' did."""
    out = np.empty(gaussian.shape, np.float32)
    flat, into = gaussian.reshape(-1), out.reshape(-1)
    for start in range(0, flat.size, QUANTILE_BLOCK):
        block = flat[start : start + QUANTILE_BLOCK]
        quantile, margin, beyond = _table_quantiles(block, shape)
        below, above = (quantile * (1 - margin)).astype(np.float32), (quantile * (1 + margin)).astype(np.float32)
        unsure = (below != above) | beyond
        above[unsure] = (gammaincinv(shape, ndtr(block[unsure])) / shape).astype(np.float32)
        into[start : start + QUANTILE_BLOCK] = above
    return out


def place_obstacles(
    config: WorldConfig, world_keepout: np.ndarray, paths: list[GravelPath], rng: np.random.Generator, res: float
) -> tuple[np.ndarray, np.ndarray]:
    """Trees in clusters and avenues, lamp posts and benches by paths, hedges; none inside `world_keepout`."""
    half = config.size_m / 2
    n = world_keepout.shape[0]

    def free(points: np.ndarray) -> np.ndarray:
        inside = np.all(np.abs(points) < half, axis=1)
        return inside & ~raster_at(world_keepout, points, config.size_m, res)

    circles = []
    for _ in range(config.tree_clusters):
        centre = rng.uniform(-half, half, 2)
        count = rng.integers(config.trees_per_cluster[0], config.trees_per_cluster[1] + 1)
        trunks = centre + rng.normal(0, config.tree_cluster_spread_m, (count, 2))
        trunks = trunks[free(trunks)]
        radii = rng.uniform(*config.tree_radius_m, len(trunks))
        circles += [(x, y, r, TREE) for (x, y), r in zip(trunks, radii, strict=True)]
    main = [p for p in paths if p.kind == "main"]
    avenue_points = int(config.avenue_length_m / POINT_SPACING_M)
    avenue_step = int(config.avenue_tree_spacing_m / POINT_SPACING_M)
    for _ in range(config.avenues if main else 0):
        path = main[rng.integers(len(main))]
        start = rng.integers(0, max(1, len(path.points) - avenue_points))
        pts = path.points[start : start + avenue_points : avenue_step]
        tangent = np.gradient(pts, axis=0)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=-1) / np.linalg.norm(tangent, axis=1, keepdims=True)
        for side in (-1, 1):
            trunks = pts + side * normal * (path.width_m / 2 + config.avenue_offset_m)
            trunks = trunks[free(trunks)]
            circles += [(x, y, rng.uniform(*config.avenue_tree_radius_m), TREE) for x, y in trunks]
    lamp_path = paths[0]
    step = max(1, int(config.lamp_spacing_m / POINT_SPACING_M))
    pts = lamp_path.points[::step]
    tangent = np.gradient(lamp_path.points, axis=0)[::step]
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=-1) / np.linalg.norm(tangent, axis=1, keepdims=True)
    lamps = pts + normal * (lamp_path.width_m / 2 + config.lamp_offset_m)
    circles += [(x, y, config.lamp_radius_m, LAMP) for x, y in lamps[free(lamps)]]

    blockers = np.zeros((n, n), np.uint8)
    for _ in range(config.benches):
        path = paths[rng.integers(len(paths))]
        i = rng.integers(1, len(path.points) - 1)
        tangent = path.points[i + 1] - path.points[i - 1]
        tangent /= np.linalg.norm(tangent)
        side = rng.choice([-1, 1])
        centre = path.points[i] + np.array([-tangent[1], tangent[0]]) * side * (path.width_m / 2 + config.bench_offset_m)
        if not free(centre[None])[0]:
            continue
        ends = np.stack([centre - tangent * config.bench_length_m / 2, centre + tangent * config.bench_length_m / 2])
        _draw_polyline(blockers, ends, config.bench_depth_m, BENCH, config.size_m, res)
    for _ in range(config.hedges):
        start = rng.uniform(-half * config.hedge_extent_share, half * config.hedge_extent_share, 2)
        heading = rng.uniform(0, 2 * np.pi)
        length = rng.uniform(*config.hedge_length_m)  # drawn after the heading, as the park's seeds expect
        line = _spline(_wandering_line(rng, start, heading, length, config.hedge_step_m, config.hedge_turn_sigma))
        if free(line).all():
            _draw_polyline(blockers, line, config.hedge_depth_m, HEDGE, config.size_m, res)
    return np.asarray(circles, dtype=np.float64).reshape(-1, 4), blockers


def generate_walkers(config: WorldConfig, paths: list[GravelPath], rng: np.random.Generator) -> list[Walker]:
    """Pedestrians at about 1.2 m/s: most along paths, some across the grass."""
    half = config.size_m / 2
    walkers = []
    for _ in range(config.pedestrians):
        if rng.random() < 0.7:
            path = paths[rng.integers(len(paths))]
            start = rng.integers(0, max(1, len(path.points) - 200))
            line = path.points[start : start + 200] + rng.normal(0, path.width_m / 6, 2)
        else:
            a = rng.uniform(-half, half, 2)
            line = np.stack([a, a + rng.normal(0, 40, 2)])
        walkers.append(Walker(line, float(rng.normal(config.pedestrian_speed_mps, 0.15)), float(rng.uniform(0, 100))))
    return walkers


def generate_world(config: WorldConfig, radar: RadarSimConfig, rng: np.random.Generator, plan_route) -> tuple[World, np.ndarray]:
    """Build a tile and the vehicle's route on it (obstacles keep clear of the route).

    `plan_route(paths, terrain_raster, rng)` returns the route's [M, 2] centre-line points.
    """
    paths = generate_paths(config, rng)
    undriven = 1 + int(rng.integers(len(paths) - 1)) if len(paths) > 1 else 0
    paths = [GravelPath(p.points, p.width_m, p.kind, driven=(k != undriven)) for k, p in enumerate(paths)]
    terrain, path_id = rasterise_ground(config, paths, rng)
    route = plan_route(paths, path_id, rng)
    res = config.resolution_m
    keepout = np.zeros_like(terrain)
    _draw_polyline(keepout, route, 4.0, 1, config.size_m, res)
    keepout = keepout.astype(bool) | (terrain != GRASS)
    grown = cv2.dilate((terrain != GRASS).astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    circles, blockers = place_obstacles(config, keepout | grown, paths, rng, res)
    n_tex = round(config.size_m / TEXTURE_RESOLUTION_M)
    texture = _gamma_field(rng, (n_tex, n_tex), radar.texture_correlation_m / TEXTURE_RESOLUTION_M / 2, radar.texture_shape)
    n_veg = round(config.size_m / VEGETATION_RESOLUTION_M)
    vegetation = gaussian_filter(
        rng.standard_normal((n_veg, n_veg)), radar.vegetation_scale_m / VEGETATION_RESOLUTION_M / 2, mode="wrap"
    )
    vegetation = (vegetation / vegetation.std() * radar.vegetation_std_db).astype(np.float32)
    world = World(
        config.size_m, res, terrain, path_id, paths, blockers, circles, generate_walkers(config, paths, rng), texture, vegetation
    )
    return world, route
