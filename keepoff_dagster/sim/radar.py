"""The FMCW scanning radar: one sweep a call, each azimuth from where the vehicle was at its time.

Mean power = terrain backscatter (by terrain, grazing angle and range) x gamma texture x
vegetation variation, times the transmission along the beam (shadows), plus obstacle
returns and their multipath ghosts; blurred by the beam pattern (azimuth) and the range
point-spread; then exponential speckle, receiver noise, and uint8 quantisation in dB.
"""

from __future__ import annotations

import cv2
import numpy as np

from keepoff_dagster.formats.radar import ENCODER_SIZE, RadarScan
from keepoff_dagster.sim.config import RadarSimConfig
from keepoff_dagster.sim.route import Trajectory
from keepoff_dagster.sim.world import ASPHALT, BENCH, GRASS, GRAVEL, HEDGE, LAMP, TREE, World

OPAQUE = 1e-5  # what a fully blocked cell lets through (-50 dB): trunks and benches are opaque
FULL_BLOCK = np.log(OPAQUE)
HALF_POWER = np.log(0.5)  # a cell in radar shadow gets less than half the power: compared in logs, no exp needed
VEGETATION_WEIGHT = np.zeros(3, np.float32)  # how much of the vegetation variation each terrain's backscatter takes
VEGETATION_WEIGHT[[GRASS, GRAVEL, ASPHALT]] = 1.0, 0.5, 0.0


def _db(x: float) -> float:
    return 10 ** (x / 10)


def range_settings(config: RadarSimConfig, range_mode: str) -> tuple[int, float]:
    """(bins, metres a bin) of a range mode."""
    if range_mode == "short":
        return config.short_range_bins, config.short_range_resolution_m
    return config.long_range_bins, config.long_range_resolution_m


def circle_targets(world: World, config: RadarSimConfig) -> tuple[np.ndarray, np.ndarray]:
    """Round static obstacles: [N, 3] (x, y, radius) and their linear strengths (walkers are added by the caller)."""
    kind = world.circles[:, 3]
    radius = world.circles[:, 2]
    strength = np.where(kind == TREE, _db(config.tree_db) * radius / 0.3, np.where(kind == LAMP, _db(config.lamp_db), 0.0))
    return world.circles[:, :3], strength


