"""The audio, trajectory and radar stages in Dagster, in process on the tiny preset (MLflow, checks, shards)."""

import subprocess
import sys
from pathlib import Path

import cv2
import mlflow
import numpy as np
import pyarrow.dataset as ds
import pytest
from dagster import DagsterInstance, materialize

from keepoff_dagster.assets import audio as audio_assets
from keepoff_dagster.assets import radar as radar_assets
from keepoff_dagster.assets import raw as raw_assets
from keepoff_dagster.assets import trajectory as trajectory_assets
from keepoff_dagster.definitions import build_definitions

TRAIN = {"epochs": 20, "patience": 6, "width": 8, "batch_size": 16}  # tiny data: small batches so BatchNorm statistics settle


@pytest.fixture(scope="module")
def audio_run(tmp_path_factory: pytest.TempPathFactory):
    lake = tmp_path_factory.mktemp("audio") / "lake"
    defs = build_definitions(str(lake))
    run_config = {
        "ops": {
            "simulated_recordings": {"config": {"preset": "tiny", "seed": 2, "workers": 1}},
            "terrain_audio_clips": {"config": {"block_s": 1.0}},
            "audio_terrain_classifier": {"config": {**TRAIN, "accuracy_bound": 0.5}},
            "audio_feature_comparison": {
                "config": {**TRAIN, "epochs": 2, "seeds": [0], "clip_lengths": [0.5, 1.0], "block_s": 1.0}
            },
        }
    }
    instance = DagsterInstance.ephemeral()
    unpartitioned = [
        raw_assets.simulated_recordings,
        raw_assets.recording_catalogue,
        *[a for a in audio_assets.AUDIO_ASSETS if a is not audio_assets.traversal_terrain],
    ]
    result = materialize(
        [*unpartitioned, *audio_assets.AUDIO_CHECKS], resources=defs.resources, instance=instance, run_config=run_config
    )
    keys = instance.get_dynamic_partitions("sequence")
    traversal = materialize(
        [audio_assets.traversal_terrain, raw_assets.recording_catalogue, audio_assets.audio_terrain_classifier],
        selection=[audio_assets.traversal_terrain],
        partition_key="test-01-short",
        resources=defs.resources,
        instance=instance,
    )
    yield lake, result, traversal, keys, defs
    instance.dispose()


def test_the_audio_graph_materialises_with_passing_checks(audio_run) -> None:
    lake, result, _, keys, _ = audio_run
    assert result.success
    assert sorted(keys) == ["test-01-short", "train-00-short"]
    checks = {e.check_name: e.passed for e in result.get_asset_check_evaluations()}
    assert checks == {
        "terrain_sessions_are_stereo_44k": True,
        "clip_classes_are_balanced": True,
        "classifier_accuracy_above_bound": True,
    }
    for name in ("spectrograms", "mel_spectrograms", "gammatonegrams"):
        shards = sorted((lake / "assets" / name).glob("part-*.parquet"))
        metadata = result.asset_materializations_for_node(name)[0].metadata
        assert shards and metadata["examples"].value.startswith("![")
    assert result.asset_materializations_for_node("spectrograms")[0].metadata["bands"].value == 221
    comparison = result.output_for_node("audio_feature_comparison")
    assert set(comparison["feature"]) == {"stft", "mel", "gammatone"} and set(comparison["clip_s"]) == {0.5, 1.0}
    table = result.asset_materializations_for_node("audio_feature_comparison")[0].metadata["feature_table"].value
    assert "0.994" in table  # the paper's figure beside ours


def test_the_classifier_is_a_state_dict_with_its_mlflow_run(audio_run) -> None:
    lake, result, _, _, defs = audio_run
    artifact = result.output_for_node("audio_terrain_classifier")
    assert set(artifact) == {"state_dict", "config"} and artifact["config"]["feature"] == "gammatone"
    assert (lake / "assets" / "audio_terrain_classifier.pt").is_file()
    metadata = result.asset_materializations_for_node("audio_terrain_classifier")[0].metadata
    run_id = metadata["mlflow_run"].value.rsplit("/", 1)[-1]
    client = mlflow.MlflowClient(defs.resources["mlflow"].resolved_tracking_uri())
    run = client.get_run(run_id)
    assert run.data.params["feature"] == "gammatone" and "test_accuracy" in run.data.metrics
    assert len(client.get_metric_history(run_id, "val_accuracy")) >= 1  # per-epoch metrics
    assert {a.path for a in client.list_artifacts(run_id)} >= {"confusion_matrix.png", "audio_terrain_classifier.pt"}
    assert run.data.tags["dagster.asset_key"] == "audio_terrain_classifier"


def test_traversal_terrain_is_per_sequence_with_accuracy(audio_run) -> None:
    lake, _, traversal, _, _ = audio_run
    assert traversal.success
    predictions = traversal.output_for_node("traversal_terrain")
    assert set(predictions["channel"]) == {0, 1} and (predictions["sequence_id"] == "test-01-short").all()
    assert (predictions["t_end_us"] - predictions["t_start_us"] == 500_000).all()  # 2 Hz clips
    metadata = traversal.asset_materializations_for_node("traversal_terrain")[0].metadata
    assert 0.0 <= metadata["traversal_accuracy"].value <= 1.0 and metadata["ground_truth_points"].value > 0
    assert (lake / "assets" / "traversal_terrain" / "test-01-short.parquet").is_file()


