"""Each asset on its own, on small inputs: invoked directly with `build_asset_context`, or materialised alone with its
parents read from a prepared lake; a failure names its asset. The compute resource's device reaches every torch step."""

from __future__ import annotations

import inspect
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import OPEN_GATE, empty_tracking_store, labelled_shards, write_small_sequence
from dagster import AssetCheckResult, DagsterInstance, Output, build_asset_context, materialize
from upath import UPath

from keepoff_dagster import presets
from keepoff_dagster.assets import audio as audio_assets
from keepoff_dagster.assets.audio import (
    ClipSettings,
    ComparisonSettings,
    TraversalSettings,
    terrain_audio_clips,
    traversal_terrain,
)
from keepoff_dagster.assets.raw import recording_catalogue
from keepoff_dagster.assets.training import pseudo_labels
from keepoff_dagster.assets.trajectory import FusionSettings, fused_trajectory
from keepoff_dagster.audio import comparison
from keepoff_dagster.audio.config import CnnConfig, TrainConfig
from keepoff_dagster.audio.features import FeatureConfig
from keepoff_dagster.audio.model import TerrainCNN
from keepoff_dagster.audio.training import artifact as classifier_artifact
from keepoff_dagster.definitions import build_definitions
from keepoff_dagster.formats import write_wav
from keepoff_dagster.formats.shards import write_shards
from keepoff_dagster.resources import Compute, DataLake
from keepoff_dagster.segmentation import curriculum, pseudo
from keepoff_dagster.segmentation import evaluation as route_evaluation
from keepoff_dagster.segmentation.unet import UNet, to_artifact

FAKE_DEVICE = torch.device("cpu", 0)  # a device no asset picks by itself: where it shows up, it was passed through


class FakeDeviceCompute(Compute):
    """The compute resource configured for another device: torch_device() answers FAKE_DEVICE (computing on the CPU)."""

    def torch_device(self) -> torch.device:
        super().torch_device()
        return FAKE_DEVICE


@pytest.fixture
def devices_seen(monkeypatch) -> list:
    """Every device handed to the domain's torch entry points while the test runs (spied, then called through)."""
    seen: list = []
    entries = [
        (comparison, "compare"),
        (comparison, "run_trainings"),
        (comparison, "evaluate_on"),
        (comparison, "traversal_test"),
        (pseudo, "pseudo_label_scans"),
        (curriculum, "train_curriculum"),
        (route_evaluation, "route_masks"),
    ]
    for module, name in entries:
        real = getattr(module, name)
        signature = inspect.signature(real)

        def spy(*args, _real=real, _signature=signature, _name=name, **kwargs):
            bound = _signature.bind(*args, **kwargs)
            seen.append((_name, bound.arguments.get("device", "default")))
            return _real(*args, **kwargs)

        monkeypatch.setattr(module, name, spy)
    return seen


def results(generated) -> tuple[Output, list[AssetCheckResult]]:
    """An asset's output and check results, from what a direct invocation returned or yielded."""
    items = [generated] if isinstance(generated, Output) else list(generated)
    return next(i for i in items if isinstance(i, Output)), [i for i in items if isinstance(i, AssetCheckResult)]


@pytest.fixture
def raw_lake(tmp_path: Path) -> Path:
    """A lake whose raw area has a training and a test sequence and 20 s of noise a terrain session."""
    raw = tmp_path / "lake" / "raw"
    write_small_sequence(raw / "train" / "seq-train", "seq-train")
    write_small_sequence(raw / "test" / "seq-test", "seq-test", num_scans=2)
    rng = np.random.default_rng(0)
    for level, terrain in enumerate(("grass", "gravel", "asphalt")):
        noise = rng.normal(0, 0.05 * (level + 1), (20 * 44_100, 2)).astype(np.float32)
        write_wav(raw / "terrain_audio" / terrain / f"{terrain}-00.wav", noise, 44_100)
    return tmp_path / "lake"


@pytest.fixture
def catalogue(raw_lake: Path) -> pd.DataFrame:
    with DagsterInstance.ephemeral() as instance:
        output, checks = results(recording_catalogue(build_asset_context(instance=instance), lake=DataLake(root=str(raw_lake))))
        assert sorted(instance.get_dynamic_partitions("sequence")) == ["seq-test", "seq-train"]
    assert [c.passed for c in checks] == [True]
    return output.value


