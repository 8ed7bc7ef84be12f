"""A drive's terrain labels from its clips (audio.labelling): the CNNs' probabilities averaged, the drive's own
terrain shares, a wheel under the motor heard as nothing, smoothed along a wheel's track."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from keepoff_dagster.audio.labelling import (
    LabellingConfig,
    along_track,
    clip_levels,
    drive_prior,
    fix_phase_s,
    label_clips,
    quiet_clips,
)

OFF = LabellingConfig(drive_prior=False, quiet_db=0.0, switch=0.0)


def combined(frames: list[pd.DataFrame], switch: float = 0.0, prior: bool = False, quiet=None) -> pd.DataFrame:
    return label_clips(frames, LabellingConfig(drive_prior=prior, switch=switch), quiet)


def clips(probabilities: np.ndarray, channel: int = 0) -> pd.DataFrame:
    """A wheel's clip predictions in shuffled rows: order by time is the rule's."""
    n = len(probabilities)
    frame = pd.DataFrame({"t_start_us": np.arange(n) * 500_000, "t_end_us": np.arange(1, n + 1) * 500_000, "channel": channel})
    frame["terrain"] = np.asarray(["grass", "gravel", "asphalt"])[probabilities.argmax(1)]
    for k, name in enumerate(("grass", "gravel", "asphalt")):
        frame[f"p_{name}"] = probabilities[:, k]
    return frame.sample(frac=1.0, random_state=0)


def test_the_track_undoes_a_clip_heard_wrong_and_keeps_a_stretch_heard_right() -> None:
    p = np.tile([0.05, 0.9, 0.05], (40, 1))
    p[10] = [0.02, 0.03, 0.95]  # one clip of gravel heard as asphalt: a patch beneath the wheel
    p[20:28] = [0.9, 0.05, 0.05]  # four seconds of grass: the wheel left the path
    smoothed = along_track(p, 0.05)
    assert smoothed.argmax(1)[10] == 1 and (smoothed.argmax(1)[20:28] == 0).all()
    assert np.allclose(smoothed.sum(1), 1.0)
    assert np.array_equal(along_track(p, 0.0).argmax(1)[:10], p.argmax(1)[:10])  # no switching: the evidence alone


def test_combined_averages_the_cnns_and_smooths_each_wheel_in_time_order() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.dirichlet(np.ones(3), 30), rng.dirichlet(np.ones(3), 30)
    mean = combined([clips(a), clips(b)]).sort_values("t_start_us")
    assert np.allclose(mean[["p_grass", "p_gravel", "p_asphalt"]].to_numpy(), (a + b) / 2)
    both = pd.concat([clips(a, 0), clips(b, 1)])
    smoothed = combined([both], 0.05)
    for channel, p in ((0, a), (1, b)):
        own = smoothed[smoothed["channel"] == channel].sort_values("t_start_us")
        assert np.allclose(own[["p_grass", "p_gravel", "p_asphalt"]].to_numpy(), along_track(p, 0.05))


def test_the_drive_prior_finds_the_drives_shares_and_a_terrain_it_never_crosses_needs_stronger_evidence() -> None:
    rng = np.random.default_rng(1)
    truth = rng.choice(3, size=4000, p=[0.7, 0.3, 0.0])  # a park drive: grass and gravel, no asphalt
    likelihood = rng.dirichlet([1.0, 1.0, 1.0], size=len(truth)) + 0.5 * np.eye(3)[truth]
    balanced = likelihood / likelihood.sum(1, keepdims=True)  # what a CNN trained on balanced sessions reports
    posterior, shares = drive_prior(balanced)
    assert np.allclose(posterior.sum(1), 1.0)
    assert shares[0] > shares[1] > 0.1 > 0.01 > shares[2] and abs(shares.sum() - 1) < 1e-9
    assert (posterior.argmax(1) == truth).mean() > (balanced.argmax(1) == truth).mean()
    ambiguous = np.array([[0.45, 0.1, 0.45]])
    assert (ambiguous * shares).argmax() == 0  # grass or asphalt alike: grass, which the drive crosses
    even = rng.dirichlet([2.0, 2.0, 2.0], size=3000)
    even = np.concatenate([even, even[:, [1, 2, 0]], even[:, [2, 0, 1]]])  # every terrain alike: the prior stays even
    assert np.allclose(drive_prior(even)[1], 1 / 3, atol=1e-6)


def test_a_wheel_that_falls_under_the_motor_alone_is_quiet_and_a_change_both_wheels_hear_is_not() -> None:
    levels = np.full((60, 2), -45.0)
    levels[:, 1] -= 1.5  # the microphones' own offset
    levels[10:14, 0] -= 4.0  # the left wheel's contact sound under the motor for two seconds
    levels[30:, :] -= 3.0  # both wheels onto quieter ground
    quiet = quiet_clips(levels, drop_db=2.0)
    assert quiet[10:14, 0].all() and quiet.sum() == 4
    levels[40:44, 1] -= 5.0  # now the right wheel
    assert quiet_clips(levels, drop_db=2.0)[40:44, 1].all()


def test_clip_levels_are_each_clips_mean_square_in_db() -> None:
    rate, t = 1000, np.arange(3000) / 1000
    samples = np.stack([0.1 * np.sin(2 * np.pi * 50 * t), 0.01 * np.sin(2 * np.pi * 70 * t)], axis=1)
    samples[1000:1500, 0] *= 10
    levels = clip_levels(samples, rate, 0.5)[[0, 1, 2, 5]]  # the clips from 0, 0.5, 1 and 2.5 s
    assert np.allclose(levels[:, 1], 20 * np.log10(0.01 / np.sqrt(2)), atol=1e-6)
    assert np.allclose(levels[[0, 1, 3], 0], 20 * np.log10(0.1 / np.sqrt(2)), atol=1e-6)
    assert abs(levels[2, 0] - 20 * np.log10(1 / np.sqrt(2))) < 1e-6


def test_combined_with_the_prior_and_quiet_clips_takes_the_neighbours_word_for_a_clip_heard_as_nothing() -> None:
    p = np.tile([0.1, 0.88, 0.02], (20, 1))
    p[8:11] = [0.01, 0.01, 0.98]  # the quiet stretch, heard confidently as asphalt
    frame = pd.concat([clips(p, 0), clips(p[:, [1, 0, 2]], 1)])
    quiet = ((frame["channel"] == 0) & frame["t_start_us"].between(8 * 500_000, 10 * 500_000)).to_numpy()
    left = lambda out: out[out["channel"] == 0].sort_values("t_start_us")["terrain"].to_numpy()  # noqa: E731
    assert (left(combined([frame], 0.05))[8:11] == "asphalt").all()  # three confident clips outweigh the track
    assert (left(combined([frame], 0.05, quiet=quiet)) == "gravel").all()
    assert (left(combined([frame], 0.0, prior=True)) == left(combined([frame], 0.0))).all()  # a prior alone: the same calls here


def test_label_clips_refuses_predictions_of_other_clips_and_marks_the_quiet_ones() -> None:
    rng = np.random.default_rng(2)
    a = clips(rng.dirichlet(np.ones(3), 12))
    with pytest.raises(ValueError, match="same clips"):
        label_clips([a, a.sort_values("t_start_us")], OFF)
    quiet = np.zeros(12, bool)
    quiet[3] = True
    out = label_clips([a], OFF, quiet)
    assert out["quiet"].tolist() == quiet.tolist()
    assert np.allclose(out[["p_grass", "p_gravel", "p_asphalt"]].to_numpy()[3], 1 / 3)
    assert label_clips([a.iloc[:0]], LabellingConfig()).empty  # a drive without clips: no labels, no error


def test_quiet_clips_compare_each_wheel_with_the_others_and_never_a_lone_microphone() -> None:
    levels = np.full((40, 3), -40.0)
    levels[5:9, 2] -= 4.0
    assert np.flatnonzero(quiet_clips(levels, 2.0).any(axis=0)).tolist() == [2]
    assert not quiet_clips(levels[:, :1] - 10, 2.0).any()
    assert not quiet_clips(levels, 0.0).any()  # 0 dB: the rule off


def test_the_clips_are_cut_so_that_one_is_centred_on_each_fix() -> None:
    for start_us, fix_us in ((0, 500_000), (1_000_000, 1_700_000), (3_000_000, 3_100_000)):
        phase = fix_phase_s(fix_us, start_us, 0.5)
        assert 0 <= phase < 0.5
        assert abs(((fix_us - start_us) * 1e-6 - phase) % 0.5 - 0.25) < 1e-9  # the fix half a clip into its clip
