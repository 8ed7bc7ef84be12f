"""The route segmenter's parts: U-Net shapes and storage, the masked loss, batched augmentation, pseudo-labels, metrics."""

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from keepoff_dagster.segmentation.augment import AugmentConfig, CropSampler, elastic_field, warp
from keepoff_dagster.segmentation.data import ScanSet, normalise, reduce_labels, reduce_truth
from keepoff_dagster.segmentation.evaluation import goal_table
from keepoff_dagster.segmentation.goals import Goals
from keepoff_dagster.segmentation.inference import route_probability
from keepoff_dagster.segmentation.metrics import evaluate
from keepoff_dagster.segmentation.pseudo import (
    PseudoLabelConfig,
    merge_labels,
    pseudo_probability,
    tiled_probability,
)
from keepoff_dagster.segmentation.training import (
    UNLABELLED,
    class_weights,
    masked_loss,
    pu_loss,
)
from keepoff_dagster.segmentation.unet import UNet, UNetConfig, from_artifact, load_artifact, to_artifact, weights_digest


def test_unet_keeps_the_size_and_round_trips_as_a_state_dict(tmp_path: Path) -> None:
    model = UNet(UNetConfig(depth=3, width=4)).eval()
    x = torch.randn(2, 1, 64, 64)
    assert model(x).shape == (2, 1, 64, 64)
    torch.save(to_artifact(model, {"train_width": 64}), tmp_path / "m.pt")
    loaded, config = from_artifact(load_artifact(tmp_path / "m.pt"))
    assert config == {"unet": {"depth": 3, "width": 4}, "train_width": 64}
    assert torch.equal(loaded(x), model(x))


def test_the_loss_ignores_unknown_pixels_and_balances_the_classes() -> None:
    labels = torch.tensor([[[[1, 1, 1, 0], [255, 255, 255, 255]]]], dtype=torch.uint8)
    logits = torch.zeros(1, 1, 2, 4)
    other = logits.clone()
    other[..., 1, :] = 50.0  # only unknown pixels change
    weights = class_weights(labels.numpy(), cap=30.0)
    assert weights == (pytest.approx(4 / 6), pytest.approx(2.0))  # both classes weigh the same in total
    assert masked_loss(logits, labels, weights) == pytest.approx(masked_loss(other, labels, weights))
    assert masked_loss(logits, torch.full_like(labels, 255), weights) == 0.0
    # Unlabelled in-range pixels count only when asked to, as weak not-route evidence.
    unlabelled = torch.where(labels == 255, UNLABELLED, labels).to(torch.uint8)
    assert masked_loss(other, unlabelled, weights) == pytest.approx(masked_loss(other, labels, weights))
    assert masked_loss(other, unlabelled, weights, 0.5) > masked_loss(other, labels, weights) + 10.0


def test_warp_identity_rotation_and_corners() -> None:
    image = torch.arange(64.0).view(1, 1, 8, 8)
    mask = (torch.arange(64) % 3).view(1, 1, 8, 8).to(torch.uint8)
    centre = torch.tensor([[4.0, 4.0]])  # pixel 4 lands on output pixel 8 // 2
    one, zero = torch.ones(1), torch.zeros(1)
    x, y = warp(image, mask, centre, zero, one, one, 8)
    assert torch.allclose(x, image, atol=1e-4) and torch.equal(y, mask)
    odd = (torch.arange(81) % 3).view(1, 1, 9, 9).to(torch.uint8)  # an odd size turns about a pixel centre
    _, y = warp(odd.float(), odd, torch.tensor([[4.0, 4.0]]), torch.tensor([math.pi / 2]), one, one, 9)
    turned = [torch.from_numpy(np.rot90(odd[0, 0].numpy(), k=k).copy()) for k in (1, -1)]
    assert any(torch.equal(y[0, 0], t) for t in turned)  # a quarter turn moves every pixel, none is lost
    _, y = warp(image, mask, centre, torch.tensor([math.pi / 4]), one, one, 8)
    assert y[0, 0, 0, 0] == 255 and y[0, 0, 4, 4] != 255  # rotated corners come from outside: unknown
    _, y = warp(odd.float(), odd, torch.tensor([[4.0, 4.0]]), zero, -one, one, 9)
    assert torch.equal(y[0, 0], odd[0, 0].flip(-1))


