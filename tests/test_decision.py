"""The route decision: each trained model stores its cut a range mode, and everything that decides reads it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import synthetic_scan
from hypothesis import given
from hypothesis import strategies as st

from keepoff_dagster.formats.cartesian import pixel_ranges
from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE, UNKNOWN
from keepoff_dagster.mapping.grid import RouteMapConfig
from keepoff_dagster.presets import curriculum
from keepoff_dagster.segmentation.config import UNetConfig, with_overrides
from keepoff_dagster.segmentation.curriculum import train_curriculum
from keepoff_dagster.segmentation.data import ScanSet, normalise
from keepoff_dagster.segmentation.decision import UNCUT, ShareCuts, decide, recentred, scan_cuts, share_cuts
from keepoff_dagster.segmentation.evaluation import gate_table, model_probability, route_masks, with_route_cuts
from keepoff_dagster.segmentation.goals import Gate
from keepoff_dagster.segmentation.inference import segment
from keepoff_dagster.segmentation.threshold import LabelFreeCuts
from keepoff_dagster.segmentation.training import predict
from keepoff_dagster.segmentation.unet import UNet, from_artifact, load_artifact, to_artifact

DISC = pixel_ranges(40) < 20


def test_the_share_cut_calls_that_share_of_each_modes_disc_route() -> None:
    rng = np.random.default_rng(0)
    probability = np.stack([rng.uniform(0, 1, (40, 40)), rng.uniform(0, 0.2, (40, 40)), rng.uniform(0, 0.2, (40, 40))])
    cuts = share_cuts(probability, ["short", "long", "long"], share=0.1)
    assert (probability[0][DISC] > cuts["short"]).mean() == pytest.approx(0.1, abs=0.01)
    assert (probability[1:][:, DISC] > cuts["long"]).mean() == pytest.approx(0.1, abs=0.01)
    assert cuts["short"] == pytest.approx(0.9, abs=0.03) and cuts["long"] == pytest.approx(0.18, abs=0.01)
    assert share_cuts(np.ones((1, 40, 40)), ["short"], 0.1)["short"] < 1  # always some pixel not route
    exact = np.quantile(probability[1:][:, DISC], 0.9)  # the histogram reads the quantile to within a bin
    assert cuts["long"] == pytest.approx(exact, abs=2 / ShareCuts.BINS)
    counter = ShareCuts(0.1)  # counted a batch at a time, as a trained model's training scans are
    for k, mode in enumerate(["short", "long", "long"]):
        counter.add(probability[k : k + 1], [mode])
    assert counter.cuts() == cuts


def test_a_trained_model_stores_the_cut_that_calls_its_route_share_of_its_training_scans(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    images = normalise(rng.integers(0, 255, (4, 64, 64)).astype(np.uint8))
    labels = np.full((4, 64, 64), UNKNOWN, np.uint8)
    labels[:, 30:34, 8:56], labels[:, 10:14, 8:56] = ROUTE, NOT_ROUTE
    config = with_overrides(curriculum("tiny"), {"route_share": 0.2})
    trained = train_curriculum(config, ("stage1",), images, labels, preset="tiny", seed=0, groups=["short"] * 2 + ["long"] * 2)
    cuts = trained.artifact["config"]["route_cuts"]
    model, _ = from_artifact(trained.artifact)
    probability = predict(model, images, views=config.views)
    for mode, pick in (("short", slice(0, 2)), ("long", slice(2, 4))):
        assert (probability[pick][:, pixel_ranges(64) < 32] >= cuts[mode]).mean() == pytest.approx(0.2, abs=0.01)
    assert "route_cuts" not in trained.last_iterate["config"]  # the cut is the average's, not the last iterate's
    torch.save(trained.artifact, tmp_path / "model.pt")
    assert load_artifact(tmp_path / "model.pt")["config"]["route_cuts"] == cuts  # validated on load
    alone = train_curriculum(config, ("stage1",), images, labels, preset="tiny", seed=0)
    assert set(alone.artifact["config"]["route_cuts"]) == {"short", "long"}  # no range modes given: one cut for both


def _artifact(cuts: dict[str, float] | None) -> dict:
    torch.manual_seed(0)
    artifact = to_artifact(UNet(UNetConfig(depth=2, width=4)).eval(), {"train_width": 64, "views": 1})
    return artifact if cuts is None else {**artifact, "config": {**artifact["config"], "route_cuts": cuts}}


def test_route_masks_decide_each_scan_at_its_range_modes_stored_cut() -> None:
    images = np.random.default_rng(2).integers(0, 255, (2, 64, 64)).astype(np.uint8)
    modes = ["short", "long"]
    probability = model_probability(_artifact(None), images)
    low, high = float(probability.min()), float(probability.max())
    masks = route_masks(_artifact({"short": low + 1e-7, "long": high}), images, modes)
    assert masks[0].mean() == pytest.approx(1, abs=0.01) and masks[1].mean() < 0.01
    uncut = route_masks(_artifact(None), images, modes)  # saved before models stored a cut: p >= 0.5
    assert np.array_equal(uncut, (probability >= UNCUT).astype(np.uint8))
    assert list(scan_cuts({"route_cuts": {"short": 0.3}}, ["short", "long"])) == pytest.approx([0.3, UNCUT])


def test_keepoff_segment_decides_at_the_stored_cut() -> None:
    scan = synthetic_scan(1000, num_bins=64)
    model, _ = from_artifact(_artifact(None))
    masks = [segment(model, 64, scan, 0.5, 64, 0.5, cut=cut)[0] for cut in (1e-6, UNCUT, 1 - 1e-6)]
    in_range = masks[0] != UNKNOWN
    assert (masks[0][in_range] == ROUTE).all() and (masks[2][in_range] == NOT_ROUTE).all()
    route_share = [float((m[in_range] == ROUTE).mean()) for m in masks]
    assert route_share[0] >= route_share[1] >= route_share[2]


@given(st.floats(0.001, 0.999), st.floats(0.001, 0.999), st.integers(1, 5))
def test_recentring_puts_the_cut_at_one_half_and_keeps_the_order(p: float, cut: float, looks: int) -> None:
    shifted = recentred(np.array([p, cut], np.float32), cut)
    assert shifted[1] == pytest.approx(0.5, abs=1e-5)
    if abs(p - cut) > 1e-5:  # nearer than that, float32 (as scans' probabilities are held) may round p past the cut
        assert (shifted[0] >= 0.5) == (p > cut)
    # fused as the route map fuses (log-odds summed), looks that each decide route make a route cell
    floor = RouteMapConfig().probability_floor
    q = np.clip(shifted[0], floor, 1 - floor)
    fused = looks * np.log(q / (1 - q))
    assert (fused >= 0) == (q >= 0.5)


def test_one_cut_or_one_a_scan_decides_the_same() -> None:
    probability = np.random.default_rng(1).uniform(0, 1, (3, 8, 8)).astype(np.float32)
    assert np.array_equal(decide(probability, 0.4), decide(probability, np.full(3, 0.4)))
    assert decide(probability, np.array([0.0, 1.1, 0.5]))[0].all() and not decide(probability, np.array([0, 1.1, 0.5]))[1].any()


def test_a_model_saved_without_cuts_gets_them_fitted_as_training_stores_them() -> None:
    images = np.random.default_rng(3).integers(0, 255, (3, 64, 64)).astype(np.uint8)
    train = ScanSet(np.array(["a"] * 3), np.arange(3), np.array(["short", "long", "long"]), images, images, None, None)
    fitted = with_route_cuts(_artifact(None), train, 0.1)
    expected = share_cuts(model_probability(_artifact(None), images), train.range_modes, 0.1)
    assert fitted["config"]["route_cuts"] == expected and set(expected) == {"short", "long"}
    stored = _artifact({"short": 0.3, "long": 0.4})
    assert with_route_cuts(stored, train, 0.1) is stored  # a stored cut is the model's own: kept


def test_the_label_free_thresholds_call_the_share_and_separate_the_audio_labels_without_hand_labels() -> None:
    rng = np.random.default_rng(0)
    smoothed = rng.normal(0, 1, (6, 64, 64)).astype(np.float32)
    smoothed[:, 30:34, :] += 4.0  # a bright path
    labels = np.full(smoothed.shape, UNKNOWN, np.uint8)
    labels[:, 31:33, 10:50], labels[:, 5:8, 10:50] = ROUTE, NOT_ROUTE  # audio: on the path, and off it
    counter = LabelFreeCuts(share=0.06)
    counter.add(smoothed[:3], labels[:3], np.array(["short"] * 3))
    counter.add(smoothed[3:], labels[3:], np.array(["short"] * 3))  # a batch at a time, as the evaluation adds drives
    cuts = counter.cuts()
    disc = pixel_ranges(64) < 32
    share, audio = cuts["share"]["short"], cuts["audio"]["short"]
    assert share.polarity == 1 and (share.route(smoothed)[:, disc] == ROUTE).mean() == pytest.approx(0.06, abs=0.002)
    assert audio.polarity == 1 and 0.5 < audio.threshold < 3.5  # between the two classes' values
    assert (audio.route(smoothed)[labels == ROUTE] == ROUTE).mean() > 0.95
    assert (audio.route(smoothed)[labels == NOT_ROUTE] == NOT_ROUTE).mean() > 0.95
    dark = LabelFreeCuts(share=0.06)
    dark.add(-smoothed, labels, np.array(["short"] * 6))
    assert dark.cuts()["share"]["short"].polarity == -1 and dark.cuts()["audio"]["short"].polarity == -1
    with pytest.raises(ValueError, match="route and not-route"):
        only_route = LabelFreeCuts(share=0.06)
        only_route.add(smoothed, np.where(labels == NOT_ROUTE, UNKNOWN, labels), np.array(["short"] * 6))
        only_route.cuts()


def test_the_gate_bars_each_baseline_at_short_range_and_at_long_range_only_above_all_route() -> None:
    table = pd.DataFrame(
        [
            {"method": "stage 2", "route_iou_short": 0.30, "route_iou_long": 0.05},
            {"method": "threshold", "route_iou_short": 0.27, "route_iou_long": 0.02},
            {"method": "baseline", "route_iou_short": 0.29, "route_iou_long": 0.10},
            {"method": "all route", "route_iou_short": 0.06, "route_iou_long": 0.03},
        ]
    )
    gate = gate_table(table, "stage 2", ["threshold", "baseline"], "all route", Gate(margin=0.02))
    rows = {bar: (gated, passed) for bar, gated, passed in gate[["bar", "gated", "passed"]].itertuples(index=False)}
    assert rows == {
        "route IoU, short range, over threshold": (True, True),  # 0.30 >= 0.27 + 0.02
        "route IoU, short range, over baseline": (True, False),  # 0.30 < 0.29 + 0.02
        "route IoU, long range, over threshold": (False, True),  # 0.02 <= all route's 0.03: not gated
        "route IoU, long range, over baseline": (True, False),  # 0.10 > 0.03: gated, and 0.05 < 0.12
    }