def _cells(ox: np.ndarray, oy: np.ndarray, phi: np.ndarray, ranges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World (east, north) float32 [A, B] of the range cells along rays from (ox, oy) [A] at world angles phi [A]
    (CCW from east)."""
    east = (ox[:, None] + ranges[None, :] * np.cos(phi)[:, None]).astype(np.float32)
    north = (oy[:, None] + ranges[None, :] * np.sin(phi)[:, None]).astype(np.float32)
    return east, north


def _obstacles(
    world: World,
    config: RadarSimConfig,
    blockers: np.ndarray,
    ox: np.ndarray,
    oy: np.ndarray,
    phi: np.ndarray,
    ranges: np.ndarray,
    walkers: np.ndarray,
    dtheta: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Obstacle returns (linear) and the log of what each cell lets through, [A, B] each, along rays.

    blockers [A, B]: the blocker raster at the cells; ox, oy, phi [A]: ray origins and world angles; ranges [B];
    walkers [A, P, 2]: positions at each ray's time; round obstacles are drawn at their true size in the cells they cross.
    """
    res = float(ranges[1] - ranges[0])
    echo, log_through = np.zeros(256), np.zeros(256)  # a value a blocker code (HEDGE, BENCH), 0 elsewhere
    echo[HEDGE], echo[BENCH] = _db(config.hedge_db), _db(config.bench_db)
    log_through[HEDGE], log_through[BENCH] = np.log(config.hedge_transmission_per_m) * res, FULL_BLOCK
    targets, log_t = np.take(echo, blockers), np.take(log_through, blockers)  # np.take: twice indexing's speed

    ux, uy = np.cos(phi), np.sin(phi)
    static, strength = circle_targets(world, config)
    near = np.hypot(static[:, 0] - ox.mean(), static[:, 1] - oy.mean()) < ranges[-1] + 5
    centres_x = np.concatenate([np.broadcast_to(static[near, 0], (len(ox), near.sum())), walkers[..., 0]], axis=1)
    centres_y = np.concatenate([np.broadcast_to(static[near, 1], (len(ox), near.sum())), walkers[..., 1]], axis=1)
    radius = np.concatenate([static[near, 2], np.full(walkers.shape[1], 0.25)])
    power = np.concatenate([strength[near], np.full(walkers.shape[1], _db(config.pedestrian_db))])
    dx, dy = centres_x - ox[:, None], centres_y - oy[:, None]
    along = dx * ux[:, None] + dy * uy[:, None]
    across = np.abs(-dx * uy[:, None] + dy * ux[:, None])
    half_cell = np.maximum(along, res) * dtheta / 2
    overlap = np.clip(np.minimum(across + radius, half_cell) - np.maximum(across - radius, -half_cell), 0, None)
    cover = np.clip(overlap / (2 * half_cell), 0, 1)
    depth = np.sqrt(np.clip(radius**2 - across**2, 0, None))
    front = np.floor((along - depth) / res).astype(np.int64)
    back = np.floor((along + depth) / res).astype(np.int64) + 1
    hit = (cover > 0) & (along > 0) & (front >= 0) & (front < len(ranges))
    rows, cols = np.nonzero(hit)
    np.add.at(targets, (rows, front[hit]), power[cols] * cover[hit])
    behind = hit & (back < len(ranges))
    rows, cols = np.nonzero(behind)
    np.add.at(log_t, (rows, back[behind]), np.log1p(-(1 - OPAQUE) * cover[behind]))
    return targets, log_t


def _log_transmission(log_t: np.ndarray) -> np.ndarray:
    """The log of what reaches each cell along its ray, from what each cell lets through: exclusive, a cell is not
    shadowed by itself."""
    exponent = np.cumsum(log_t, axis=1)
    exponent -= log_t
    return exponent


def _transmission(log_t: np.ndarray) -> np.ndarray:
    """What reaches each cell along its ray. Most cells see nothing in the way (exponent 0, transmission 1), so exp
    runs on the others only."""
    exponent = _log_transmission(log_t)
    return np.exp(exponent, out=np.ones_like(exponent), where=exponent != 0)


def _kernels(config: RadarSimConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Azimuth beam main lobe (Gaussian of the beam width), the same with a flat sidelobe pedestal
    (for strong echoes: the arcs around bright reflectors), and the range point-spread."""
    step_deg = 360.0 / config.num_azimuths
    sigma = config.beam_width_deg / 2.3548 / step_deg
    offsets = np.arange(-12, 13)
    main = np.exp(-0.5 * (offsets / sigma) ** 2)
    with_sidelobes = main + _db(config.azimuth_sidelobe_db)
    k = np.arange(-6, 7)
    psf = np.sinc(k / 2.0) ** 2 * np.hanning(15)[1:-1] + _db(config.range_sidelobe_db) * (np.abs(k) > 1)
    return main / main.sum(), with_sidelobes / with_sidelobes.sum(), psf / psf.sum()


def _blur(power: np.ndarray, beam: np.ndarray, psf: np.ndarray) -> np.ndarray:
    """Power [A, B] blurred by the beam across azimuths (all the way round) and the point-spread along range (the
    edge bins repeated): one separable OpenCV filter, twice scipy's two passes' speed. OpenCV has no wrap border for
    filters, so the azimuths are wrapped by hand."""
    reach = len(beam) // 2
    wrapped = np.concatenate([power[-reach:], power, power[:reach]])
    return cv2.sepFilter2D(wrapped, cv2.CV_64F, psf, beam, borderType=cv2.BORDER_REPLICATE)[reach:-reach]


def _ground_power(
    world: World,
    config: RadarSimConfig,
    terrain: np.ndarray,
    log_t: np.ndarray,
    east: np.ndarray,
    north: np.ndarray,
    ranges: np.ndarray,
    falloff: np.ndarray,
) -> np.ndarray:
    """Mean backscatter [A, B] of the ground: the terrain's (grass varying with vegetation, gravel half as much,
    asphalt not) times the texture, by grazing angle and range, times what reaches the cell."""
    texture, vegetation = world.sample_texture(east, north)
    sigma_db = np.take(np.array([config.grass_db, config.gravel_db, config.asphalt_db], np.float32), terrain)
    sigma_db += np.take(VEGETATION_WEIGHT, terrain) * vegetation
    grazing = config.height_m / np.hypot(config.height_m, ranges)
    grazing_ref = config.height_m / np.hypot(config.height_m, config.reference_range_m)
    sigma_db /= 10
    linear = np.power(np.float32(10), sigma_db, out=sigma_db)
    linear *= texture
    ground = linear * ((grazing / grazing_ref) ** config.grazing_exponent * falloff)[None, :]
    ground *= _transmission(log_t)
    return ground


def _with_ghosts(echoes: np.ndarray, config: RadarSimConfig, res: float) -> np.ndarray:
    """Obstacle returns [A, B] and their multipath ghosts: one `ghost_offset_m` further, and a double bounce at twice
    the range."""
    num_bins = echoes.shape[1]
    ghost_bins = round(config.ghost_offset_m / res)
    ghosts = np.zeros_like(echoes)
    ghosts[:, ghost_bins:] = echoes[:, : num_bins - ghost_bins] * _db(config.ghost_db)
    half = num_bins // 2
    ghosts[:, 0 : 2 * half : 2] += echoes[:, :half] * _db(config.ghost_db - 6)
    ghosts += echoes
    return ghosts


def _received_levels(ground: np.ndarray, echoes: np.ndarray, config: RadarSimConfig, rng: np.random.Generator) -> np.ndarray:
    """The uint8 levels [A, B] received: speckle on the ground (exponential) and on the echoes (gamma), then receiver
    noise, drawn in that order, in dB (`speckle` off: the same draws, the ground and echoes at their mean). In place:
    these are the scan's largest arrays. (standard_exponential draws what exponential(1.0) draws, in numpy's faster
    fill loop.)"""
    power = rng.standard_exponential(ground.shape)
    if not config.speckle:  # each cell at the fading's mean; drawn all the same, so the park is too
        power.fill(1.0)
    power *= ground
    speckled = rng.gamma(8.0, 1 / 8.0, echoes.shape)
    if not config.speckle:
        speckled.fill(1.0)
    speckled *= echoes
    power += speckled
    receiver = rng.standard_exponential(ground.shape)
    receiver *= _db((config.noise_floor_level - config.level_at_reference) * config.db_per_level)
    power += receiver
    levels = np.log10(power, out=power)
    levels *= 10
    levels /= config.db_per_level
    levels += config.level_at_reference
    return np.clip(np.round(levels, out=levels), 0, 255, out=levels).astype(np.uint8)


def render_scan(
    world: World,
    trajectory: Trajectory,
    t0_s: float,
    t0_us: int,
    config: RadarSimConfig,
    range_mode: str,
    rng: np.random.Generator,
    first_count: int = 13,
) -> RadarScan:
    """One 250 ms sweep starting at t0: each azimuth cast from the radar's pose at its own time."""
    num_bins, res = range_settings(config, range_mode)
    a = config.num_azimuths
    counts = (first_count + (ENCODER_SIZE // a) * np.arange(a)) % ENCODER_SIZE
    theta = counts * 2 * np.pi / ENCODER_SIZE
    dt = np.arange(a) / (a * config.rotation_hz)
    t_az = t0_s + dt
    ox, oy, yaw = trajectory.at(t_az)
    walkers = np.stack([w.position(t_az) for w in world.walkers], axis=1) if world.walkers else np.zeros((a, 0, 2))
    ranges = (np.arange(num_bins) + 0.5) * res
    phi = yaw - theta
    east, north = _cells(ox, oy, phi, ranges)
    terrain, blockers = world.sample_ground(east, north)
    targets, log_t = _obstacles(world, config, blockers, ox, oy, phi, ranges, walkers, 2 * np.pi / a)
    falloff = (config.reference_range_m / ranges) ** config.range_exponent
    beam, beam_with_sidelobes, psf = _kernels(config)
    ground = _blur(_ground_power(world, config, terrain, log_t, east, north, ranges, falloff), beam, psf)
    echoes = _blur(_with_ghosts(targets * falloff[None, :], config, res), beam_with_sidelobes, psf)
    levels = _received_levels(ground, echoes, config, rng)
    return RadarScan(
        timestamps_us=t0_us + np.round(dt * 1e6).astype(np.int64),
        encoder_counts=counts.astype(np.uint16),
        valid=np.ones(a, dtype=bool),
        power=levels,
    )


def shadow_and_obstacles(
    world: World,
    config: RadarSimConfig,
    x: float,
    y: float,
    yaw: float,
    t_s: float,
    max_range: float,
    range_step: float,
    num_azimuths: int = 1440,
) -> tuple[np.ndarray, np.ndarray]:
    """Polar [num_azimuths, bins] map of radar shadow seen from one pose (for ground-truth masks), and the azimuths."""
    theta = np.arange(num_azimuths) * 2 * np.pi / num_azimuths
    ranges = (np.arange(int(max_range / range_step) + 1) + 0.5) * range_step
    walkers = (
        np.stack([w.position(np.full(num_azimuths, t_s)) for w in world.walkers], axis=1)
        if world.walkers
        else np.zeros((num_azimuths, 0, 2))
    )
    ox, oy, phi = np.full(num_azimuths, x), np.full(num_azimuths, y), yaw - theta
    blockers = world.sample(world.blockers, *_cells(ox, oy, phi, ranges))
    _, log_t = _obstacles(world, config, blockers, ox, oy, phi, ranges, walkers, 2 * np.pi / num_azimuths)
    return _log_transmission(log_t) < HALF_POWER, theta