def classify_audio(wav: Path, out: Path, model: Path) -> subprocess.CompletedProcess:
    keepoff = Path(sys.executable).parent / "keepoff"
    command = [str(keepoff), "classify-audio", str(wav), "--out", str(out), "--model", str(model)]
    return subprocess.run(command, capture_output=True, text=True)


def test_classify_audio_cli_writes_the_documented_csv(audio_run, tmp_path: Path) -> None:
    lake, *_ = audio_run
    wav = next((lake / "raw" / "test" / "test-01-short" / "audio").glob("*.wav"))
    out = tmp_path / "terrain.csv"
    model = lake / "assets" / "audio_terrain_classifier.pt"
    done = classify_audio(wav, out, model)
    assert done.returncode == 0, done.stderr
    header = out.read_text().splitlines()[0]
    assert header == "t_start_us,t_end_us,channel,terrain,p_grass,p_gravel,p_asphalt"
    assert out.read_text().splitlines()[1].startswith(wav.stem)
    missing = classify_audio(wav, out, tmp_path / "none.pt")
    assert missing.returncode != 0 and "none.pt" in missing.stderr
    bad = tmp_path / "bad.wav"
    bad.write_text("not audio")
    wrong = classify_audio(bad, out, model)
    assert wrong.returncode == 1 and "bad.wav" in wrong.stderr and len(wrong.stderr.strip().splitlines()) == 1


@pytest.fixture(scope="module")
def radar_run(audio_run):
    """Trajectory and radar stages of one sequence, downstream of the audio fixture's lake and instance."""
    lake, _, _, _, defs = audio_run
    instance = DagsterInstance.ephemeral()
    instance.add_dynamic_partitions("sequence", ["train-00-short"])
    stages = [
        audio_assets.traversal_terrain,
        trajectory_assets.fused_trajectory,
        trajectory_assets.terrain_labelled_trajectory,
        radar_assets.labelled_radar_shards,
    ]
    result = materialize(
        [raw_assets.recording_catalogue, audio_assets.audio_terrain_classifier, *stages],
        selection=stages,
        partition_key="train-00-short",
        resources=defs.resources,
        instance=instance,
        run_config={
            "ops": {
                "labelled_radar_shards": {"config": {"cart_width": 256}},
                "fused_trajectory": {"config": {"ate_ratio_bound": 1.0}},  # a 24 s drive: too short to average GPS bias
            }
        },
    )
    yield lake, result
    instance.dispose()


def test_fused_trajectory_and_terrain_track(radar_run) -> None:
    _, result = radar_run
    assert result.success
    checks = {e.check_name: e for e in result.get_asset_check_evaluations()}
    assert checks["fused_ate_beats_single_sources"].passed
    metadata = result.asset_materializations_for_node("fused_trajectory")[0].metadata
    assert metadata["ate_smoothed_m"].value < min(metadata["ate_gps_m"].value, metadata["ate_vo_from_fused_start_m"].value)
    assert metadata["trajectory"].value.startswith("![")
    track = result.output_for_node("terrain_labelled_trajectory")
    assert {"x_start", "x", "x_end", "confidence", "p_gravel", "microphone"} <= set(track.columns)
    assert set(track["microphone"]) == {"front_left", "front_right"}


def test_labelled_radar_shards_read_with_pyarrow_alone(radar_run) -> None:
    lake, result = radar_run
    checks = {e.check_name: e.passed for e in result.get_asset_check_evaluations()}
    assert checks["labelled_scan_coverage"] and checks["shard_schema"]
    table = ds.dataset(lake / "assets" / "labelled_radar_shards" / "train-00-short", format="parquet").to_table()
    metadata = result.asset_materializations_for_node("labelled_radar_shards")[0].metadata
    assert table.num_rows == metadata["scans"].value > 0
    row = table.slice(0, 1).to_pylist()[0]
    scan = cv2.imdecode(np.frombuffer(row["scan_png"], np.uint8), cv2.IMREAD_UNCHANGED)
    labels = cv2.imdecode(np.frombuffer(row["label_png"], np.uint8), cv2.IMREAD_UNCHANGED)
    assert scan.shape == labels.shape == (256, 256) and scan.dtype == np.uint8
    assert set(np.unique(labels)) <= {0, 1, 255} and row["hand_label_png"] is not None and row["undriven_png"] is not None
    # The tiny preset's classifier (8 s of audio a terrain) hears one class on the drive: label precision is
    # measured on the demo preset (README); here only that it is reported.
    assert all(0.0 <= metadata[k].value <= 1.0 or np.isnan(metadata[k].value) for k in ("route_precision", "non_route_precision"))
    assert "motion-compensated" in metadata["label_quality"].value and metadata["motion_compensation"].value.startswith("![")
