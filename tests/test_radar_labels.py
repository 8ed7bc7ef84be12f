"""Motion compensation, label painting, label quality, wheel tracks and shards, on hand-built scans and tracks."""

from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.dataset as ds
import pytest

from keepoff_dagster.formats.cartesian import metric_to_pixel, polar_to_cartesian
from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE, UNKNOWN
from keepoff_dagster.formats.sequence import Extrinsics, Microphone
from keepoff_dagster.radar.labels import LabelConfig, label_precision, paint_labels, summarise_precision
from keepoff_dagster.radar.motion import SweepMotion, compensated_cartesian, uncompensated_view
from keepoff_dagster.radar.scans import LabelledScan
from keepoff_dagster.radar.shards import SCHEMA, ShardWriter, png_image, shard_row
from keepoff_dagster.trajectory.terrain_track import label_track

AZIMUTHS, BINS, RANGE_RES = 400, 1200, 0.0438


def moving_sweep() -> SweepMotion:
    """8 m/s forward while turning left 30 deg/s: 2 m and 7.5 deg over the 250 ms sweep."""
    s = np.linspace(0, 1, AZIMUTHS)
    return SweepMotion(forward=2.0 * s, right=np.zeros(AZIMUTHS), turn=np.radians(7.5) * s, reference=(0.0, 0.0, 0.0))


def polar_with_target(motion: SweepMotion, target: tuple[float, float]) -> np.ndarray:
    """A scan that sees one point of the first azimuth's frame from wherever the radar was at each azimuth."""
    power = np.zeros((AZIMUTHS, BINS), np.float32)
    angles = np.arange(AZIMUTHS) * 2 * np.pi / AZIMUTHS
    df, dr = target[0] - motion.forward, target[1] - motion.right
    c, s = np.cos(motion.turn), np.sin(motion.turn)
    qf, qr = df * c - dr * s, df * s + dr * c
    offset = np.angle(np.exp(1j * (np.arctan2(qr, qf) - angles)))
    for row in np.flatnonzero(np.abs(offset) < np.pi / AZIMUTHS * 1.5):
        power[row, int(np.hypot(qf[row], qr[row]) / RANGE_RES)] = 255.0
    return power


def peak(image: np.ndarray) -> np.ndarray:
    return np.array(np.unravel_index(np.argmax(image), image.shape), dtype=float)


def test_motion_compensation_puts_a_target_back_where_it_is() -> None:
    motion, target = moving_sweep(), (-20.0, -25.0)  # seen late in the sweep, after most of the turn
    power = polar_with_target(motion, target)
    azimuths = np.arange(AZIMUTHS) * 2 * np.pi / AZIMUTHS
    where = np.array(metric_to_pixel(*target, 512, 0.2))
    compensated = compensated_cartesian(power, azimuths, motion, RANGE_RES, 512, 0.2)
    uncompensated = polar_to_cartesian(power, azimuths, RANGE_RES, 512, 0.2)
    assert np.hypot(*(peak(compensated) - where)) <= 1.5
    assert np.hypot(*(peak(uncompensated) - where)) > 8  # about 2 m off without compensation


def test_a_still_sweep_is_the_plain_conversion_and_the_view_is_the_identity() -> None:
    rng = np.random.default_rng(0)
    power = rng.uniform(0, 255, (AZIMUTHS, BINS)).astype(np.float32)
    azimuths = np.arange(AZIMUTHS) * 2 * np.pi / AZIMUTHS
    still = SweepMotion.still(AZIMUTHS)
    assert np.allclose(
        compensated_cartesian(power, azimuths, still, RANGE_RES, 256, 0.2),
        polar_to_cartesian(power, azimuths, RANGE_RES, 256, 0.2),
        atol=1e-3,
    )
    mask = rng.choice(np.array([0, 1, 255], np.uint8), (256, 256))
    assert np.array_equal(uncompensated_view(mask, still, 0.0, 0.2), mask)
    moved = uncompensated_view(mask, moving_sweep(), 0.0, 0.2)
    assert moved.shape == mask.shape and not np.array_equal(moved, mask)


def track(points: list[tuple[float, float, str, float]]) -> pd.DataFrame:
    """Clips 1 m long heading east from each (east, north) start, with a terrain and a confidence."""
    rows = []
    for x, y, terrain, confidence in points:
        p = {t: (confidence if t == terrain else (1 - confidence) / 2) for t in ("grass", "gravel", "asphalt")}
        rows.append(
            {
                "x_start": x,
                "y_start": y,
                "x": x + 0.5,
                "y": y,
                "x_end": x + 1.0,
                "y_end": y,
                "terrain": terrain,
                "confidence": confidence,
                **{f"p_{t}": v for t, v in p.items()},
            }
        )
    return pd.DataFrame(rows)