@pytest.fixture
def clips(catalogue: pd.DataFrame) -> pd.DataFrame:
    output = terrain_audio_clips(
        build_asset_context(), config=ClipSettings(block_s=1.0), compute=Compute(), recording_catalogue=catalogue
    )
    return output.value


def test_the_catalogue_lists_sessions_and_sequences(catalogue: pd.DataFrame) -> None:
    assert sorted(catalogue["recording_id"]) == ["asphalt-00", "grass-00", "gravel-00", "seq-test", "seq-train"]


def test_terrain_audio_clips_cut_every_catalogued_session(clips: pd.DataFrame) -> None:
    assert set(clips["terrain"]) == {"grass", "gravel", "asphalt"} and len(clips) == 3 * 40 * 2  # 0.5 s clips, 2 channels
    assert set(clips["split"]) == {"train", "validation", "test"}


@pytest.mark.parametrize(
    ("name", "bands"), [("spectrograms", 221), ("mel_spectrograms", 64), ("gammatonegrams", 64)], ids=lambda v: str(v)
)
def test_a_feature_asset_makes_one_feature_array_a_clip(clips: pd.DataFrame, name: str, bands: int) -> None:
    output = getattr(audio_assets, name)(build_asset_context(), terrain_audio_clips=clips)
    frame = output.value
    assert len(frame) == len(clips) and (frame["bands"] == output.metadata["bands"].value).all()
    assert output.metadata["bands"].value == bands and output.metadata["examples"].value.startswith("![")


@pytest.mark.parametrize("partition", ["seq-train", "seq-test"])
def test_fused_trajectory_of_a_sequence(catalogue: pd.DataFrame, partition: str) -> None:
    output, checks = results(
        fused_trajectory(build_asset_context(partition_key=partition), config=FusionSettings(), recording_catalogue=catalogue)
    )
    assert {"x", "y", "yaw"} <= set(output.value.columns) and output.metadata["poses"].value == len(output.value)
    assert [c.check_name for c in checks] == ["fused_ate_beats_gps"]


def test_the_feature_comparison_trains_on_the_configured_device(clips: pd.DataFrame, catalogue, tmp_path, devices_seen) -> None:
    folders = {}
    for name in ("spectrograms", "mel_spectrograms", "gammatonegrams"):
        folders[name] = UPath(tmp_path / name)  # as the dataset IO manager hands folders on
        write_shards(getattr(audio_assets, name)(build_asset_context(), terrain_audio_clips=clips).value, folders[name])
    # where each training runs, not what it learns: one epoch, no augmentation (NumPy on the host before any device)
    config = ComparisonSettings(
        epochs=1, seeds=[0], clip_lengths=[0.5, 1.0], block_s=1.0, batch_size=16, augment_probability=0.0, workers=1
    )
    output = audio_assets.audio_feature_comparison(
        build_asset_context(),
        config=config,
        compute=FakeDeviceCompute(threads=1),
        recording_catalogue=catalogue,
        terrain_audio_clips=clips,
        **folders,
    )
    assert set(output.value["study"]) == {"feature", "clip_length"}
    assert {name for name, _ in devices_seen} >= {"compare", "run_trainings", "evaluate_on"}
    assert all(device == FAKE_DEVICE for _, device in devices_seen), devices_seen


def test_traversal_terrain_classifies_on_the_configured_device(catalogue: pd.DataFrame, devices_seen) -> None:
    model = TerrainCNN(CnnConfig()).eval()
    artifact = classifier_artifact(model, "gammatone", 0.5, FeatureConfig(), TrainConfig())
    output = traversal_terrain(
        build_asset_context(partition_key="seq-train"),
        config=TraversalSettings(),
        compute=FakeDeviceCompute(threads=1),
        recording_catalogue=catalogue,
        audio_terrain_classifier=artifact,
        mel_terrain_classifier=classifier_artifact(model, "mel", 0.5, FeatureConfig(), TrainConfig()),
    )
    # 1 s with a GPS fix at 0.5 s: the clips cut about the fix, one whole clip a channel (0.25 to 0.75 s)
    assert len(output.value) == 2 and set(output.value["sequence_id"]) == {"seq-train"}
    assert (output.value["t_start_us"] % 1_000_000 == 250_000).all()
    assert devices_seen == [("traversal_test", FAKE_DEVICE)]