def test_crops_centre_on_labels_of_both_classes_and_are_seeded() -> None:
    images = torch.randn(3, 1, 64, 64)
    masks = torch.full((3, 1, 64, 64), 255, dtype=torch.uint8)
    masks[0, 0, 10, 10] = 1
    masks[2, 0, 50, 40] = 0
    config = AugmentConfig(labelled_centre_share=1.0, scale_range=(1.0, 1.0), elastic_alpha_px=0.0)
    sampler = CropSampler(images, masks, 16, config, seed=3, groups=["a", "a", "b"])
    x, y = sampler.sample(64)
    assert x.shape == (64, 1, 16, 16) and y.dtype == torch.uint8
    centre = y[:, 0, 8, 8]  # the centre pixel lands on output pixel (crop // 2, crop // 2) whatever the rotation
    route, other = (centre == 1).float().mean(), (centre == 0).float().mean()
    assert 0.3 < route < 0.7 and 0.3 < other < 0.7 and route + other == 1  # half on each class, however rare
    again = CropSampler(images, masks, 16, config, seed=3, groups=["a", "a", "b"]).sample(64)
    assert torch.equal(again[1], y)
    field = elastic_field(2, 16, AugmentConfig(elastic_alpha_px=3.0, elastic_sigma_px=2.0), torch.Generator().manual_seed(0))
    assert field.shape == (2, 16, 16, 2) and field.abs().max() == pytest.approx(3.0)


