"""The whole graph in Dagster, in process on the tiny preset: audio, trajectory, radar, training, evaluation, registry."""

import json
import shutil
import subprocess
from pathlib import Path

import cv2
import mlflow
import numpy as np
import pyarrow.dataset as ds
import pytest
import torch
from conftest import OPEN_GATE, RUN_CONFIG, RecordedRun, TinyGraph, keepoff
from dagster import (
    AssetCheckSeverity,
    AssetKey,
    DagsterInstance,
    build_sensor_context,
    evaluate_automation_conditions,
    materialize,
)

from keepoff_dagster.assets import automation
from keepoff_dagster.assets import evaluation as evaluation_assets
from keepoff_dagster.assets.evaluation import GATE_CHECK, MODEL_NAME, RESEARCH_CHECK
from keepoff_dagster.definitions import build_definitions
from keepoff_dagster.demo import BESIDE_THE_PATH, StepClock, materialise_graph
from keepoff_dagster.formats.masks import read_mask
from keepoff_dagster.formats.ros_map import read_ros_map
from keepoff_dagster.records import latest_materialisation
from keepoff_dagster.report import Where, read_report, summary_lines
from keepoff_dagster.resources import Compute, DataLake
from keepoff_dagster.resources.mlflow import download_champion
from keepoff_dagster.resources.tables import table_frame
from keepoff_dagster.segmentation.goals import ChampionRule
from keepoff_dagster.staleness import Lineage, latest_check_failed, phases, stale_assets, to_run, up_to_date


@pytest.fixture(scope="module")
def graph_run(tiny_graph: TinyGraph):
    """The session's tiny graph (phase by phase as `make demo` runs it, into a temporary lake and MLflow store): its lake,
    its runs read back from its instance, the instance and the definitions. This module is the graph's one writer."""
    defs, instance = tiny_graph.definitions(), tiny_graph.instance()
    runs = [(partition, RecordedRun(defs, instance, run_id, partition)) for partition, run_id in tiny_graph.report["run_ids"]]
    before = mlflow.get_tracking_uri()  # the tests load `models:/` URIs as a user would: with the lake's store set
    mlflow.set_tracking_uri(defs.resources["mlflow"].resolved_tracking_uri())
    yield tiny_graph.lake, runs, instance, defs
    mlflow.set_tracking_uri(before)
    instance.dispose()


def run_of(runs, node: str, key: str | None = None):
    """The run that materialised `node` (for `key`, when per sequence)."""
    for partition, run in runs:
        if partition == key and run.asset_materializations_for_node(node):
            return run
    raise AssertionError(f"{node} [{key}] was not materialised")


@pytest.fixture(scope="module")
def audio_run(graph_run):
    lake, runs, instance, defs = graph_run
    result = run_of(runs, "audio_terrain_classifier")
    yield lake, result, run_of(runs, "traversal_terrain", "test-01-short"), instance.get_dynamic_partitions("sequence"), defs


@pytest.fixture(scope="module")
def radar_run(graph_run):
    lake, runs, _, _ = graph_run
    yield lake, run_of(runs, "labelled_radar_shards", "train-00-short")


def test_every_materialisation_carries_its_runs_data_version(graph_run) -> None:
    """The rule `versioned_asset` applies once: each asset's latest materialisation, every partition, is versioned by the
    run and partition that made it, so the UI's stale markers follow a change of a run's config as `make demo` does."""
    _, _, instance, defs = graph_run
    partitions = instance.get_dynamic_partitions("sequence")
    for assets_def in defs.assets:
        for key in assets_def.keys:
            for partition in partitions if assets_def.partitions_def is not None else [None]:
                record = latest_materialisation(instance, key, partition)
                if record is None:  # held back behind a failed check, as the graph's other tests say
                    continue
                tags = record.asset_materialization.tags
                assert tags["dagster/data_version"] == f"{record.run_id}:{partition or ''}", (key, partition)