def test_paint_labels_draws_confident_swaths_and_leaves_the_rest_unknown() -> None:
    clips = [(x, 0.0, "gravel", 0.99) for x in np.arange(0, 10)]  # along east at north 0
    clips += [(x, -4.0, "grass", 0.95) for x in np.arange(0, 10)]
    clips += [(x, -8.0, "asphalt", 0.6) for x in np.arange(0, 10)]  # not confident: stays unknown
    clips += [(5.0, 0.0, "grass", 0.99)]  # disagrees with the gravel under it: unknown
    # Radar at the origin facing north: east is to the right (+y), north is forward (+x).
    mask = paint_labels(track(clips), (0.0, 0.0, np.pi / 2), 256, 0.2, 20.0, LabelConfig(0.9, 0.4))
    i, j = metric_to_pixel(np.array([0.0, -4.0, -8.0]), np.array([3.0, 3.0, 3.0]), 256, 0.2)  # forward = north
    row_gravel, row_grass, row_asphalt = np.round(i).astype(int)
    column = round(j[0])
    assert mask[row_gravel, column] == ROUTE and mask[row_grass, column] == NOT_ROUTE
    assert mask[row_asphalt, column] == UNKNOWN
    assert mask[row_gravel, round(metric_to_pixel(0.0, 5.5, 256, 0.2)[1])] == UNKNOWN  # the disagreement
    assert mask[0, 0] == UNKNOWN and set(np.unique(mask)) == {ROUTE, NOT_ROUTE, UNKNOWN}
    width = (mask[:, column] == ROUTE).sum()
    assert 1 <= width <= 3  # 0.4 m wheel at 0.2 m a pixel


def test_label_precision_counts_against_the_truth() -> None:
    truth = np.array([[1, 1, 0, 0, 255]], np.uint8)
    labels = np.array([[1, 255, 1, 0, 1]], np.uint8)
    counts = label_precision(labels, truth)
    assert counts == {
        "route_labelled": 2,
        "route_correct": 1,
        "non_route_labelled": 1,
        "non_route_correct": 1,
        "true_route": 2,
        "true_route_labelled": 1,
    }
    summary = summarise_precision(pd.DataFrame([counts, counts]))
    assert summary == {"route_precision": 0.5, "non_route_precision": 1.0, "route_coverage": 0.5}


def test_wheel_tracks_sit_on_their_wheels() -> None:
    stamps = np.arange(0, 11_000_000, 100_000)
    fused = pd.DataFrame({"timestamp": stamps, "x": stamps / 1e6, "y": 0.0, "yaw": 0.0, "sigma_xy": 0.5, "sigma_yaw": 0.0})
    predictions = pd.DataFrame(
        {
            "t_start_us": [1_000_000, 1_000_000, 20_000_000],
            "t_end_us": [1_500_000, 1_500_000, 20_500_000],
            "channel": [0, 1, 0],
            "terrain": ["gravel", "grass", "grass"],
            "p_grass": [0.05, 0.9, 0.9],
            "p_gravel": [0.9, 0.05, 0.05],
            "p_asphalt": [0.05, 0.05, 0.05],
        }
    )
    mics = (
        Microphone(name="front_left", channel=0, mount=Extrinsics(x=0.26, y=-0.28)),
        Microphone(name="front_right", channel=1, mount=Extrinsics(x=0.26, y=0.28)),
    )
    out = label_track(predictions, fused, mics)
    assert len(out) == 2  # the clip after the trajectory ends is dropped
    left, right = out.iloc[0], out.iloc[1]
    assert left["y"] == pytest.approx(0.28) and right["y"] == pytest.approx(-0.28)  # facing east, left is north
    assert left["x_start"] == pytest.approx(1.26) and left["x"] == pytest.approx(1.51) and left["x_end"] == pytest.approx(1.76)
    assert left["confidence"] == pytest.approx(0.9)


def labelled(k: int, rng: np.random.Generator) -> LabelledScan:
    image = rng.integers(0, 255, (128, 128), dtype=np.uint8)
    labels = rng.choice(np.array([0, 1, 255], np.uint8), (128, 128))
    return LabelledScan(k, (1.0, 2.0, 0.5), 0.3, image, labels, None, None, {}, {}, 0.0, 0.0)


def test_shards_split_by_size_read_with_pyarrow_and_are_written_atomically(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    folder = tmp_path / "shards"
    with ShardWriter(folder, max_bytes=60_000, group_rows=2) as writer:
        for k in range(8):
            writer.add(shard_row(labelled(k, rng), "seq", "train", "short", RANGE_RES, 0.2))
    assert len(writer.files) > 1 and all(p.exists() for p in writer.files)
    dataset = ds.dataset(folder, format="parquet")
    assert dataset.schema.remove_metadata().equals(SCHEMA) and dataset.count_rows() == 8
    table = dataset.to_table().to_pandas().sort_values("timestamp")
    assert png_image(table["scan_png"].iloc[3]).shape == (128, 128) and table["hand_label_png"].isna().all()
    with pytest.raises(RuntimeError), ShardWriter(folder) as broken:
        broken.add(shard_row(labelled(0, rng), "seq", "train", "short", RANGE_RES, 0.2))
        raise RuntimeError("crash half way")
    assert ds.dataset(folder, format="parquet").count_rows() == 8  # the old shards are intact
    assert not any(p.name.endswith(".staging") for p in tmp_path.iterdir())


def test_labels_reach_as_far_as_the_heading_uncertainty_allows() -> None:
    config = LabelConfig(max_misplacement_m=1.5, heading_sigmas=2.0)
    assert config.label_range_m(0.0, 150.0) == 150.0
    assert config.label_range_m(np.radians(1.0), 150.0) == pytest.approx(1.5 / np.tan(np.radians(2.0)))
    assert config.label_range_m(np.radians(5.0), 150.0) < config.label_range_m(np.radians(1.0), 150.0)
