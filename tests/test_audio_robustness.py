"""Terrain sessions as varied as the drives, training-time augmentation, and calibration of the traversal labels."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from keepoff_dagster.audio.augment import TILT_PIVOT_HZ, AugmentConfig, augment, resample, tilt
from keepoff_dagster.audio.calibration import expected_calibration_error, reliability
from keepoff_dagster.audio.clips import ClipSet
from keepoff_dagster.audio.dataset import traversal_accuracy
from keepoff_dagster.audio.training import augmented_copies
from keepoff_dagster.sim.audio import _drift_db, session_speed
from keepoff_dagster.sim.config import AudioSimConfig

RATE = 44_100


def _peak_hz(signal: np.ndarray) -> float:
    spectrum = np.abs(np.fft.rfft(signal * np.hanning(len(signal))))
    return float(np.fft.rfftfreq(len(signal), 1 / RATE)[spectrum.argmax()])


@pytest.mark.parametrize("factor", [0.8, 1.0, 1.25])
def test_resampling_moves_a_tone_by_its_factor(factor: float) -> None:
    tone = np.sin(2 * np.pi * 1000 * np.arange(RATE // 2) / RATE).astype(np.float32)
    out = resample(tone[None, :], np.array([factor]))[0]
    assert out.shape == tone.shape
    assert _peak_hz(out) == pytest.approx(1000 * factor, abs=4)


def test_reading_past_the_end_continues_the_clip_mirrored_without_a_jump() -> None:
    ramp = np.linspace(0, 1, 1000, dtype=np.float32)[None, :]
    out = resample(ramp, np.array([1.25]))[0]
    assert out.max() <= 1.0 and np.abs(np.diff(out)).max() < 2 * 1.25 / 999  # no click where it turns back
    assert out[-1] == pytest.approx(1 - (1.25 * 999 - 999) / 999, abs=1e-3)


def _level_db(signal: np.ndarray, hz: float) -> float:
    """The level of the tone at `hz` in a clip of whole periods (its rfft bin)."""
    return float(20 * np.log10(np.abs(np.fft.rfft(signal))[round(hz * len(signal) / RATE)]))


@pytest.mark.parametrize("slope", [-3.0, 0.0, 2.5])
def test_a_tilt_moves_each_tone_by_its_slope_times_its_octaves_from_the_pivot(slope: float) -> None:
    t = np.arange(RATE // 2) / RATE  # 0.5 s: every tone below a whole number of periods
    tones = {250.0: 0.2, TILT_PIVOT_HZ: 0.3, 4000.0: 0.1}
    clip = sum(a * np.sin(2 * np.pi * hz * t) for hz, a in tones.items()).astype(np.float32)
    out = tilt(np.stack([clip, clip]), np.array([slope, 0.0]), RATE)
    assert out.dtype == np.float32 and out.shape == (2, len(clip))
    np.testing.assert_allclose(out[1], clip, atol=1e-5)  # no slope, no change
    for hz in tones:
        moved = _level_db(out[0], hz) - _level_db(clip, hz)
        assert moved == pytest.approx(slope * np.log2(hz / TILT_PIVOT_HZ), abs=0.01)


def test_augmentation_tilts_its_copies_only_where_configured() -> None:
    """With the tilt off, the other changes are drawn as they were; with it on, each copy's balance of low against high
    bands moves, by up to the configured slope."""
    rng = np.random.default_rng(3)
    clips = rng.standard_normal((64, 8000)).astype(np.float32)
    labels = np.zeros(64, dtype=int)
    flat = augment(clips, labels, clips, labels, np.random.default_rng(1), AugmentConfig(tilt_db=0.0))
    tilted = augment(clips, labels, clips, labels, np.random.default_rng(1), AugmentConfig(tilt_db=6.0))

    def balance_db(x: np.ndarray) -> np.ndarray:  # high band against low band, per clip
        power = np.abs(np.fft.rfft(x, axis=1)) ** 2
        hz = np.fft.rfftfreq(x.shape[1], 1 / RATE)
        return 10 * np.log10(power[:, hz > 4000].mean(1) / power[:, (hz > 100) & (hz < 250)].mean(1))

    moved = balance_db(tilted) - balance_db(flat)
    assert np.abs(moved).max() <= 6.0 * np.log2(16000 / 125) and np.abs(moved).max() > 10.0
    assert (moved > 3).any() and (moved < -3).any()  # brighter and duller copies both


def test_the_background_comes_from_clips_of_the_same_terrain_only() -> None:
    rng = np.random.default_rng(0)
    pool = rng.standard_normal((12, 2000)).astype(np.float32)
    pool_labels = np.repeat([0, 1, 2], 4)
    pool[pool_labels != 1] = np.nan  # any other terrain's clip would poison the result
    out = augment(pool[pool_labels == 1], np.ones(4, dtype=int), pool, pool_labels, rng, AugmentConfig())
    assert np.isfinite(out).all() and out.shape == (4, 2000) and out.dtype == np.float32


def test_augmentation_is_a_function_of_its_seed() -> None:
    clips = np.random.default_rng(1).standard_normal((6, 4000)).astype(np.float32)
    labels = np.array([0, 0, 1, 1, 2, 2])
    first = augment(clips, labels, clips, labels, np.random.default_rng(7), AugmentConfig())
    second = augment(clips, labels, clips, labels, np.random.default_rng(7), AugmentConfig())
    other = augment(clips, labels, clips, labels, np.random.default_rng(8), AugmentConfig())
    assert np.array_equal(first, second) and not np.array_equal(first, other)


def test_a_session_cruises_slow_and_fast_and_changes_speed_no_faster_than_its_braking() -> None:
    config = AudioSimConfig(session_s=240.0)
    rate = 100  # a value every 10 ms is enough to see the profile
    speed = session_speed(np.random.default_rng(3), config.session_s, rate, config, 0.3, 1.5)
    assert speed.min() >= 0.3 and speed.max() <= 1.5
    assert (speed < 0.45).mean() > 0.05 and (speed > 1.3).mean() > 0.05  # slow stretches are heard, not only fast ones
    acceleration = np.abs(np.diff(speed)) * rate
    assert acceleration.max() <= config.session_acceleration_mps2[1] + 0.05
    assert (acceleration < 1e-9).mean() > 0.3  # it holds its speeds (cruises), as a drive along a path does


def test_session_levels_are_redrawn_while_a_drive_keeps_one() -> None:
    rng = np.random.default_rng(5)
    n = 240 * 100
    changing = 20 * np.log10(_drift_db(rng, n, 100, (-12.0, 6.0), 0.0, change_s=12.0))
    fixed = 20 * np.log10(_drift_db(rng, n, 100, (-12.0, 6.0), 0.0))
    assert changing.max() - changing.min() > 12.0  # a session spans most of the range
    assert fixed.max() - fixed.min() < 1e-9


def test_calibrated_confidence_has_a_small_ece_and_overconfidence_a_large_one() -> None:
    rng = np.random.default_rng(0)
    confidence = rng.uniform(0.5, 1.0, 20_000)
    calibrated = rng.random(confidence.size) < confidence
    assert expected_calibration_error(confidence, calibrated) < 0.01
    overconfident = rng.random(confidence.size) < confidence - 0.2
    assert expected_calibration_error(confidence, overconfident) == pytest.approx(0.2, abs=0.01)
    table = reliability(confidence, calibrated)
    assert table["clips"].sum() == confidence.size and (table["low"] >= 0.5).all()


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 1.0), st.booleans()), min_size=1, max_size=40))
def test_ece_lies_between_zero_and_one(points: list[tuple[float, bool]]) -> None:
    confidence, correct = map(np.array, zip(*points, strict=True))
    assert 0.0 <= expected_calibration_error(confidence, correct) <= 1.0


def test_traversal_accuracy_reports_the_calibration_of_its_points() -> None:
    starts = np.arange(4) * 500_000
    predictions = pd.DataFrame(
        {
            "t_start_us": np.repeat(starts, 2),
            "t_end_us": np.repeat(starts + 500_000, 2),
            "channel": np.tile([0, 1], 4),
            "terrain": ["grass"] * 8,
            "p_grass": [0.9] * 8,
            "p_gravel": [0.05] * 8,
            "p_asphalt": [0.05] * 8,
        }
    )
    truth = pd.DataFrame({"timestamp": [0, 1_000_000], "terrain_left": ["grass", "gravel"], "terrain_right": ["grass", "grass"]})
    result = traversal_accuracy(predictions, truth)
    assert result["accuracy"] == 0.75 and result["points"] == 4
    assert result["ece"] == pytest.approx(0.15)  # 0.9 confident, 0.75 right
    assert result["reliability"]["clips"].tolist() == [4]


def test_augmented_copies_are_featurised_once_per_training_clip_and_only_with_waveforms() -> None:
    rng = np.random.default_rng(0)
    samples = rng.standard_normal((10, 800)).astype(np.float32)
    split = np.array(["train"] * 6 + ["validation"] * 2 + ["test"] * 2)
    labels = np.array([0, 1, 2] * 3 + [0])
    calls = []

    def recompute(clips: np.ndarray) -> np.ndarray:
        calls.append(len(clips))
        return np.abs(clips[:, None, :40])

    data = ClipSet(recompute(samples), labels, split, samples, recompute)
    calls.clear()
    copies = augmented_copies(data, AugmentConfig(copies=2), rng)
    assert copies.shape == (2, 6, 1, 40) and copies.dtype == np.float16 and sum(calls) == 12
    assert augmented_copies(ClipSet(data.x, labels, split), AugmentConfig(), rng) is None
    assert augmented_copies(data, AugmentConfig(probability=0.0), rng) is None


def _small_clip_set(seed: int) -> ClipSet:
    """36 clips of noise in three classes, features 8 x 16 (the CNN's three poolings: `_small_features`), waveforms
    kept."""
    samples = np.random.default_rng(seed).standard_normal((36, 800)).astype(np.float32)
    split = np.array(["train"] * 24 + ["validation"] * 6 + ["test"] * 6)
    return ClipSet(_small_features(samples), np.arange(36) % 3, split, samples)


def _small_features(clips: np.ndarray, *_) -> np.ndarray:
    return np.abs(clips[:, :128]).reshape(-1, 8, 16)


def test_the_comparison_draws_a_clip_sets_copies_once_for_all_its_seeds(monkeypatch, tmp_path) -> None:
    """Featurising the copies costs as much as a cheap training: one draw a clip set, handed to every seed's training."""
    from keepoff_dagster.audio import comparison
    from keepoff_dagster.audio import training as audio_training
    from keepoff_dagster.audio.config import TrainConfig

    drawn = []
    real_copies = comparison.augmented_copies
    monkeypatch.setattr(comparison, "augmented_copies", lambda *a: drawn.append(1) or real_copies(*a))
    monkeypatch.setattr(audio_training, "augmented_copies", lambda *a: pytest.fail("a training drew copies of its own"))
    monkeypatch.setattr(comparison.feat, "compute", lambda feature, clips, config: _small_features(clips))
    datasets = {"stft": _small_clip_set(0), "gammatone": _small_clip_set(1)}
    config = TrainConfig(epochs=1, batch_size=12)
    rows = comparison.compare(datasets, [], config, [0, 1], [0.5], tmp_path)
    assert len(rows) == 4 and len(drawn) == 2 and set(rows["feature"]) == {"stft", "gammatone"}


def test_the_comparisons_figures_do_not_depend_on_how_many_trainings_run_at_once(tmp_path) -> None:
    """Each training on one thread, its copies drawn once in process or in a pool of two: the same scores to the bit."""
    from keepoff_dagster.audio import comparison
    from keepoff_dagster.audio.config import TrainConfig
    from keepoff_dagster.audio.dataset import featurise
    from keepoff_dagster.audio.features import FeatureConfig

    def gammatone_set(seed: int) -> ClipSet:  # clips long enough for the CNN's poolings, so the workers featurise copies
        samples = np.random.default_rng(seed).standard_normal((36, 2400)).astype(np.float32)
        split = np.array(["train"] * 24 + ["validation"] * 6 + ["test"] * 6)
        return ClipSet(featurise(samples, "gammatone", FeatureConfig()), np.arange(36) % 3, split, samples)

    config = TrainConfig(epochs=2, batch_size=12)
    results = []
    for workers in (1, 2):
        folders = [comparison.save_clip_set(gammatone_set(k), "gammatone", tmp_path / f"{workers}-{k}") for k in range(2)]
        trainings = [comparison.Training(folder, config, seed) for folder in folders for seed in (0, 1)]
        results.append(comparison.run_trainings(trainings, workers=workers))
        assert all((folder / "copies.npy").exists() for folder in folders)
    alone, pooled = results
    assert [r for r, _ in alone] == [r for r, _ in pooled]
    assert all((a == b).all() for (_, a), (_, b) in zip(alone, pooled, strict=True))


@pytest.mark.parametrize(("train_clips", "epochs", "patience"), [(1440, 5, 5), (720, 10, 10), (2880, 3, 3), (5760, 1, 1)])
def test_the_clip_lengths_train_for_the_same_steps(train_clips: int, epochs: int, patience: int) -> None:
    """A length cut into half the 0.5 s clips trains twice the epochs (and waits twice as long), and so on."""
    from keepoff_dagster.audio.comparison import equal_steps
    from keepoff_dagster.audio.config import TrainConfig

    budget = equal_steps(TrainConfig(epochs=5, patience=5), train_clips, reference_clips=1440)
    assert (budget.epochs, budget.patience) == (epochs, patience)
    assert budget.epochs * train_clips == pytest.approx(5 * 1440, rel=0.25)  # clips seen: steps at one batch size
