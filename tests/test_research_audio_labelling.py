"""The labelling rules of issue 44's research (research/audio_labelling.py): CNNs' probabilities averaged, and smoothed
along a wheel's track."""

from __future__ import annotations

import numpy as np
import pandas as pd
from audio_labelling import along_track, combined


def clips(probabilities: np.ndarray, channel: int = 0) -> pd.DataFrame:
    """A wheel's clip predictions as research/audio_overlap.py keeps them (shuffled rows: order by time is the rule's)."""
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
