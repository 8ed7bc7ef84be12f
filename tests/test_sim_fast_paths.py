"""Each hand-written fast path of the simulator computes what the plain NumPy or SciPy expression it replaced computes:
exactly where the order of operations is the same, to the last bits of a float64 where a sum is taken in another order
or a function computed another way.

(bench/simulator.py shows the whole dataset's bytes unchanged; these pin each path down on inputs made to hit its edges.)
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.ndimage import convolve1d, gaussian_filter
from scipy.special import gammaincinv, ndtr

from keepoff_dagster.formats.cartesian import pixel_coordinates
from keepoff_dagster.sim.audio import _amplitude, _impulses, _ring
from keepoff_dagster.sim.config import RadarSimConfig
from keepoff_dagster.sim.radar import _blur, _kernels, _received_levels, _transmission
from keepoff_dagster.sim.truth import WALKER_RADIUS_M, _pixels_near
from keepoff_dagster.sim.world import BENCH, GRASS, HEDGE, QUANTILE_REACH, World, _table_quantiles, gamma_quantiles
from keepoff_dagster.trajectory.frames import vehicle_to_world


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(40, 400),
    kernel_length=st.integers(1, 40),  # the shorter: np.convolve's "same" is centred on the longer input
    impulses=st.sets(st.integers(0, 399), max_size=60),
    seed=st.integers(0, 2**16),
)
def test_ringing_impulses_is_numpys_same_convolution(n: int, kernel_length: int, impulses: set[int], seed: int) -> None:
    rng = np.random.default_rng(seed)
    fire = np.array(sorted(i for i in impulses if i < n), dtype=np.int64)
    amplitude = rng.pareto(2.2, len(fire)) + 1
    kernel = rng.standard_normal(kernel_length)
    train = np.zeros(n)
    train[fire] = amplitude
    expected = np.convolve(train, kernel, mode="same")
    np.testing.assert_allclose(_ring(fire, amplitude, kernel, n), expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())


def test_the_impulse_train_draws_what_the_dense_train_drew() -> None:
    rate = np.linspace(0, 3000, 20_000)
    dense_rng, sparse_rng = np.random.default_rng(7), np.random.default_rng(7)
    fire = dense_rng.random(len(rate)) < rate / 44_100
    train = np.zeros(len(rate))
    train[fire] = (dense_rng.pareto(2.2, fire.sum()) + 1) * dense_rng.choice([-1.0, 1.0], fire.sum())
    index, amplitude = _impulses(sparse_rng, rate, 44_100, 2.2)
    np.testing.assert_array_equal(np.flatnonzero(train), index)
    np.testing.assert_array_equal(train[index], amplitude)
    assert dense_rng.random() == sparse_rng.random()  # and leaves the stream where it left it


def test_an_amplitude_from_decibels_is_the_power_of_ten_to_a_few_units_in_the_last_place() -> None:
    level_db = np.linspace(-80, 30, 200_001)
    np.testing.assert_allclose(_amplitude(level_db), 10 ** (level_db / 20), rtol=4e-15, atol=0)


@settings(max_examples=20, deadline=None)
@given(azimuths=st.integers(30, 120), bins=st.integers(20, 90), seed=st.integers(0, 2**16))
def test_the_separable_blur_is_scipys_two_passes(azimuths: int, bins: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    power = rng.gamma(0.5, 1.0, (azimuths, bins)) * 10 ** rng.uniform(-9, 0, (azimuths, bins))
    *beams, psf = _kernels(RadarSimConfig())  # the main lobe, and the main lobe with its sidelobes
    for beam in beams:
        expected = convolve1d(convolve1d(power, beam, axis=0, mode="wrap"), psf, axis=1, mode="nearest")
        np.testing.assert_allclose(_blur(power, beam, psf), expected, rtol=1e-13, atol=0)


def test_transmission_is_the_exclusive_cumulative_exp_to_the_bit() -> None:
    rng = np.random.default_rng(3)
    log_t = np.where(rng.random((50, 300)) < 0.02, np.log(rng.uniform(1e-5, 1, (50, 300))), 0.0)
    log_t[:10] = 0.0  # rays with nothing in the way
    np.testing.assert_array_equal(_transmission(log_t), np.exp(np.cumsum(log_t, axis=1) - log_t))


def test_the_received_levels_draw_as_exponential_and_gamma_did() -> None:
    config = RadarSimConfig()
    rng = np.random.default_rng(5)
    ground, echoes = rng.gamma(1, 1e-3, (40, 200)), np.where(rng.random((40, 200)) < 0.05, 1.0, 0.0)
    plain_rng, fast_rng = np.random.default_rng(11), np.random.default_rng(11)
    noise = 10 ** ((config.noise_floor_level - config.level_at_reference) * config.db_per_level / 10)
    power = ground * plain_rng.exponential(1.0, ground.shape) + echoes * plain_rng.gamma(8.0, 1 / 8.0, echoes.shape)
    power += noise * plain_rng.exponential(1.0, ground.shape)
    levels = config.level_at_reference + 10 * np.log10(power) / config.db_per_level
    expected = np.clip(np.round(levels), 0, 255).astype(np.uint8)
    np.testing.assert_array_equal(_received_levels(ground, echoes, config, fast_rng), expected)


def test_without_speckle_each_cell_is_received_at_its_mean_and_the_draws_are_the_same() -> None:
    config, plain = RadarSimConfig(speckle=False), RadarSimConfig()
    rng = np.random.default_rng(5)
    ground, echoes = rng.gamma(1, 1e-3, (40, 200)), np.where(rng.random((40, 200)) < 0.05, 1.0, 0.0)
    off_rng, on_rng, noise_rng = np.random.default_rng(11), np.random.default_rng(11), np.random.default_rng(11)
    off = _received_levels(ground, echoes, config, off_rng)
    on = _received_levels(ground, echoes, plain, on_rng)
    noise_rng.standard_exponential(ground.shape)  # the ground's and echoes' fading, drawn and not used
    noise_rng.gamma(8.0, 1 / 8.0, echoes.shape)
    noise = 10 ** ((config.noise_floor_level - config.level_at_reference) * config.db_per_level / 10)
    power = ground + echoes + noise * noise_rng.standard_exponential(ground.shape)
    expected = np.clip(np.round(config.level_at_reference + 10 * np.log10(power) / config.db_per_level), 0, 255)
    np.testing.assert_array_equal(off, expected.astype(np.uint8))
    assert off_rng.random() == on_rng.random()  # what is drawn after the scan is drawn alike: the same park and drives
    assert np.std(off[echoes == 0].astype(float)) < np.std(on[echoes == 0].astype(float))


@settings(max_examples=80, deadline=None)
@given(
    forward=st.floats(-60, 60),
    right=st.floats(-60, 60),
    yaw=st.floats(-np.pi, np.pi),
    width=st.sampled_from([64, 101, 256]),
    resolution=st.sampled_from([0.2, 0.39, 0.78]),
)
def test_a_walker_covers_no_pixel_outside_the_block_searched(
    forward: float, right: float, yaw: float, width: int, resolution: float
) -> None:
    pose = (12.5, -3.0, yaw)
    east, north = vehicle_to_world(*pose, *pixel_coordinates(width, resolution))
    wx, wy = vehicle_to_world(*pose, forward, right)
    covered = np.hypot(east - wx, north - wy) < WALKER_RADIUS_M
    outside = covered.copy()
    outside[_pixels_near((forward, right), width, resolution)] = False
    assert not outside.any()


def test_sampling_the_ground_once_is_sampling_terrain_and_blockers_apart() -> None:
    rng = np.random.default_rng(2)
    n = 200
    world = World(
        20.0,
        0.1,
        rng.integers(0, 3, (n, n)).astype(np.uint8),
        np.zeros((n, n), np.uint8),
        [],
        rng.choice(np.array([0, HEDGE, BENCH], np.uint8), (n, n)),
        np.zeros((0, 4)),
        [],
        np.ones((80, 80), np.float32),
        np.zeros((10, 10), np.float32),
    )
    east, north = rng.uniform(-14, 14, (30, 70)).astype(np.float32), rng.uniform(-14, 14, (30, 70)).astype(np.float32)
    terrain, blockers = world.sample_ground(east, north)  # a third of the points lie beyond the 20 m tile
    np.testing.assert_array_equal(terrain, world.sample(world.terrain, east, north, outside=GRASS))
    np.testing.assert_array_equal(blockers, world.sample(world.blockers, east, north))


@settings(max_examples=12, deadline=None)
@given(shape=st.floats(2.0, 8.0), correlation=st.floats(0.5, 4.0), seed=st.integers(0, 2**16))
def test_the_texture_quantiles_are_the_ufuncs_float32_to_the_bit(shape: float, correlation: float, seed: int) -> None:
    gaussian = gaussian_filter(np.random.default_rng(seed).standard_normal((300, 300)), correlation, mode="wrap")
    gaussian /= gaussian.std()
    gaussian[0, :4] = -9.0, 9.0, np.nextafter(QUANTILE_REACH, 0), -QUANTILE_REACH  # beyond the table and at its ends
    expected = (gammaincinv(shape, ndtr(gaussian)) / shape).astype(np.float32)
    np.testing.assert_array_equal(gamma_quantiles(gaussian, shape), expected)


def test_the_quantile_table_is_within_its_margin_everywhere() -> None:
    """The rule the float32 rests on: the table's float64 lies within the margin it allows of the ufuncs' value, at
    every standard normal value it covers (a dense grid, the configurable shapes' ends and between)."""
    gaussian = np.linspace(-QUANTILE_REACH, QUANTILE_REACH, 2_000_001)
    for shape in (2.0, 3.3, 4.0, 8.0):
        quantile, margin, beyond = _table_quantiles(gaussian, shape)
        exact = gammaincinv(shape, ndtr(gaussian)) / shape
        assert not beyond.any()
        assert np.all(np.abs(exact / quantile - 1) < margin / 10)  # a tenth: the table's error is not what the margin is for
