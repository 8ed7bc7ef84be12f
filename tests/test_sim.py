"""The simulated park's physics and files (docs/simulated_park.md), on the tiny preset and on hand-built worlds."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import welch
from scipy.stats import kurtosis

from keepoff_dagster.formats import Sequence, discover_recordings, pixel_coordinates, scan_to_cartesian
from keepoff_dagster.presets import simulation
from keepoff_dagster.sim.audio import TREAD_PITCH_M, asphalt, grass, gravel
from keepoff_dagster.sim.config import GpsConfig, RadarSimConfig, VoConfig
from keepoff_dagster.sim.dataset import simulate
from keepoff_dagster.sim.navigation import simulate_gps, simulate_vo
from keepoff_dagster.sim.radar import render_scan
from keepoff_dagster.sim.route import Trajectory
from keepoff_dagster.sim.world import LAMP, TREE, World, _gamma_field
from keepoff_dagster.trajectory.geodesy import LocalFrame
from keepoff_dagster.trajectory.odometry import integrate_vo

RATE = 44_100
RADAR = RadarSimConfig(short_range_bins=1200)


def flat_world(circles: list[tuple[float, float, float, int]] = (), textured: bool = False) -> World:
    """A 100 m all-grass tile with the given round obstacles, no paths, no walkers."""
    rng = np.random.default_rng(0)
    texture = _gamma_field(rng, (400, 400), 2.0, 4.0) if textured else np.ones((400, 400), np.float32)  # ~1 m, shape 4
    n = 1000
    return World(
        100.0,
        0.1,
        np.zeros((n, n), np.uint8),
        np.zeros((n, n), np.uint8),
        [],
        np.zeros((n, n), np.uint8),
        np.asarray(circles, dtype=np.float64).reshape(-1, 4),
        [],
        texture,
        np.zeros((50, 50), np.float32),
    )


def straight(speed: float, duration: float = 4.0) -> Trajectory:
    t = np.arange(0, duration, 0.01)
    return Trajectory(t, speed * t - 20.0 * (speed > 0), np.zeros_like(t), np.zeros_like(t), np.full_like(t, speed))


def intensity(levels: np.ndarray, config: RadarSimConfig = RADAR) -> np.ndarray:
    return 10 ** (levels.astype(np.float64) * config.db_per_level / 10)


@pytest.mark.parametrize("textured", [False, True])
def test_speckle_in_homogeneous_grass(textured: bool) -> None:
    scan = render_scan(flat_world(textured=textured), straight(0.0), 0.0, 0, RADAR, "short", np.random.default_rng(1))
    ranges = (np.arange(scan.num_bins) + 0.5) * RADAR.short_range_resolution_m
    band = intensity(scan.power[:, (ranges > 12) & (ranges < 20)])
    band = band / band.mean(axis=0, keepdims=True)  # remove the range fall-off
    cv = band.std() / band.mean()
    # exponential speckle alone: CV 1; times gamma texture of shape k: CV^2 = 1 + 2 / k (K-distribution), 1.22 for k = 4
    assert (0.93 < cv < 1.07) if not textured else (1.12 < cv < 1.3)


def test_tree_shadow_falls_to_the_noise_floor() -> None:
    world = flat_world([(6.0, 0.0, 0.6, TREE)])  # a wide trunk dead ahead: its shadow (+-5.7 deg) is wider than the beam
    scan = render_scan(world, straight(0.0), 0.0, 0, RADAR, "short", np.random.default_rng(2))
    ranges = (np.arange(scan.num_bins) + 0.5) * RADAR.short_range_resolution_m
    ahead = np.abs(np.angle(np.exp(1j * scan.azimuths_rad))) < np.radians(1.0)  # rows within 1 degree of forward
    behind = (ranges > 12) & (ranges < 22)  # past the trunk's ghosts: near (+1.5 m) and double bounce (10.8 m)
    shadow = intensity(scan.power[np.ix_(ahead, behind)]).mean()
    side = np.abs(np.angle(np.exp(1j * (scan.azimuths_rad - np.pi / 2)))) < np.radians(1.0)
    lit = intensity(scan.power[np.ix_(side, behind)]).mean()
    floor = intensity(np.array([RADAR.noise_floor_level])).item()
    assert shadow < 2.0 * floor  # within 3 dB of the noise floor
    assert lit > 4.0 * shadow  # the same ranges off to the side are lit grass
    trunk = intensity(scan.power[np.ix_(ahead, (ranges > 5) & (ranges < 6))]).max()
    assert trunk > 100 * lit  # the trunk itself returns strongly
    ghost = intensity(scan.power[np.ix_(ahead, (ranges > 10.4) & (ranges < 11.2))]).max()
    assert ghost > 10 * shadow and ghost < trunk / 100  # a faint multipath ghost further out on the same azimuth


def test_azimuth_timestamps_span_the_sweep() -> None:
    scan = render_scan(flat_world(), straight(1.0), 1.0, 5_000_000, RADAR, "short", np.random.default_rng(3))
    steps = np.diff(scan.timestamps_us)
    assert np.all(steps > 0) and scan.timestamp_us == 5_000_000
    assert abs((scan.timestamps_us[-1] - scan.timestamps_us[0]) - 250_000 * 399 / 400) <= 1
    assert np.all(np.diff(scan.encoder_counts.astype(int)) == 14)


def test_motion_during_the_sweep_displaces_a_static_post() -> None:
    """A post to the left is swept ~190 ms after the sweep starts; meanwhile the radar moved forward."""
    speed = 8.0  # a fast platform makes the disjoint measurable; the physics is the same at 1.5 m/s
    images = {}
    for v in (0.0, speed):
        trajectory = straight(v)
        x0 = float(trajectory.at(np.array([1.0]))[0][0])
        world = flat_world([(x0, 15.0, 0.1, LAMP)])  # 15 m to the left (north) of the first-azimuth pose
        scan = render_scan(world, trajectory, 1.0, 0, RADAR, "short", np.random.default_rng(4))
        images[v] = (scan, scan_to_cartesian(scan, RADAR.short_range_resolution_m, 256, 0.2))
    forward_m, right_m = pixel_coordinates(256, 0.2)
    shifts = []
    for _, image in images.values():
        far = np.where(np.hypot(forward_m, right_m) > 8, image, 0)  # away from the bright near range
        i, j = np.unravel_index(np.argmax(far), far.shape)
        assert right_m[i, j] == pytest.approx(-15, abs=0.5)  # the post, on the left
        shifts.append(forward_m[i, j])
    row = int(np.argmin(np.abs(np.angle(np.exp(1j * (images[speed][0].azimuths_rad - 1.5 * np.pi))))))
    expected = -speed * row / 400 * 0.25  # seen from further on, the post appears further back
    assert abs(shifts[0]) < 0.3
    assert shifts[1] - shifts[0] == pytest.approx(expected, abs=0.35)


def test_gps_errors_within_the_configured_ranges() -> None:
    config = GpsConfig()
    t = np.arange(0, 1200, 0.01)
    truth = Trajectory(t, np.cos(t / 100) * 80, np.sin(t / 100) * 80, t / 100 + np.pi / 2, np.full_like(t, 0.8))
    frame = LocalFrame(51.7596, -1.2536, 60.0)
    gps = simulate_gps(truth, config, frame, 0, np.random.default_rng(5))
    east, north = frame.to_local(gps["latitude"], gps["longitude"])
    tx, ty, _ = truth.at(gps["timestamp"].to_numpy() / 1e6)
    error = np.hypot(east - tx, north - ty)
    inliers = error[error < 8]
    assert 1.5 <= np.sqrt(np.mean(inliers**2)) <= 3.0
    assert 0.002 <= np.mean(error > 9) <= 0.03  # ~1 % outliers of 10 m to 30 m
    assert error.max() < 35
    gaps = np.diff(gps["timestamp"]) / 1e6
    assert gaps.max() >= config.dropout_s[0] and np.median(gaps) == pytest.approx(1.0)
    assert gps["num_satellites"].between(3, 14).all() and gps["latitude_sigma"].between(0.8, 4.0).all()
    northing, easting, zone = frame.to_utm(gps["latitude"], gps["longitude"])
    assert zone == "30U" and np.allclose(gps["northing"], northing) and np.allclose(gps["easting"], easting)


def test_vo_drift_within_the_configured_ranges() -> None:
    config = VoConfig()
    truth = straight(1.0, duration=120.0)
    for seed in range(4):
        vo = simulate_vo(truth, config, 0, np.random.default_rng(seed))
        assert 10.0 * 0.98 < 1e6 / np.median(np.diff(vo["source_timestamp"])) < 10.0 * 1.02
        path = integrate_vo(vo, float(truth.x[0]), 0.0, 0.0)
        travelled = np.sum(np.hypot(np.diff(path["x"]), np.diff(path["y"])))
        true_length = truth.x[-1] - truth.x[0]
        assert config.scale_error[0] * 0.7 <= abs(travelled / true_length - 1) <= config.scale_error[1] * 1.3
        drift_dps = abs(np.degrees(path["yaw"].iloc[-1])) / 120.0
        assert config.yaw_rate_bias_dps[0] * 0.7 <= drift_dps <= config.yaw_rate_bias_dps[1] * 1.3
        spans = (vo["source_timestamp"] - vo["destination_timestamp"]) / 1e6
        assert np.all(spans > 0.05) and np.all(spans < 0.35)  # rare dropped frames span two intervals


def test_each_terrain_has_its_spectral_traits() -> None:
    rng = np.random.default_rng(6)
    speed = np.full(RATE * 4, 1.0)
    sounds = {name: fn(speed, RATE, rng) for name, fn in (("gravel", gravel), ("grass", grass), ("asphalt", asphalt))}
    spectra = {name: welch(x, RATE, nperseg=4096) for name, x in sounds.items()}

    def share_above(name: str, hz: float) -> float:
        f, p = spectra[name]
        return float(p[f > hz].sum() / p.sum())

    assert share_above("gravel", 1000) > 0.8  # crunching: energy mostly above 1 kHz
    assert share_above("asphalt", 1000) < 0.1  # rolling noise and tread tones: low
    f, p = spectra["grass"]
    octaves = [p[(f >= lo) & (f < 2 * lo)].sum() / p.sum() for lo in (250, 500, 1000, 2000)]
    assert (
        min(octaves) > 0.04
    )  # broadband swishing: every octave from 250 Hz to 4 kHz carries energy (white: 7 %, 13 %, 27 %, 53 %)
    assert kurtosis(sounds["gravel"]) > 5 * max(kurtosis(sounds["grass"]), 1.0)  # heavy-tailed impulses
    for v in (0.6, 1.2):  # the tread tone follows the speed
        f, p = welch(asphalt(np.full(RATE * 4, v), RATE, rng), RATE, nperseg=RATE)
        band = (f > 5) & (f < 60)
        assert f[band][np.argmax(p[band])] == pytest.approx(v / TREAD_PITCH_M, abs=1.5)


def digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def test_same_seed_gives_byte_identical_files(tiny_simulation: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    simulate(simulation("tiny"), again, seed=0, workers=2)  # in two worker processes, in another order
    assert digest(again) == digest(tiny_simulation)
    other = tmp_path / "other"
    simulate(simulation("tiny", {"sequences": [{"split": "test", "duration_s": 6.0}], "audio.session_s": 1.0}), other, seed=1)
    assert digest(other)["test/test-00-short/radar.timestamps"] != digest(tiny_simulation)["test/test-01-short/radar.timestamps"]


def test_the_tiny_dataset_reads_through_the_real_readers(tiny_simulation: Path) -> None:
    catalogue, skipped = discover_recordings(tiny_simulation)
    assert skipped.empty
    assert sorted(catalogue.loc[catalogue["kind"] == "terrain_session", "terrain"]) == ["asphalt", "grass", "gravel"]
    for folder in sorted(tiny_simulation.glob("*/*/sequence.json")):
        sequence = Sequence(folder.parent)
        assert sequence.config.provenance["source"] == "keepoff simulator"
        scans = list(sequence.iter_scans())
        assert len(scans) >= 2 and scans[0].num_bins == sequence.config.radar.num_bins
        masks = [sequence.true_mask(s.timestamp_us) for s in scans]
        assert all(m.shape == (256, 256) for m in masks)
        labelled = np.concatenate([m[m != 255] for m in masks])
        assert 0.0 < labelled.mean() < 0.5 and any((m == 255).any() for m in masks)
        assert len(sequence.gps()) > 5 and len(sequence.vo()) > 50
        samples, rate = sequence.read_audio(sequence.audio_paths[0])
        assert samples.shape[1] == 2 and rate == 44_100
        terrain = sequence.true_terrain()
        assert len(terrain) >= len(sequence.gps())
        world = json.loads((folder.parent / "ground_truth" / "world" / "world.json").read_text())
        assert any(not p["driven"] for p in world["paths"])  # a path the robot never drives
    train = Sequence(next((tiny_simulation / "train").iterdir()))
    assert set(train.true_terrain()[["terrain_left", "terrain_right"]].stack()) >= {"grass", "gravel"}


def test_the_tiny_drives_pass_the_tests_ate_bound(tiny_simulation: Path) -> None:
    """Seed 0's 24 s drive once started 123 degrees off (two noisy fixes set the heading) and failed the check."""
    from keepoff_dagster.assets.settings import domain_of
    from keepoff_dagster.assets.trajectory import FusionSettings
    from keepoff_dagster.trajectory.fusion import fuse_recording, gps_in_frame
    from keepoff_dagster.trajectory.odometry import trajectory_errors

    for folder in sorted(tiny_simulation.glob("*/*/sequence.json")):
        sequence = Sequence(folder.parent)
        origin = sequence.config.origin
        frame = LocalFrame(origin.latitude, origin.longitude, origin.altitude)
        fused, _ = fuse_recording(sequence.gps(), sequence.vo(), frame, domain_of(FusionSettings()))
        gps_xy, _, gps_us = gps_in_frame(sequence.gps(), frame)
        truth = sequence.true_poses()
        errors = trajectory_errors(gps_xy, gps_us, sequence.vo(), fused, truth)
        assert errors["smoothed_over_gps"] <= 1.1, (sequence.sequence_id, errors)  # the graph tests' ate_ratio_bound
        heading_error = np.angle(np.exp(1j * (fused["filtered_yaw"].iloc[0] - truth["yaw"].iloc[0])))
        assert abs(np.degrees(heading_error)) < 15, sequence.sequence_id
