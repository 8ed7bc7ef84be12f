"""The instrument route figures are read with: range bands, the weight average, rotation averaging, the study."""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import study
import torch
from conftest import empty_tracking_store, keepoff, labelled_shards
from study import (
    DECISION,
    load_park,
    markdown,
    run_study,
    share_cut_label,
    summarise,
    train_methods,
)

from keepoff_dagster.formats.cartesian import pixel_ranges
from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE, UNKNOWN
from keepoff_dagster.presets import curriculum
from keepoff_dagster.segmentation.config import with_overrides
from keepoff_dagster.segmentation.curriculum import train_curriculum
from keepoff_dagster.segmentation.data import ScanSet, load_scans, normalise
from keepoff_dagster.segmentation.evaluation import band_table
from keepoff_dagster.segmentation.metrics import RANGE_BANDS_M, evaluate_bands
from keepoff_dagster.segmentation.training import TrainingState, predict
from keepoff_dagster.segmentation.unet import UNet

ROOT = Path(__file__).resolve().parents[1]


def ringed(width: int, resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """Truth: route within 30 m of the radar, not route beyond, unknown past 50 m. Prediction: route within 15 m and
    on the left half of the scan. Per band, then: 0-15 m IoU 1; 15-30 m half the route found (IoU 0.5, precision 1,
    recall 0.5, the grid being mirror-symmetric); 30-50 m no route, half the pixels called route (IoU 0, precision 0)."""
    distance = pixel_ranges(width, resolution)
    truth = np.where(distance < 30, ROUTE, NOT_ROUTE).astype(np.uint8)
    truth[distance >= 50] = UNKNOWN
    predicted = np.zeros((width, width), np.uint8)
    predicted[:, : width // 2] = ROUTE
    predicted[distance < 15] = ROUTE
    return predicted[None], truth[None]


@pytest.mark.parametrize(("width", "resolution"), [(200, 0.5), (104, 1.0)])
def test_route_figures_per_range_band_on_a_mask_with_known_answers(width: int, resolution: float) -> None:
    predicted, truth = ringed(width, resolution)
    rows = {row["band"]: row for row in evaluate_bands(predicted, truth, resolution, RANGE_BANDS_M["short"])}
    assert list(rows) == ["0-15 m", "15-30 m", "30-50 m"]
    assert rows["0-15 m"]["route_iou"] == 1.0 and rows["0-15 m"]["recall"] == 1.0
    assert rows["15-30 m"]["route_iou"] == 0.5
    assert rows["15-30 m"]["precision"] == 1.0 and rows["15-30 m"]["recall"] == 0.5
    assert rows["30-50 m"]["route_iou"] == 0.0 and rows["30-50 m"]["precision"] == 0.0
    assert np.isnan(rows["30-50 m"]["recall"])  # no route there to find
    assert rows["30-50 m"]["route_pixels"] == 0
    band = (pixel_ranges(width, resolution) >= 15) & (pixel_ranges(width, resolution) < 30)
    assert rows["15-30 m"]["route_pixels"] == int(band.sum())


def test_the_band_table_reads_each_scans_resolution_and_pools_each_range_mode() -> None:
    short_p, short_t = ringed(200, 0.5)  # a short-range scan at 0.5 m a pixel: 100 m across
    long_p, long_t = np.ones((1, 200, 200), np.uint8), np.full((1, 200, 200), ROUTE, np.uint8)  # long: all route, found
    undriven = np.zeros((2, 200, 200), np.uint8)
    undriven[0][short_t[0] == ROUTE] = 1  # every short-range route pixel on a never-driven path
    scans = ScanSet(
        np.array(["a", "b"]),
        np.array([0, 1]),
        np.array(["short", "long"]),
        np.zeros((2, 200, 200), np.uint8),
        np.full((2, 200, 200), UNKNOWN, np.uint8),
        np.concatenate([short_t, long_t]),
        undriven,
        np.array([0.5, 2.0]),
    )
    table = band_table({"m": np.concatenate([short_p, long_p])}, scans).set_index(["range_mode", "band"])
    assert table.loc[("short", "15-30 m"), "route_iou"] == 0.5
    assert table.loc[("short", "15-30 m"), "undriven_route_recall"] == 0.5  # the route found there is never-driven
    assert list(table.loc["long"].index) == ["0-50 m", "50-100 m", "100-200 m", "all"]  # 200 m across at 2 m a pixel
    assert table.loc[("long", "100-200 m"), "route_iou"] == 1.0
    short = table.loc[("short", "all")]
    assert short["route_pixels"] == int((short_t == ROUTE).sum())


def tiny_scans() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    images = normalise(rng.integers(0, 255, (4, 64, 64)).astype(np.uint8))
    labels = np.full((4, 64, 64), UNKNOWN, np.uint8)
    labels[:, 30:34, 8:56], labels[:, 10:14, 8:56] = ROUTE, NOT_ROUTE
    return images, labels


def test_the_weight_average_is_the_model_and_leaves_the_training_as_it_was() -> None:
    config = curriculum("tiny")
    images, labels = tiny_scans()
    options = {"preset": "tiny", "seed": 3}
    averaged = train_curriculum(config, ("stage1", "stage2"), images, labels, **options)
    plain_stage = {"stage1": replace(config.stage1, ema_share=0.0), "stage2": replace(config.stage2, ema_share=0.0)}
    plain = train_curriculum(replace(config, **plain_stage), ("stage1",), images, labels, **options)
    assert averaged.artifact["config"]["views"] == config.views
    weights, last = averaged.artifact["state_dict"], averaged.last_iterate["state_dict"]
    assert any(not torch.equal(weights[k], last[k]) for k in weights if weights[k].is_floating_point())
    # without the average the model is its last iterate, and the average never steers the training
    assert all(torch.equal(plain.artifact["state_dict"][k], plain.last_iterate["state_dict"][k]) for k in weights)
    only_stage1 = train_curriculum(config, ("stage1",), images, labels, **options)
    assert all(torch.equal(only_stage1.last_iterate["state_dict"][k], plain.last_iterate["state_dict"][k]) for k in weights)


def test_the_stage1_asset_saves_and_logs_the_weight_average(tmp_path: Path, monkeypatch) -> None:
    import mlflow
    from dagster import DagsterInstance, materialize

    from keepoff_dagster.definitions import build_definitions
    from keepoff_dagster.resources import Compute
    from keepoff_dagster.segmentation import curriculum as curriculum_module
    from keepoff_dagster.segmentation.unet import load_artifact

    lake = tmp_path / "lake"
    shards = lake / "assets" / "labelled_radar_shards"
    labelled_shards(shards / "seq-train", "seq-train", "train", scans=3)
    labelled_shards(shards / "seq-test", "seq-test", "test", scans=3)
    empty_tracking_store(lake)
    returned, real = [], curriculum_module.train_curriculum

    def spy(*args, **kwargs):
        returned.append(real(*args, **kwargs))
        return returned[-1]

    monkeypatch.setattr(curriculum_module, "train_curriculum", spy)
    defs = build_definitions(str(lake))
    resources = {**defs.resources, "compute": Compute(threads=1, training_preset="tiny")}
    with DagsterInstance.ephemeral() as instance:
        instance.add_dynamic_partitions("sequence", ["seq-test", "seq-train"])
        chosen = [a for a in defs.assets if a.key.to_user_string() == "stage1_route_model"]
        result = materialize([*defs.assets], selection=chosen, resources=resources, instance=instance)
    assert result.success and len(returned) == 1
    trained = returned[0]
    saved = load_artifact(lake / "assets" / "stage1_route_model.pt")["state_dict"]
    assert all(torch.equal(saved[k], trained.artifact["state_dict"][k]) for k in saved)
    assert any(not torch.equal(saved[k], trained.last_iterate["state_dict"][k]) for k in saved)
    run_id = result.asset_materializations_for_node("stage1_route_model")[0].metadata["mlflow_run_id"].value
    logged = mlflow.artifacts.download_artifacts(
        run_id=run_id, artifact_path="stage1_route_model.pt", tracking_uri=defs.resources["mlflow"].resolved_tracking_uri()
    )
    logged_weights = torch.load(logged, weights_only=True)["state_dict"]
    assert all(torch.equal(saved[k], logged_weights[k]) for k in saved)


def test_rotation_averaging_inverts_each_view() -> None:
    class Left(torch.nn.Module):  # a model that is not rotation-equivariant: route on the input's brighter half
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return 20 * (x - x.mean())

    image = np.zeros((1, 8, 8), np.float32)
    image[0, :, :4] = 1.0
    for views in (1, 2, 4, 8):  # each view undone: a pixel-wise model predicts the same from every view
        assert np.allclose(predict(Left(), image, views=views), predict(Left(), image, views=1), atol=1e-5)
    with pytest.raises(ValueError, match="views"):
        predict(UNet(curriculum("tiny").unet), image, views=3)


def test_configurations_are_checked_field_by_field() -> None:
    config = with_overrides(curriculum("tiny"), {"stage1.iterations": 7, "stage1.augment.scale_range": [1, 1], "views": 2})
    assert config.stage1.iterations == 7 and config.stage1.augment.scale_range == (1, 1) and config.views == 2
    with pytest.raises(ValueError, match="no field 'iteration'"):
        with_overrides(config, {"stage1.iteration": 7})


@pytest.fixture
def tiny_lake(tmp_path: Path) -> Path:
    shards = tmp_path / "lake" / "assets" / "labelled_radar_shards"
    labelled_shards(shards / "train-00-short", "train-00-short", "train", hand_labels=True, scans=3)
    labelled_shards(shards / "test-01-short", "test-01-short", "test", hand_labels=True, scans=2)
    return tmp_path / "lake"


def test_the_study_trains_each_method_with_each_seed_and_reports_mean_and_spread(tiny_lake: Path) -> None:
    config = with_overrides(curriculum("tiny"), {"stage1.iterations": 12, "stage2.iterations": 4})
    folders = sorted((tiny_lake / "assets" / "labelled_radar_shards").iterdir())
    park = load_park("tiny park", folders, config.train_width)
    assert len(park.train) == 3 and len(park.test) == 2 and park.test.images.shape[-1] == 128
    runs = run_study([park], config, [0, 1], preset="tiny", say=lambda line: None)
    trained = runs[runs["method"] != "threshold"]
    assert set(trained["method"]) == {"stage1", "stage2", "reference"} and set(trained["seed"]) == {0, 1}
    assert set(zip(trained["weights"], trained["views"], strict=True)) == {("average", 4), ("average", 1), ("last iterate", 1)}
    at_share = trained[trained["cut"] == share_cut_label(config)]  # the product's scoring again, at its stored cut
    assert set(zip(at_share["weights"], at_share["views"], strict=True)) == {("average", 4)} and len(at_share) > 0
    summary = summarise(runs)
    pooled = summary[(summary["band"] == "all") & (summary["method"] == "stage2")]
    assert (pooled["seeds"] == 2).all() and pooled["route_iou_std"].notna().all()
    pooled = pooled[pooled["cut"] == DECISION]  # the oracle's ranking is scored beside p >= 0.5 only
    ranking = pooled["best_threshold_route_iou_mean"]  # the oracle operating point: never below p >= 0.5's IoU
    assert ranking.between(0, 1).all() and (ranking >= pooled["route_iou_mean"] - 1e-9).all()
    assert summary[summary["band"] != "all"]["best_threshold_route_iou_mean"].isna().all()
    by_seed = trained[(trained["method"] == "stage2") & (trained["band"] == "all") & (trained["cut"] == DECISION)]
    by_seed = by_seed[by_seed["weights"] == "average"]
    assert np.isclose(pooled.iloc[0]["route_iou_mean"], by_seed[by_seed["views"] == 4]["route_iou"].mean())
    assert "+-" in markdown(summary) and "0-15 m" in markdown(summary)


def test_configurations_that_differ_after_stage1_share_its_training(tiny_lake: Path) -> None:
    config = with_overrides(curriculum("tiny"), {"stage1.iterations": 2, "stage2.iterations": 1})
    folders = sorted((tiny_lake / "assets" / "labelled_radar_shards").iterdir())
    park = load_park("tiny park", folders, config.train_width)
    shared: dict = {}
    options = {"methods": ("stage1", "stage2"), "preset": "tiny", "seed": 0, "device": "cpu", "stage1_runs": shared}
    cuts = train_methods(park, config, **options)
    rings = train_methods(park, with_overrides(config, {"pseudo.rings": 4}), **options)
    assert len(shared) == 1 and rings["stage1"] is cuts["stage1"]  # one stage 1 for both
    train_methods(park, with_overrides(config, {"stage1.learning_rate": 1e-3}), **options)
    assert len(shared) == 2  # another stage 1: trained afresh


def test_stage1_is_read_back_from_its_checkpoint_and_stage2_can_take_stage1s_prior(
    tiny_lake: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    config = with_overrides(curriculum("tiny"), {"stage1.iterations": 2, "stage2.iterations": 1})
    folders = sorted((tiny_lake / "assets" / "labelled_radar_shards").iterdir())
    park = load_park("tiny park", folders, config.train_width)
    options = {"preset": "tiny", "seed": 0, "device": "cpu", "checkpoints": tmp_path, "say": lambda line: None}
    first = train_methods(park, config, ("stage1",), **options)["stage1"]
    assert list(tmp_path.glob("*/0-stage1.pt"))
    with monkeypatch.context() as patched:  # read back: not one optimiser step

        def no_step(self) -> None:
            raise AssertionError("stage 1 trained again")

        patched.setattr(TrainingState, "step", no_step)
        after = with_overrides(config, {"pseudo.rings": 4, "stage2.iterations": 3})  # differs after stage 1 alone
        again = train_methods(park, after, ("stage1",), **options)["stage1"]
    for name, tensor in first.artifact["state_dict"].items():  # the finished checkpoint, not a second training
        assert torch.equal(tensor, again.artifact["state_dict"][name])
    assert again.history == first.history
    seen: list[float] = []
    real = study.train_curriculum

    def recording(config, stages, *args, **kwargs):
        if stages == ("stage2",):
            seen.append(config.stage2.route_prior)
        return real(config, stages, *args, **kwargs)

    monkeypatch.setattr(study, "train_curriculum", recording)
    train_methods(park, config, ("stage1", "stage2"), stage2_prior="stage1", **options)
    merged, probability = study.pseudo_labelled(first.artifact, park.train, config, 0, "cpu")
    assert seen == [pytest.approx(study.unlabelled_route_share(merged, probability))]
    assert 0 < seen[0] < 1 and seen[0] != config.stage2.route_prior
    with pytest.raises(ValueError, match="stage2_prior"):
        train_methods(park, config, ("stage2",), stage2_prior="hand", **options)


def test_unlabelled_route_share_is_the_mean_probability_where_the_labels_say_nothing() -> None:
    merged = np.array([[ROUTE, UNKNOWN], [UNKNOWN, NOT_ROUTE]], np.uint8)
    probability = np.array([[0.9, 0.2], [0.4, 0.0]], np.float32)
    assert study.unlabelled_route_share(merged, probability) == pytest.approx(0.3)
    assert study.unlabelled_route_share(np.zeros((2, 2), np.uint8), probability) == 0.0


def test_a_park_learns_also_from_other_parks_training_scans_and_is_scored_on_its_own_test_scans(tiny_lake: Path) -> None:
    folders = sorted((tiny_lake / "assets" / "labelled_radar_shards").iterdir())
    park, other = load_park("north", folders, 64), load_park("south", folders, 64)
    both = park.learning_also([other])
    assert park.learning_also([]) is park and both.test is park.test and "south" in both.name
    assert len(both.train) == len(park.train) + len(other.train)
    assert np.array_equal(both.train.images, np.concatenate([park.train.images, other.train.images]))
    ids = list(dict.fromkeys(both.train.sequence_ids))  # two parks' train-00 stay two sequences
    assert len(ids) == 2 * len(set(park.train.sequence_ids)) and ids[0].startswith("north/") and ids[-1].startswith("south/")
    assert both.train.hand_labels is not None and both.train.poses.shape == (len(both.train), 3)
    unlabelled = replace(other.train, hand_labels=None)
    assert ScanSet.joined([park.train, unlabelled], ["a", "b"]).hand_labels is None  # not every scan has them
    with pytest.raises(ValueError, match="widths"):
        ScanSet.joined([park.train, load_park("wide", folders, 32).train], ["a", "b"])


def test_a_drive_share_keeps_each_drives_first_scans_in_time_order() -> None:
    n = 10
    images = np.arange(n, dtype=np.uint8)[:, None, None] * np.ones((1, 4, 4), np.uint8)
    ids = np.array(["b"] * 6 + ["a"] * 4)
    times = np.array([5, 1, 4, 2, 6, 3, 9, 7, 8, 10])  # out of order within each drive
    scans = ScanSet(ids, times, np.array(["short"] * n), images, images, None, None)
    half = scans.leading(0.5)
    assert sorted(half.timestamps[half.sequence_ids == "b"]) == [1, 2, 3]  # a drive's first half, not its first rows
    assert sorted(half.timestamps[half.sequence_ids == "a"]) == [7, 8]
    kept = {int(t): int(i) for t, i in zip(half.timestamps, half.images[:, 0, 0], strict=True)}
    assert kept == {1: 1, 2: 3, 3: 5, 7: 7, 8: 8}  # each scan keeps its image
    assert len(scans.leading(0.01)) == 2 and scans.leading(1.0).timestamps.tolist() == times.tolist()  # one a drive at least
    with pytest.raises(ValueError, match="share"):
        scans.leading(0)


def test_the_study_command_writes_its_table_and_csv(monkeypatch, tiny_lake: Path, tmp_path: Path) -> None:
    import route_study  # the research script's own entry, in this process (the test is about what it writes)

    def study(*argv: str) -> int:
        monkeypatch.setattr(sys, "argv", ["route_study.py", *argv])
        return route_study.main()

    out = tmp_path / "results" / "study"
    command = ["--lake", str(tiny_lake), "--preset", "tiny", "--seeds", "0", "1", "--methods", "stage1", "--out", str(out)]
    command += ["--configuration", "short", "stage1.iterations=8", "--drive-share", "0.5", "--threads", "1"]
    assert study(*command) == 0
    summary = pd.read_csv(out.with_suffix(".csv"))
    assert set(summary["method"]) == {"stage1", "threshold"} and set(summary["configuration"]) == {"short"}
    text = out.with_suffix(".md").read_text()
    assert "stage1.iterations=8" in text and "--drive-share 0.5" in text and "route iou, mean +- std over seeds" in text
    pooled = tmp_path / "results" / "pooled"  # a study split over runs (parks, configurations), tabled as one
    runs = str(out.with_name(out.name + "_runs.csv"))
    assert study("--runs", runs, runs, "--out", str(pooled)) == 0
    again = pd.read_csv(pooled.with_suffix(".csv"))
    assert (again["seeds"] == 2 * summary.set_index(list(summary.columns[:8]))["seeds"].to_numpy()).all()
    assert load_scans([tiny_lake / "assets" / "labelled_radar_shards" / "test-01-short"], None).resolutions[0] == 0.2


def test_keepoff_evaluate_reports_the_bands(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    from keepoff_dagster.formats.masks import write_mask

    predicted, truth = ringed(200, 0.5)
    write_mask(tmp_path / "gt" / "1.png", truth[0])
    write_mask(tmp_path / "pred" / "1.png", predicted[0])
    done = keepoff(capsys, "evaluate", str(tmp_path / "pred"), str(tmp_path / "gt"), "--resolution", "0.5")
    assert done.returncode == 0, done.stderr
    bands = {row["band"]: row for row in json.loads(done.stdout)["bands"]}
    assert bands["0-15 m"]["route_iou"] == 1.0 and bands["15-30 m"]["route_iou"] == 0.5
    assert bands["15-30 m"]["recall"] == 0.5 and bands["30-50 m"]["recall"] is None


def test_the_lever_table_counts_a_run_two_studies_saved_once_and_tells_apart_runs_under_one_name(
    monkeypatch, tmp_path: Path
) -> None:
    def runs(iou: float) -> pd.DataFrame:
        row = {"configuration": "rings", "park": "demo seed 1, learnt with demo seed 2", "weights": "average", "views": 4}
        rows = [{**row, "method": "stage1", "cut": DECISION, "seed": seed, "route_iou": iou + seed / 10} for seed in (0, 1)]
        rows.append({**row, "method": "threshold", "weights": "", "views": 0, "cut": "", "seed": -1, "route_iou": 0.3})
        frame = pd.DataFrame(rows).assign(range_mode="short", band="all", precision=0.5, recall=0.5)
        return frame.assign(undriven_route_recall=0.1, best_threshold_route_iou=0.4)

    paths = [tmp_path / f"{name}_runs.csv" for name in ("first", "again", "other")]
    for path, iou in zip(paths, (0.2, 0.2, 0.6), strict=True):  # "again" saved first's runs; "other" has its own
        runs(iou).to_csv(path, index=False)
    out = tmp_path / "levers.md"
    import lever_bands  # the research script's own entry, in this process

    monkeypatch.setattr(sys, "argv", ["lever_bands.py", *map(str, paths), "--out", str(out)])
    assert lever_bands.main() == 0
    text = out.read_text()
    assert "### demo seed 1: route iou" in text  # under its own park, what else it learnt from beside the configuration
    assert "| rings (first), learnt with demo seed 2 | stage1 | average, 4 views | 2 | 0.250 +- 0.071 |" in text
    assert "| rings (other), learnt with demo seed 2 | stage1 | average, 4 views | 2 | 0.650 +- 0.071 |" in text
    assert text.count("| threshold |") == 1 and "(again)" not in text