def test_the_audio_graph_materialises_with_passing_checks(audio_run) -> None:
    lake, result, _, keys, _ = audio_run
    assert result.success
    assert sorted(keys) == ["test-01-short", "train-00-short"]
    checks = {(e.asset_key.to_user_string(), e.check_name): e.passed for e in result.get_asset_check_evaluations()}
    assert checks == {
        ("recording_catalogue", "every_recording_is_readable"): True,
        ("recording_catalogue", "terrain_sessions_are_stereo_44k"): True,
        ("terrain_audio_clips", "clip_classes_are_balanced"): True,
        ("audio_terrain_classifier", "classifier_accuracy_above_bound"): True,
        ("mel_terrain_classifier", "classifier_accuracy_above_bound"): True,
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
    metadata = result.asset_materializations_for_node("audio_feature_comparison")[0].metadata
    ranking = table_frame(metadata["feature_ranking"])
    assert sorted(ranking["feature"]) == ["gammatone", "mel", "stft"] and ranking["accuracy_mean"].is_monotonic_decreasing
    assert ranking.set_index("feature")["paper"].to_dict() == {"stft": 0.985, "mel": 0.988, "gammatone": 0.994}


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
    assert float(run.data.params["augment_probability"]) > 0  # trained on augmented clips
    assert result.output_for_node("mel_terrain_classifier")["config"]["feature"] == "mel"  # the second CNN
    assert (lake / "assets" / "mel_terrain_classifier.pt").is_file()
    assert len(client.get_metric_history(run_id, "val_accuracy")) >= 1  # per-epoch metrics
    assert {a.path for a in client.list_artifacts(run_id)} >= {"confusion_matrix.png", "audio_terrain_classifier.pt"}
    assert run.data.tags["dagster.asset_key"] == "audio_terrain_classifier"


def test_traversal_terrain_is_per_sequence_with_accuracy_and_calibration(audio_run) -> None:
    lake, _, traversal, _, _ = audio_run
    assert traversal.success
    predictions = traversal.output_for_node("traversal_terrain")
    assert set(predictions["channel"]) == {0, 1} and (predictions["sequence_id"] == "test-01-short").all()
    assert (predictions["t_end_us"] - predictions["t_start_us"] == 500_000).all()  # 2 Hz clips
    metadata = traversal.asset_materializations_for_node("traversal_terrain")[0].metadata
    assert 0.0 <= metadata["traversal_accuracy"].value <= 1.0 and metadata["ground_truth_points"].value > 0
    assert 0.0 <= metadata["traversal_ece"].value <= 1.0  # how far the labels' confidence can be trusted
    reliability = metadata["reliability"].records
    assert sum(r.data["clips"] for r in reliability) == metadata["ground_truth_points"].value
    assert "data:image/png;base64," in metadata["reliability_diagram"].value
    assert (lake / "assets" / "traversal_terrain" / "test-01-short.parquet").is_file()


def classify_audio(capfd: pytest.CaptureFixture[str], wav: Path, out: Path, model: Path) -> subprocess.CompletedProcess:
    return keepoff(capfd, "classify-audio", str(wav), "--out", str(out), "--model", str(model))


def test_classify_audio_cli_writes_the_documented_csv(audio_run, tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    lake, *_ = audio_run
    wav = next((lake / "raw" / "test" / "test-01-short" / "audio").glob("*.wav"))
    out = tmp_path / "terrain.csv"
    model = lake / "assets" / "audio_terrain_classifier.pt"
    done = classify_audio(capfd, wav, out, model)
    assert done.returncode == 0, done.stderr
    header = out.read_text().splitlines()[0]
    assert header == "t_start_us,t_end_us,channel,terrain,p_grass,p_gravel,p_asphalt"
    assert out.read_text().splitlines()[1].startswith(wav.stem)
    missing = classify_audio(capfd, wav, out, tmp_path / "none.pt")
    assert missing.returncode != 0 and "none.pt" in missing.stderr
    bad = tmp_path / "bad.wav"
    bad.write_text("not audio")
    wrong = classify_audio(capfd, bad, out, model)
    assert wrong.returncode == 1 and "bad.wav" in wrong.stderr and len(wrong.stderr.strip().splitlines()) == 1


def test_fused_trajectory_and_terrain_track(radar_run) -> None:
    _, result = radar_run
    assert result.success
    checks = {e.check_name: e for e in result.get_asset_check_evaluations()}
    assert checks["fused_ate_beats_gps"].passed
    metadata = result.asset_materializations_for_node("fused_trajectory")[0].metadata
    assert metadata["ate_smoothed_m"].value < metadata["ate_gps_m"].value  # VO from the fused start is no bar (a 24 s drive)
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
    # measured on the demo preset (docs/trajectories_and_labels.md); here only that it is reported.
    assert all(0.0 <= metadata[k].value <= 1.0 or np.isnan(metadata[k].value) for k in ("route_precision", "non_route_precision"))
    assert "motion-compensated" in set(table_frame(metadata["label_quality"].value)["image"])
    assert metadata["motion_compensation"].value.startswith("![")
    assert metadata["dagster/row_count"].value == metadata["scans"].value  # the Columns view and row count of the shards
    assert "scan_png" in {c.name for c in metadata["dagster/column_schema"].value.columns}


def test_the_curriculum_trains_pseudo_labels_and_models(graph_run) -> None:
    lake, runs, _, _ = graph_run
    for node in ("stage1_route_model", "stage2_route_model", "no_curriculum_baseline", "full_supervision_reference"):
        artifact = torch.load(lake / "assets" / f"{node}.pt", weights_only=True)
        assert set(artifact) == {"state_dict", "config"} and artifact["config"]["train_width"] == 64
        assert (
            artifact["config"]["logged_model"]
            == run_of(runs, node).asset_materializations_for_node(node)[0].metadata["mlflow_model"].value
        )
        metadata = run_of(runs, node).asset_materializations_for_node(node)[0].metadata
        assert metadata["training"].value.startswith("![") and metadata["mlflow_run"].value.startswith("http")
        logged = mlflow.pyfunc.load_model(metadata["mlflow_model"].value)  # an MLflow model with its signature
        assert tuple(logged.metadata.signature.inputs.to_dict()[0]["tensor-spec"]["shape"]) == (-1, 1, 64, 64)
        client = mlflow.MlflowClient(tracking_uri=mlflow.get_tracking_uri())
        assert "training.png" in {a.path for a in client.list_artifacts(metadata["mlflow_run_id"].value)}
        assert logged.predict(np.zeros((2, 1, 64, 64), np.float32)).shape == (2, 64, 64)
    pseudo = run_of(runs, "pseudo_labels", "train-00-short").asset_materializations_for_node("pseudo_labels")[0].metadata
    assert "pseudo (where the audio said nothing)" in set(table_frame(pseudo["label_sources"].value)["labels"])
    assert pseudo["audio_labelled_pixels"].value > 0 and pseudo["pseudo_labelled_scans"].value.startswith("![")
    skipped = run_of(runs, "pseudo_labels", "test-01-short").asset_materializations_for_node("pseudo_labels")[0].metadata
    assert "not a training sequence" in skipped["skipped"].value
    table = ds.dataset(lake / "assets" / "pseudo_labels" / "train-00-short", format="parquet").to_table().to_pandas()
    assert set(np.unique(cv2.imdecode(np.frombuffer(table["pseudo_label_png"][0], np.uint8), 0))) <= {0, 1, 255}


def test_evaluation_table_figure_and_the_registered_champion(graph_run) -> None:
    _, runs, _, defs = graph_run
    run = run_of(runs, "route_segmentation_evaluation")
    metadata = run.asset_materializations_for_node("route_segmentation_evaluation")[0].metadata
    table = table_frame(metadata["evaluation"].value)  # Dagster's own table, rendered inline, to 3 places
    methods = ("stage 1 (whole scans)", "stage 2", "no curriculum", "full supervision", "best single threshold", "all route")
    for method in methods:
        assert table["method"].str.startswith(method).any()
    assert 0.398 in set(table["route_iou"]) and all(round(v, 3) == v for v in table["route_iou"].dropna())
    goals = " ".join(table_frame(metadata["goals"].value)["goal"])
    for goal in ("route IoU, short range", "over the best single threshold", "share of full supervision"):
        assert goal in goals
    assert metadata["figure"].value.startswith("![") and metadata["test_scans"].value > 0
    assert {e.check_name: e.passed for e in run.get_asset_check_evaluations()} == {GATE_CHECK: True, RESEARCH_CHECK: True}
    client = mlflow.MlflowClient(defs.resources["mlflow"].resolved_tracking_uri())
    evaluation_run = client.get_run(metadata["mlflow_run"].value.rsplit("/", 1)[-1])
    for prefix in ("stage1", "stage2", "no_curriculum", "full_supervision", "threshold", "all_route"):  # side by side
        assert f"{prefix}_route_iou" in evaluation_run.data.metrics
    assert evaluation_run.data.tags["registration"] == "allowed: the gate passed"
    for prefix in ("share_threshold", "audio_threshold"):  # the label-free thresholds, scored like every method
        assert f"{prefix}_route_iou" in evaluation_run.data.metrics and f"{prefix}_short" in metadata
        assert table["method"].str.startswith(f"label-free threshold: {'the stored' if 'share' in prefix else 'the audio'}").any()
    bars = table_frame(metadata["gate"].value)  # stage 2 against each label-free threshold and the no-curriculum baseline
    assert len(bars) == 3 and bars["gated"].all() and np.allclose(bars["bound"], bars["baseline"] - 1.0, atol=2e-3)
    assert run_of(runs, "registered_route_model").success
    champion = client.get_model_version_by_alias(MODEL_NAME, "champion")
    stage2 = run_of(runs, "stage2_route_model").asset_materializations_for_node("stage2_route_model")[0].metadata
    assert champion.source == stage2["mlflow_model"].value  # registered from the model stage 2's training logged
    assert mlflow.pyfunc.load_model(f"models:/{MODEL_NAME}@champion").metadata.signature is not None


def test_the_champion_is_fetched_from_the_store_named_whatever_the_processs_mlflow_uri(graph_run, tmp_path: Path) -> None:
    """A fresh `keepoff segment` never sets MLflow's global tracking URI: the champion comes from the lake's store all
    the same (MLflow's own `models:/` resolver asks the global one, which would make ./mlflow.db and find nothing)."""
    _, _, _, defs = graph_run
    before = mlflow.get_tracking_uri()
    mlflow.set_tracking_uri(f"sqlite:///{tmp_path / 'another.db'}")
    try:
        found = download_champion(defs.resources["mlflow"].resolved_tracking_uri())
    finally:
        mlflow.set_tracking_uri(before)
    assert found is not None and found[0].is_file() and torch.load(found[0], weights_only=True)["config"]["train_width"] == 64


def test_each_drive_has_a_route_map_in_the_map_server_layout_and_the_cli_draws_the_same(
    graph_run, tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    lake, runs, _, defs = graph_run
    metadata = run_of(runs, "route_map", "test-01-short").asset_materializations_for_node("route_map")[0].metadata
    assert metadata["route_map"].value.startswith("![") and metadata["observed_share"].value > 0
    assert 0 <= metadata["fused_route_iou"].value <= 1 and 0 <= metadata["single_scan_route_iou"].value <= 1
    folder = lake / "assets" / "route_map" / "test-01-short"
    loaded = read_ros_map(folder / "route_map.yaml")
    assert set(np.unique(loaded.cells)) == {-1, 0, 100}  # unknown, route (free), not route (occupied)
    client = mlflow.MlflowClient(defs.resources["mlflow"].resolved_tracking_uri())
    run_id = metadata["mlflow_run"].value.rsplit("/", 1)[-1]
    assert client.get_run(run_id).data.metrics["map_fused_route_iou"] == metadata["fused_route_iou"].value
    assert client.get_run(run_id).data.tags["dagster.partition"] == "test-01-short"
    assert {"route_map.png", "route_map.yaml"} <= {a.path for a in client.list_artifacts(run_id)}
    sequence = lake / "raw" / "test" / "test-01-short"
    done = keepoff(capfd, "route-map", str(sequence), "--out", str(tmp_path / "map"), "--cart-width", "256", lake=lake)
    assert done.returncode == 0, done.stderr
    assert f"model {MODEL_NAME}@champion" in done.stderr and "route IoU fused" in done.stdout
    for name in ("observations.npy", "route_probability.npy"):  # the same fusion, model and geometry as the asset
        assert np.array_equal(np.load(tmp_path / "map" / name), np.load(folder / name), equal_nan=True)
    assert json.loads((tmp_path / "map" / "evaluation.json").read_text())["fused_route_iou"] == pytest.approx(
        metadata["fused_route_iou"].value, abs=5e-4
    )


def test_route_maps_wait_on_a_registered_model(graph_run) -> None:
    _, _, _, defs = graph_run
    mapping = next(p.members for p in phases(defs) if any(a.key.to_user_string() == "route_map" for a in p.members))
    fresh = DagsterInstance.ephemeral()  # nothing ever registered (as when the evaluation's check failed)
    plan = to_run(defs, fresh, mapping, "test-01-short")
    to_run_, blocked = plan.to_run, plan.blocked
    assert to_run_ == [] and [a.key.to_user_string() for a in blocked] == ["route_map"]
    fresh.dispose()


def test_a_second_pass_recomputes_nothing_and_a_code_change_only_what_depends_on_it(graph_run) -> None:
    _, _, instance, defs = graph_run
    seen: list = []
    assert materialise_graph(defs, instance, RUN_CONFIG, say=lambda _: None, after_phase=seen.append) == []
    assert [p.number for p in seen] == [p.number for p in phases(defs)]  # each phase handed on once it is up to date
    training = {a.key.to_user_string(): a for a in defs.assets}
    run = materialize(
        [*defs.assets, *defs.asset_checks],
        selection=[training["stage2_route_model"]],
        resources=defs.resources,
        instance=instance,
    )  # stage 2 retrained: what reads it is stale, nothing else
    assert run.success
    assert not up_to_date(defs, instance, training["route_segmentation_evaluation"].key, None)
    assert up_to_date(defs, instance, training["stage1_route_model"].key, None)
    assert up_to_date(defs, instance, training["labelled_radar_shards"].key, "train-00-short")
    assert [a.key.to_user_string() for a in stale_assets(defs, instance, RUN_CONFIG)] == [
        "route_segmentation_evaluation",
        "registered_route_model",
    ]


def test_the_demo_runs_are_named_by_phase_and_its_progress_moves_step_by_step(graph_run, tiny_graph: TinyGraph) -> None:
    _, runs, instance, defs = graph_run
    progress = tiny_graph.report["progress"]  # the first pass's progress lines
    assert {run.dagster_run.job_name for _, run in runs} == {
        "phase_1_raw_audio",
        "phase_2_trajectory_audio_radar_per_sequence",
        "phase_3_training",
        "phase_4_training_per_sequence",
        "phase_5_training_evaluation",
        "phase_6_mapping_per_sequence",
    }
    training = [line for line in progress if line.split(": ")[1] == "training"]  # the phase of three trainings
    steps = [line for line in training if " done in " in line]
    assert [line.rsplit(": ", 1)[1].split(" done in ")[0] for line in steps] == [
        "full_supervision_reference",
        "no_curriculum_baseline",
        "stage1_route_model",
    ]
    counts = [int(line.split("] ")[1].split("/")[0]) for line in steps]
    assert counts == sorted(counts) and len(set(counts)) == 3  # the line moves within the phase
    assert progress[-1].endswith(": done") and "steps to go, never timed" in steps[0]  # a first pass: untimed, not guessed
    per_sequence = [line for line in progress if "radar, per sequence [" in line and " done in " in line]
    assert len(per_sequence) == 8 and "left" in per_sequence[4]  # the first sequence's four steps time the second's
    clock = StepClock(instance, Lineage(defs, RUN_CONFIG))  # the estimate: each planned step as long as it last took
    run = run_of(runs, "stage1_route_model")
    (took,) = [
        e.event_specific_data.duration_ms / 1000 for e in run.get_step_success_events() if e.step_key == "stage1_route_model"
    ]
    clock.planned = [(AssetKey("stage1_route_model"), None)]
    assert clock.left() == (pytest.approx(took), 0)
    assert clock.line().endswith(" left") and "never timed" not in clock.line()
    clock.planned.append((AssetKey("an_asset_never_materialised"), None))  # the estimate says which part it covers
    assert clock.left() == (pytest.approx(took), 1) and "left for 1 of the 2 steps to go (1 never timed)" in clock.line()
    clock.replan([])  # a later plan needs neither (held back by a failed check): counted as such, not dropped from the total
    assert clock.not_run == 2 and "] 2/2 steps (2 forecast not needed), " in clock.line()


def test_after_a_partial_change_one_pass_leaves_nothing_stale(graph_run) -> None:
    """A checked parent re-run to gate its child (fused_trajectory for the shards) has its other readers re-run with it
    (terrain_labelled_trajectory), so the pass after a change is the only one that recomputes."""
    _, _, instance, defs = graph_run
    by_name = {a.key.to_user_string(): a for a in defs.assets}
    run = materialize(
        [*defs.assets, *defs.asset_checks],
        selection=[by_name["terrain_labelled_trajectory"]],
        partition_key="train-00-short",
        resources=defs.resources,
        instance=instance,
    )
    assert run.success
    assert materialise_graph(defs, instance, RUN_CONFIG, say=lambda _: None)
    assert stale_assets(defs, instance, RUN_CONFIG) == []
    assert materialise_graph(defs, instance, RUN_CONFIG, say=lambda _: None) == []


def test_a_pass_of_the_assets_beside_the_path_runs_them_alone_in_their_phases_job(graph_run) -> None:
    """What `make demo`'s process beside the path does: every other asset left; recomputed here (skip_up_to_date off)
    since nothing reads it, so no other asset goes stale."""
    _, _, instance, defs = graph_run
    leave = tuple(k.to_user_string() for k in Lineage(defs).order if k.to_user_string() not in BESIDE_THE_PATH)
    runs = materialise_graph(defs, instance, RUN_CONFIG, say=lambda _: None, skip_up_to_date=False, leave=leave)
    ((partition, run),) = runs
    assert partition is None and run.success and run.dagster_run.job_name == phases(defs)[0].job_name
    assert {e.asset_key.to_user_string() for e in run.get_asset_materialization_events()} == set(BESIDE_THE_PATH)
    assert stale_assets(defs, instance, RUN_CONFIG) == []


def test_a_pass_with_the_assets_beside_the_path_up_to_date_starts_no_process_for_them(graph_run, monkeypatch) -> None:
    """A `make demo` with nothing changed: the comparison is up to date, so no process is started beside the path; with
    its run config changed it is stale, and started."""
    from keepoff_dagster import demo

    _, _, instance, defs = graph_run
    started = []
    monkeypatch.setattr(demo.subprocess, "Popen", lambda command, env: started.append(command))
    holding = next(p for p in phases(defs) if any(k.to_user_string() in BESIDE_THE_PATH for a in p.members for k in a.keys))
    lines: list[str] = []
    demo.BesideThePath(defs, lines.append, instance, RUN_CONFIG).after_phase(holding)
    assert started == [] and lines == [f"demo: beside the path: {', '.join(BESIDE_THE_PATH)} up to date"]
    comparison = RUN_CONFIG["ops"]["audio_feature_comparison"]["config"]
    changed = {"ops": {**RUN_CONFIG["ops"], "audio_feature_comparison": {"config": {**comparison, "epochs": 2}}}}
    demo.BesideThePath(defs, lines.append, instance, changed).after_phase(holding)
    assert len(started) == 1


def test_a_config_change_recomputes_that_asset_and_its_descendants_only(graph_run) -> None:
    """One value of one asset's run config changed; then the deployment's compute seed (in every code version)."""
    lake, _, instance, defs = graph_run
    ops = RUN_CONFIG["ops"]
    evaluation = {**ops["route_segmentation_evaluation"]["config"], "champion_margin": 0.5}
    changed = {"ops": {**ops, "route_segmentation_evaluation": {"config": evaluation}}}
    assert materialise_graph(defs, instance, RUN_CONFIG, say=lambda _: None) == []
    runs = materialise_graph(defs, instance, changed, say=lambda _: None)
    done = sorted((key or "", e.asset_key.to_user_string()) for key, run in runs for e in run.get_asset_materialization_events())
    assert done == [
        ("", "registered_route_model"),
        ("", "route_segmentation_evaluation"),
        ("test-01-short", "route_map"),
        ("train-00-short", "route_map"),
    ]
    assert materialise_graph(defs, instance, changed, say=lambda _: None) == []
    assert [a.key.to_user_string() for a in stale_assets(defs, instance, RUN_CONFIG)][:1] == ["route_segmentation_evaluation"]
    reseeded = build_definitions(str(lake), compute=Compute(threads=1, training_preset="tiny", seed=1))
    stale = {a.key.to_user_string() for a in stale_assets(reseeded, instance, changed)}
    assert {"terrain_audio_clips", "audio_terrain_classifier", "stage1_route_model", "pseudo_labels"} <= stale  # read the seed
    assert "traversal_terrain" not in stale  # its inputs are stale, it is not yet: the pass recomputes it after them
    assert not stale & {"simulated_recordings", "recording_catalogue", "fused_trajectory"}  # neither, so kept
    more_threads = build_definitions(str(lake), compute=Compute(threads=2, training_preset="tiny"))  # how, not what
    assert stale_assets(more_threads, instance, changed) == []
    # launched alone with its config back (as from the launchpad): a new data version, so the UI marks the
    # registration, which read the other one, stale (a data version of code and inputs alone would not change)
    evaluation, registration = AssetKey("route_segmentation_evaluation"), AssetKey("registered_route_model")
    back = {"ops": {"route_segmentation_evaluation": ops["route_segmentation_evaluation"]}}
    assert materialise_one(graph_run, "route_segmentation_evaluation", back).success
    version = instance.get_latest_materialization_event(evaluation).asset_materialization.tags["dagster/data_version"]
    read = instance.get_latest_materialization_event(registration).asset_materialization.tags
    assert read["dagster/input_data_version/route_segmentation_evaluation"] != version


def test_the_sensor_adds_new_sequences_as_partitions_and_requests_their_runs(graph_run) -> None:
    lake, *_ = graph_run
    fresh = DagsterInstance.ephemeral()
    context = build_sensor_context(instance=fresh, resources={"lake": DataLake(root=str(lake))})
    result = automation.new_sequence_sensor(context)
    added = result.dynamic_partitions_requests[0].partition_keys
    assert sorted(added) == ["test-01-short", "train-00-short"]
    requests = {(r.job_name, r.partition_key) for r in result.run_requests}
    assert requests == {("catalogue_job", None), ("sequence_job", "test-01-short"), ("sequence_job", "train-00-short")}
    fresh.add_dynamic_partitions("sequence", added)
    assert automation.new_sequence_sensor(
        build_sensor_context(instance=fresh, resources={"lake": DataLake(root=str(lake))})
    ).skip_reason
    assert automation.weekly_retraining.cron_schedule == "0 3 * * 1"


def test_a_model_below_a_label_free_threshold_is_not_registered(graph_run) -> None:
    _, _, instance, defs = graph_run
    client = mlflow.MlflowClient(defs.resources["mlflow"].resolved_tracking_uri())
    before = client.get_model_version_by_alias(MODEL_NAME, "champion").version
    strict = {"ops": {"route_segmentation_evaluation": {"config": {**OPEN_GATE, "gate_margin": 1.0}}}}  # no IoU beats by 1
    run = materialize(
        [*defs.assets, *defs.asset_checks],
        selection=[evaluation_assets.route_segmentation_evaluation, evaluation_assets.registered_route_model],
        resources=defs.resources,
        instance=instance,
        run_config=strict,
        raise_on_error=False,
    )
    assert not run.success
    assert {e.check_name: e.passed for e in run.get_asset_check_evaluations()} == {GATE_CHECK: False, RESEARCH_CHECK: True}
    assert not run.asset_materializations_for_node("registered_route_model")
    (failure,) = run.get_step_failure_events()  # the failure says which check, with each bar missed and by how much
    message = failure.step_failure_data.user_failure_data.description
    assert GATE_CHECK in message and "short range, over label-free threshold: the stored route share" in message
    assert "over label-free threshold: the audio labels' balanced accuracy" in message and "(by -" in message
    assert "over no curriculum" in message
    (latest,) = client.search_runs(
        [client.get_experiment_by_name("keepoff").experiment_id],
        "tags.`dagster.asset_key` = 'route_segmentation_evaluation'",
        order_by=["attributes.start_time DESC"],
        max_results=1,
    )
    assert latest.data.tags["registration"] == f"blocked by {GATE_CHECK}"  # why the registry stays as it was
    assert client.get_model_version_by_alias(MODEL_NAME, "champion").version == before
    with_strict = {"ops": {**RUN_CONFIG["ops"], **strict["ops"]}}
    assert stale_assets(defs, instance, with_strict) == []  # blocked, not stale: a pass will not register past the check


def test_the_research_goals_are_reported_and_do_not_block_the_registration(graph_run) -> None:
    research = {"ops": {"route_segmentation_evaluation": {"config": {**OPEN_GATE, "short_iou_bound": 1.01}}}}
    run = materialise_one(graph_run, "route_segmentation_evaluation", research)
    assert run.success  # a failed research goal warns: the asset and the gate stand
    checks = {e.check_name: e for e in run.get_asset_check_evaluations()}
    assert checks[GATE_CHECK].passed and not checks[RESEARCH_CHECK].passed
    assert checks[RESEARCH_CHECK].severity == AssetCheckSeverity.WARN
    assert "route IoU, short range: " in checks[RESEARCH_CHECK].description and "< 1.010" in checks[RESEARCH_CHECK].description
    _, _, instance, defs = graph_run  # nor does the demo's pass hold the registration back for it
    assert not latest_check_failed(Lineage(defs, RUN_CONFIG), instance, AssetKey("route_segmentation_evaluation"))
    assert materialise_one(graph_run, "registered_route_model").success  # the gate passed in that evaluation


def test_segment_cli_on_real_oxford_scans_and_on_a_simulated_sequence(
    graph_run, real_sample: Path, tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    lake, *_ = graph_run

    def segment(*args: str, lake: Path | None = None) -> subprocess.CompletedProcess:
        """`keepoff segment ARGS`, over the data lake `lake` when given (where its default model is found)."""
        return keepoff(capfd, "segment", *args, lake=lake)

    model = str(lake / "assets" / "stage2_route_model.pt")
    # 512 px at 0.5 m: the corners (181 m away) lie beyond the real scans' 163 m, the centre well within.
    done = segment(
        str(real_sample / "radar"),
        "--out",
        str(tmp_path / "real"),
        "--model",
        model,
        "--range-resolution",
        "0.0432",
        "--cart-resolution",
        "0.5",
    )
    assert done.returncode == 0, done.stderr
    stamps = sorted(p.stem for p in (real_sample / "radar").glob("*.png"))
    assert sorted(p.name for p in (tmp_path / "real").iterdir() if p.name != ".keepoff-output.json") == sorted(
        [f"{s}.png" for s in stamps] + [f"{s}_overlay.png" for s in stamps]
    )
    mask = read_mask(tmp_path / "real" / f"{stamps[0]}.png", size=512)
    assert mask[0, 0] == 255 and mask[256, 256] != 255 and set(np.unique(mask)) <= {0, 1, 255}
    no_resolution = segment(str(real_sample / "radar"), "--out", str(tmp_path / "x"), "--model", model)
    assert no_resolution.returncode == 2 and "--range-resolution" in no_resolution.stderr
    sequence = lake / "raw" / "test" / "test-01-short"
    simulated = segment(str(sequence), "--out", str(tmp_path / "sim"), "--cart-width", "256", lake=lake)
    assert simulated.returncode == 0, simulated.stderr  # range resolution from sequence.json
    assert f"model {MODEL_NAME}@champion" in simulated.stderr  # the registered model by default
    evaluated = keepoff(capfd, "evaluate", str(tmp_path / "sim"), str(sequence / "ground_truth" / "masks"))
    assert evaluated.returncode == 0, evaluated.stderr
    assert 0.0 <= json.loads(evaluated.stdout)["pixel_accuracy"] <= 1.0


def test_the_champion_rule_decides_by_a_margin_over_the_champion() -> None:
    rule = ChampionRule(margin=0.02)
    assert rule.decide(0.30, None)[0] == "champion"  # nothing registered yet
    assert rule.decide(0.32, 0.30)[0] == "champion"
    decision, why = rule.decide(0.31, 0.30)
    assert decision == "challenger" and "0.310 < champion's 0.300 + margin 0.020" in why
    assert rule.decide(float("nan"), 0.30)[0] == "challenger"


def materialise_one(graph_run, name: str, run_config: dict | None = None, raise_on_error: bool = True):
    """One unpartitioned asset of the tiny graph, materialised on its instance with `run_config`."""
    _, _, instance, defs = graph_run
    asset = next(a for a in defs.assets if a.key.to_user_string() == name)
    return materialize(
        [*defs.assets, *defs.asset_checks],
        selection=[asset],
        resources=defs.resources,
        instance=instance,
        run_config=run_config,
        raise_on_error=raise_on_error,
    )


def test_a_worse_retrained_model_is_the_challenger_and_registration_takes_the_model_evaluated(graph_run) -> None:
    """Stage 2 retrained, evaluated beside the champion, then retrained again: registration registers the evaluated
    model (by its logged model and weights hash), not the newest, and as @challenger, leaving @champion in place."""
    client = mlflow.MlflowClient(graph_run[3].resources["mlflow"].resolved_tracking_uri())
    champion = client.get_model_version_by_alias(MODEL_NAME, "champion")

    def stage2(iterations: int) -> dict:
        config = {"ops": {"stage2_route_model": {"config": {"iterations": iterations}}}}
        run = materialise_one(graph_run, "stage2_route_model", config)
        return run.asset_materializations_for_node("stage2_route_model")[0].metadata

    evaluated = stage2(1)
    strict = {"ops": {"route_segmentation_evaluation": {"config": {**OPEN_GATE, "champion_margin": 1.0}}}}  # none beats by 1
    run = materialise_one(graph_run, "route_segmentation_evaluation", strict)
    scored = run.asset_materializations_for_node("route_segmentation_evaluation")[0].metadata
    assert scored["scored_model"].value == evaluated["mlflow_model"].value
    assert scored["scored_weights_sha256"].value == evaluated["weights_sha256"].value
    assert scored["champion_version"].value == str(champion.version) and scored["decision"].value == "challenger"
    newer = stage2(2)  # a stage-2 run after the evaluation (a retry, a backfill): unevaluated
    assert newer["weights_sha256"].value != evaluated["weights_sha256"].value
    assert materialise_one(graph_run, "registered_route_model").success
    challenger = client.get_model_version_by_alias(MODEL_NAME, "challenger")
    assert challenger.source == evaluated["mlflow_model"].value != newer["mlflow_model"].value
    assert challenger.tags["scored_weights_sha256"] == evaluated["weights_sha256"].value
    assert "< champion's" in challenger.description and "margin 1.000" in challenger.description
    assert client.get_model_version_by_alias(MODEL_NAME, "champion").version == champion.version
    _, _, instance, defs = graph_run  # the drives are mapped with the champion still, not the challenger
    route_map = next(a for a in defs.assets if a.key.to_user_string() == "route_map")
    mapped = materialize(
        [*defs.assets, *defs.asset_checks],
        selection=[route_map],
        partition_key="test-01-short",
        resources=defs.resources,
        instance=instance,
    )
    assert mapped.asset_materializations_for_node("route_map")[0].metadata["model"].value == (
        f"{MODEL_NAME} version {champion.version}"
    )


def test_registration_refuses_an_evaluation_whose_check_did_not_pass(graph_run) -> None:
    strict = {"ops": {"route_segmentation_evaluation": {"config": {**OPEN_GATE, "gate_margin": 1.0}}}}
    assert not materialise_one(graph_run, "route_segmentation_evaluation", strict, raise_on_error=False).success
    run = materialise_one(graph_run, "registered_route_model", raise_on_error=False)
    (failure,) = run.get_step_failure_events()
    assert f"failed {GATE_CHECK}: not registered" in failure.step_failure_data.user_failure_data.description


def test_scheduled_retraining_from_new_sequence_folders_to_the_champion_rule(graph_run) -> None:
    """New sequence folders under raw/ -> the sensor adds partitions and runs the sequence job -> the retraining job
    and the eager stages (automation conditions, evaluated tick by tick) -> the evaluation and the champion rule."""
    lake, _, instance, defs = graph_run
    everything = [*defs.assets, *defs.asset_checks]
    ops = RUN_CONFIG["ops"]

    def execute(job: str, key: str | None = None):
        job_def = defs.resolve_job_def(job)
        config = {"ops": {k: v for k, v in ops.items() if k in job_def.graph.node_dict}}
        run = job_def.execute_in_process(run_config=config, instance=instance, partition_key=key)
        assert run.success
        return sorted(e.asset_key.to_user_string() for e in run.get_asset_materialization_events())

    def tick(cursor):
        """One evaluation of the automation conditions (as the daemon's tick), its requests materialised: per sequence
        first, then the rest in one run; (cursor, what was materialised)."""
        result = evaluate_automation_conditions(defs=defs, instance=instance, cursor=cursor)
        requested = {a.key: result.get_requested_partitions(a.key) for a in defs.assets if result.get_num_requested(a.key)}
        done = set()
        for key in sorted({p for parts in requested.values() for p in parts if p is not None}):
            chosen = [a for a in defs.assets if key in requested.get(a.key, ())]
            run = materialize(everything, selection=chosen, partition_key=key, resources=defs.resources, instance=instance)
            done |= {(e.asset_key.to_user_string(), key) for e in run.get_asset_materialization_events()}
        chosen = [a for a in defs.assets if None in requested.get(a.key, ())]
        if chosen:
            nodes = {a.node_def.name for a in chosen}
            config = {"ops": {k: v for k, v in ops.items() if k in nodes}}
            run = materialize(everything, selection=chosen, resources=defs.resources, instance=instance, run_config=config)
            assert run.success
            done |= {(e.asset_key.to_user_string(), None) for e in run.get_asset_materialization_events()}
        return result.cursor, done

    def settle(cursor):
        """Ticks until one requests nothing: (cursor, everything they materialised)."""
        everything_done = set()
        for _ in range(6):
            cursor, done = tick(cursor)
            if not done:
                return cursor, everything_done
            everything_done |= done
        raise AssertionError(f"the automation conditions did not settle: {everything_done}")

    eager = {("pseudo_labels", key) for key in ("test-01-short", "train-00-short", "train-02-short")} | {
        ("stage2_route_model", None),
        ("route_segmentation_evaluation", None),
        ("registered_route_model", None),
    }
    cursor, before = settle(None)  # the daemon's first ticks, before the new folder
    assert before <= eager
    new = lake / "raw" / "train" / "train-02-short"  # a drive copied in as a new sequence (its own id)
    shutil.copytree(lake / "raw" / "train" / "train-00-short", new)
    config = json.loads((new / "sequence.json").read_text())
    (new / "sequence.json").write_text(json.dumps({**config, "sequence_id": "train-02-short"}))

    sensed = automation.new_sequence_sensor(build_sensor_context(instance=instance, resources={"lake": DataLake(root=str(lake))}))
    (added,) = sensed.dynamic_partitions_requests
    assert list(added.partition_keys) == ["train-02-short"]
    assert {(r.job_name, r.partition_key) for r in sensed.run_requests} == {
        ("catalogue_job", None),
        ("sequence_job", "train-02-short"),
    }
    instance.add_dynamic_partitions("sequence", list(added.partition_keys))
    assert execute("catalogue_job") == ["recording_catalogue"]
    assert execute("sequence_job", "train-02-short") == [
        "fused_trajectory",
        "labelled_radar_shards",
        "terrain_labelled_trajectory",
        "traversal_terrain",
    ]

    cursor, after_new = settle(cursor)  # the new sequence's shards and catalogue: pseudo-labels, stage 2, evaluation
    assert after_new == eager
    assert execute("retraining_job") == ["full_supervision_reference", "no_curriculum_baseline", "stage1_route_model"]
    cursor, after_retraining = settle(cursor)  # the eager stages follow the retrained stage 1
    assert after_retraining == eager
    scored = instance.get_latest_materialization_event(AssetKey("route_segmentation_evaluation")).asset_materialization
    registered = instance.get_latest_materialization_event(AssetKey("registered_route_model")).asset_materialization
    decision = scored.metadata["decision"].value
    assert decision in ("champion", "challenger") and registered.metadata["alias"].value == decision
    client = mlflow.MlflowClient(defs.resources["mlflow"].resolved_tracking_uri())
    holder = client.get_model_version_by_alias(MODEL_NAME, decision)
    assert str(holder.version) == registered.metadata["version"].value
    assert holder.tags["scored_weights_sha256"] == scored.metadata["scored_weights_sha256"].value
    figures = {k: scored.metadata[k].value for k in ("scored_route_iou_short", "champion_route_iou_short", "champion_margin")}
    beats = figures["scored_route_iou_short"] >= figures["champion_route_iou_short"] + figures["champion_margin"]
    assert decision == ("champion" if beats else "challenger"), figures


def test_the_demos_summary_ranks_the_features_beside_the_papers_figures_and_gives_the_clip_lengths(graph_run) -> None:
    lake, _, instance, _ = graph_run
    where = Where(str(lake), "home", "3000", 1, "http://localhost:5000", "demo.log")
    lines = summary_lines(read_report(instance), where)
    (features,) = [line for line in lines if line.startswith("audio features:")]
    assert "mean +- sd over 1 seed (the paper's): " in features
    assert all(f"{name} " in features for name in ("stft", "mel", "gammatone")) and "(0.994)" in features
    (lengths,) = [line for line in lines if line.startswith("  clip lengths:")]
    assert " 0.5 s 0." in lengths and " 1 s 0." in lengths and "+- 0.0000" in lengths  # one seed: no spread