class Brightness(torch.nn.Module):
    """A stand-in segmenter: the logit is the pixel value."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x


def test_tiles_fold_back_and_rotations_average_back_into_place() -> None:
    image = np.linspace(-3, 3, 64 * 64, dtype=np.float32).reshape(64, 64)
    tiled = tiled_probability(Brightness(), torch.from_numpy(image)[None, None], tile=16, stride=8)
    assert np.allclose(tiled[0, 0].numpy(), 1 / (1 + np.exp(-image)), atol=1e-6)
    rotated = pseudo_probability(Brightness(), image, PseudoLabelConfig(tile=16, stride=8, rotations=3), np.random.default_rng(0))
    inner = slice(16, 48)
    assert np.abs(rotated[inner, inner] - 1 / (1 + np.exp(-image[inner, inner]))).max() < 0.05


def test_merge_keeps_audio_labels_and_confident_pseudo_labels() -> None:
    probability = np.array([[0.95, 0.5, 0.05, 0.95]])
    audio = np.array([[255, 255, 255, 0]], np.uint8)
    assert merge_labels(probability, audio, PseudoLabelConfig()).tolist() == [[1, 255, 0, 0]]


def test_ring_cuts_label_each_rings_surest_pixels_as_far_as_the_decision_allows() -> None:
    # A model sure near the radar (the centre) and unsure far out: one cut of 0.7 labels no far pixel.
    width = 32
    rows, cols = np.indices((width, width)) + 0.5
    radius = np.hypot(rows - width / 2, cols - width / 2)
    rng = np.random.default_rng(0)
    probability = np.where(radius < 8, rng.choice([0.02, 0.98], (width, width)), rng.uniform(0.3, 0.6, (width, width)))
    audio = np.full((width, width), 255, np.uint8)
    config = PseudoLabelConfig(route_above=0.7, not_route_below=0.1, rings=4, ring_route_share=0.1, ring_not_route_share=0.3)
    far = (radius >= 8) & (radius < 16)
    assert not (merge_labels(probability, audio, PseudoLabelConfig(route_above=0.7, not_route_below=0.1))[far] != 255).any()
    merged = merge_labels(probability, audio, config)
    for inner, outer in ((8, 12), (12, 16)):
        ring = (radius >= inner) & (radius < outer)
        route, other = merged[ring] == 1, merged[ring] == 0
        assert route.mean() == pytest.approx(0.1, abs=0.03) and other.mean() == pytest.approx(0.3, abs=0.03)
        assert probability[ring][route].min() >= 0.5 > probability[ring][other].max()
    near = radius < 8
    assert (merged[near] == np.where(probability[near] > 0.5, 1, 0)).all()  # the global cuts still hold there
    # Never past the decision: a ring the model calls all not-route gets no route label.
    assert not (merge_labels(np.full((width, width), 0.2), audio, config) == 1).any()


def test_label_and_truth_reduction() -> None:
    labels = np.array([[1, 255, 0, 255], [255, 255, 255, 1], [255, 255, 0, 0], [255, 255, 0, 255]], np.uint8)
    assert reduce_labels(labels, 2).tolist() == [[1, 255], [255, 0]]  # a block with both labels is unknown
    truth = np.array([[1, 1, 0, 255], [1, 0, 0, 255], [255, 255, 1, 0], [255, 255, 0, 1]], np.uint8)
    assert reduce_truth(truth, 2).tolist() == [[1, 0], [255, 0]]


def test_metrics_pool_over_scans_and_leave_driven_paths_out_of_the_undriven_iou() -> None:
    truth = np.array([[[1, 1, 0, 0, 255, 1]]], np.uint8)
    predicted = np.array([[[1, 0, 1, 0, 1, 1]]], np.uint8)
    undriven = np.array([[[0, 0, 0, 0, 0, 1]]], np.uint8)
    scores = evaluate(predicted, truth, undriven)
    assert scores["route_iou"] == pytest.approx(2 / 4) and scores["pixel_accuracy"] == pytest.approx(3 / 5)
    assert scores["undriven_route_iou"] == pytest.approx(1 / 2)  # the undriven route pixel right, one false alarm
    assert scores["undriven_route_recall"] == 1.0 and scores["undriven_route_precision"] == pytest.approx(1 / 2)
    # A scan that sees no never-driven path adds nothing to those scores (its false alarms are elsewhere).
    pair = evaluate(
        np.concatenate([predicted, np.ones_like(predicted)]),
        np.concatenate([truth, truth * 0]),
        np.concatenate([undriven, undriven * 0]),
    )
    assert pair["undriven_route_iou"] == pytest.approx(1 / 2) and pair["scans"] == 2
    assert normalise(np.full((8, 8), 7, np.uint8)).max() == 0.0


def test_a_scan_set_selects_every_per_scan_array_alike() -> None:
    scans = ScanSet(
        np.array(["a", "b", "c"]), np.arange(3), np.array(["short", "long", "short"]), np.zeros((3, 4, 4), np.uint8),
        np.full((3, 4, 4), 255, np.uint8), None, None,
    )  # fmt: skip
    short = scans.select(scans.range_modes == "short")
    assert len(short) == 2 and short.sequence_ids.tolist() == ["a", "c"] and short.images.shape == (2, 4, 4)
    assert short.hand_labels is None


def test_the_pu_loss_corrects_the_unlabelled_risk_and_stays_non_negative() -> None:
    # Two route labels, two unlabelled pixels (one of them an unlabelled route pixel), one not-route label.
    labels = torch.tensor([[[[1, 1, UNLABELLED, UNLABELLED, 0]]]], dtype=torch.uint8)
    confident = torch.tensor([[[[5.0, 5.0, 5.0, -5.0, -5.0]]]])  # calls the unlabelled route pixel route
    timid = torch.tensor([[[[5.0, 5.0, -5.0, -5.0, -5.0]]]])  # calls every unlabelled pixel not route
    assert pu_loss(confident, labels, prior=0.5) < pu_loss(timid, labels, prior=0.5)  # a prior of half: one is route
    assert pu_loss(timid, labels, prior=0.05) < pu_loss(confident, labels, prior=0.05)  # a small prior: likely not
    # Where the corrected unlabelled risk goes negative (an over-fitted model), the loss still counts it positively.
    overfit = torch.tensor([[[[-1.0, -1.0, -30.0, -30.0, -30.0]]]], requires_grad=True)
    softplus = torch.nn.functional.softplus
    corrected = softplus(torch.tensor(-30.0)) - 0.9 * softplus(torch.tensor(-1.0))
    assert corrected < 0
    expected = 0.9 * softplus(torch.tensor(1.0)) + 0.5 * -corrected + 0.5 * 0.1 * softplus(torch.tensor(-30.0))
    assert pu_loss(overfit, labels, prior=0.9).item() == pytest.approx(expected.item(), rel=1e-5)
    # No class weights: with only labelled pixels it is the prior-weighted cross-entropy.
    both = torch.tensor([[[[1, 0]]]], dtype=torch.uint8)
    zero = torch.zeros(1, 1, 1, 2)
    assert pu_loss(zero, both, prior=0.2).item() == pytest.approx(0.2 * math.log(2) + 0.8 * math.log(2))


def test_normalise_removes_the_local_background() -> None:
    ramp = np.tile(np.linspace(0, 100, 64, dtype=np.float32), (64, 1))  # a slow trend, as grass brightness wanders
    path = ramp.copy()
    path[:, 30:34] -= 10.0  # a darker band on it
    out = normalise(path)
    band, beside = out[:, 30:34].mean(), out[:, 20:28].mean()
    assert band < beside - 1.0  # the band stands out against the ground beside it
    assert abs(out[:, 5:15].mean() - out[:, 45:55].mean()) < 0.5  # the trend is gone


def test_predictions_scale_up_before_the_decision_and_the_goals_are_each_checked() -> None:
    class Centre(torch.nn.Module):  # route in the middle quarter at the training width, whatever the scan
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            out = torch.full_like(x, -10.0)
            out[..., 1:3, 1:3] = 10.0
            return out

    up = route_probability(Centre(), 4, np.zeros((1, 8, 8), np.uint8)) >= 0.5
    assert up.shape == (1, 8, 8) and up[0, 3:5, 3:5].all() and not up[0, 0, 0]
    table = pd.DataFrame(
        [
            {"method": "stage 2", "route_iou_short": 0.42, "route_iou_long": 0.12, "undriven_route_recall": 0.6},
            {"method": "full", "route_iou_short": 0.45, "route_iou_long": 0.20, "undriven_route_recall": 0.9},
            {"method": "threshold", "route_iou_short": 0.24, "route_iou_long": 0.03, "undriven_route_recall": 0.0},
        ]
    )
    goals = goal_table(table, "stage 2", "full", "threshold", Goals())
    failed = goals.loc[~goals["passed"], "goal"].tolist()
    assert failed == [  # 0.12 < 0.15, < 0.03 + 0.10, < 0.85 x 0.20; the short range and the never-driven recall pass
        "route IoU, long range",
        "route IoU, long range, over the best single threshold",
        "route IoU, long range, share of full supervision",
    ]
    over = goals["goal"] == "route IoU, short range, over the best single threshold"
    assert goals.loc[over, "bound"].item() == pytest.approx(0.39)


def test_openvino_decides_as_pytorch_and_runs_where_the_scans_pay_for_its_compile(monkeypatch: pytest.MonkeyPatch) -> None:
    """The CPU runtime (segmentation/runtime.py): the same logits as the module to float32 rounding, so the same
    decisions; `predict` and the pseudo-labels compile only for work above COMPILE_PAYS_PIXELS, the pseudo-labels for
    the tiles' shape; a model trained further runs with its new weights, not the old ones found in the cache."""
    from keepoff_dagster.segmentation import runtime
    from keepoff_dagster.segmentation.pseudo import pseudo_label_scans
    from keepoff_dagster.segmentation.training import predict

    torch.manual_seed(0)
    model = UNet(UNetConfig(depth=2, width=4)).eval()
    images = normalise(np.random.default_rng(0).integers(0, 256, (4, 64, 64)).astype(np.uint8))
    x = torch.from_numpy(images[:, None])
    with torch.no_grad():
        assert torch.allclose(runtime.compile_unet(model, 64, 64)(x), model(x), atol=1e-4)
    compiled, compile_unet = [], runtime.compile_unet
    monkeypatch.setattr(runtime, "compile_unet", lambda m, h, w: compiled.append((h, w)) or compile_unet(m, h, w))
    by_torch = predict(model, images, views=4)  # 64 x 64 x 4 x 4 pixels: far below what pays
    assert compiled == []
    monkeypatch.setattr(runtime, "COMPILE_PAYS_PIXELS", 0)
    by_openvino = predict(model, images, views=4)
    assert compiled == [(64, 64)]
    np.testing.assert_allclose(by_openvino, by_torch, atol=1e-5)
    assert np.mean((by_openvino >= 0.5) == (by_torch >= 0.5)) >= 0.999

    scan = np.random.default_rng(1).integers(0, 256, (1, 64, 64)).astype(np.uint8)
    scans = ScanSet(np.array(["a"]), np.arange(1), np.array(["short"]), scan, np.full_like(scan, 255), None, None)
    pseudo_label_scans(model, scans, PseudoLabelConfig(tile=16, stride=8, rotations=2), np.random.default_rng(0))
    assert compiled[-1] == (16, 16)  # the tiles' shape
    with torch.no_grad():
        next(model.parameters()).add_(0.1)  # trained further: converted again, not the old weights found
        np.testing.assert_allclose(predict(model, images), torch.sigmoid(model(x))[:, 0].numpy(), atol=1e-5)