def test_traversal_terrain_refuses_classifiers_that_hear_clips_of_different_lengths(catalogue: pd.DataFrame) -> None:
    model = TerrainCNN(CnnConfig()).eval()
    with pytest.raises(ValueError, match=r"clips of different lengths \(\[0\.5, 1\.0\] s\)"):
        traversal_terrain(
            build_asset_context(partition_key="seq-train"),
            config=TraversalSettings(),
            compute=FakeDeviceCompute(threads=1),
            recording_catalogue=catalogue,
            audio_terrain_classifier=classifier_artifact(model, "gammatone", 0.5, FeatureConfig(), TrainConfig()),
            mel_terrain_classifier=classifier_artifact(model, "mel", 1.0, FeatureConfig(), TrainConfig()),
        )


def tiny_unet() -> dict:
    torch.manual_seed(0)
    config = presets.curriculum("tiny")
    return to_artifact(UNet(config.unet), {"train_width": config.train_width, "preset": "tiny", "ranks": 1})


@pytest.mark.parametrize(("partition", "labelled"), [("seq-train", True), ("seq-test", False)])
def test_pseudo_labels_of_training_sequences_only(catalogue, tmp_path: Path, devices_seen, partition, labelled) -> None:
    shards = labelled_shards(tmp_path / partition, partition, "train" if labelled else "test", scans=3)
    output = pseudo_labels(
        build_asset_context(partition_key=partition),
        compute=FakeDeviceCompute(threads=1, training_preset="tiny"),
        recording_catalogue=catalogue,
        labelled_radar_shards=UPath(shards),
        stage1_route_model=tiny_unet(),
    )
    if labelled:
        assert len(output.value) == 3 and output.value["pseudo_label_png"].map(len).gt(0).all()
        assert devices_seen == [("pseudo_label_scans", FAKE_DEVICE)]
    else:
        assert output.value is None and "not a training sequence" in output.metadata["skipped"].value
        assert devices_seen == []


@pytest.fixture
def shard_lake(tmp_path: Path) -> tuple[Path, DagsterInstance]:
    """A lake holding a training and a test sequence's labelled shards, as the dataset IO manager keeps them."""
    lake = tmp_path / "lake"
    shards = lake / "assets" / "labelled_radar_shards"
    labelled_shards(shards / "seq-train", "seq-train", "train", hand_labels=True, scans=3)
    labelled_shards(shards / "seq-test", "seq-test", "test", hand_labels=True, scans=3)
    empty_tracking_store(lake)
    instance = DagsterInstance.ephemeral()
    instance.add_dynamic_partitions("sequence", ["seq-test", "seq-train"])
    yield lake, instance
    instance.dispose()


def materialise_alone(lake: Path, instance: DagsterInstance, names: list[str], run_config: dict | None = None):
    """Materialise the named assets only, reading every parent from the lake through its IO manager."""
    defs = build_definitions(str(lake))
    resources = {**defs.resources, "compute": FakeDeviceCompute(threads=1, training_preset="tiny")}
    chosen = [a for a in defs.assets if a.key.to_user_string() in names]
    return materialize([*defs.assets], selection=chosen, resources=resources, instance=instance, run_config=run_config or {})


def test_stage1_reads_the_training_split_and_trains_on_the_configured_device(shard_lake, devices_seen) -> None:
    lake, instance = shard_lake
    result = materialise_alone(lake, instance, ["stage1_route_model"])
    assert result.success
    metadata = result.asset_materializations_for_node("stage1_route_model")[0].metadata
    assert metadata["scans"].value == 3  # seq-train's scans, not seq-test's
    assert devices_seen == [("train_curriculum", FAKE_DEVICE)]
    assert not (lake / "checkpoints" / "stage1_route_model").exists()  # trained: nothing left to resume


def test_the_evaluation_scores_the_test_split_on_the_configured_device(shard_lake, devices_seen) -> None:
    lake, instance = shard_lake
    models = ["stage1_route_model", "stage2_route_model", "no_curriculum_baseline", "full_supervision_reference"]
    for name in models:
        torch.save(tiny_unet(), lake / "assets" / f"{name}.pt")
    gate = {"ops": {"route_segmentation_evaluation": {"config": OPEN_GATE}}}  # untrained models: the gate open
    result = materialise_alone(lake, instance, ["route_segmentation_evaluation"], gate)
    metadata = result.asset_materializations_for_node("route_segmentation_evaluation")[0].metadata
    assert metadata["test_scans"].value == 3  # seq-test's scans
    assert devices_seen == [("route_masks", FAKE_DEVICE)] * len(models)