def test_a_converted_model_is_cached_by_its_weights_and_read_again_without_tracing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A later process finds OpenVINO's model of the same weights on disk and compiles it without tracing the module (the
    frontend's 130 MiB of peak memory); a cached file that is not of these weights is converted again, with a warning;
    a cache folder that cannot be made caches nothing."""
    import openvino

    from keepoff_dagster.segmentation import runtime

    monkeypatch.setenv(runtime.CACHE_ENV, str(tmp_path))
    torch.manual_seed(0)
    model = UNet(UNetConfig(depth=2, width=4)).eval()
    x = torch.from_numpy(normalise(np.random.default_rng(0).integers(0, 256, (2, 32, 32)).astype(np.uint8))[:, None])
    traced = runtime.compile_unet(model, 32, 32)(x)
    cached = tmp_path / "openvino" / f"{weights_digest(model.state_dict())}-32x32.xml"
    assert sorted(p.name for p in cached.parent.iterdir()) == [cached.with_suffix(".bin").name, cached.name]

    with monkeypatch.context() as patched:
        patched.setattr(openvino, "convert_model", lambda *args, **kwargs: pytest.fail("traced again"))
        torch.testing.assert_close(runtime.compile_unet(model, 32, 32)(x), traced, rtol=0, atol=0)

    other = UNet(UNetConfig(depth=2, width=4)).eval()  # other weights' model put where these weights' would be
    runtime._converted(other, weights_digest(model.state_dict()) + "x", 32, 32)
    for suffix in (".xml", ".bin"):
        cached.with_name(f"{weights_digest(model.state_dict())}x-32x32{suffix}").replace(cached.with_suffix(suffix))
    with pytest.warns(UserWarning, match="not a converted model of these weights"):
        again = runtime.compile_unet(model, 32, 32)(x)
    torch.testing.assert_close(again, traced, rtol=0, atol=0)

    monkeypatch.setenv(runtime.CACHE_ENV, str(cached))  # a cache folder that cannot be made: compiled, nothing cached
    torch.testing.assert_close(runtime.compile_unet(model, 32, 32)(x), traced, rtol=0, atol=0)
    assert sorted(p.name for p in cached.parent.iterdir()) == [cached.with_suffix(".bin").name, cached.name]
