"""What `make demo` measured, read from the instance's latest materialisations into typed results, and its summary.

Each result names the metadata it is read from in one place (`read_report`), so the summary is
built from fields, not looked up by string; a pass that recomputed nothing prints the same one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import pandas as pd
from dagster import AssetKey, DagsterInstance

from keepoff_dagster.assets.evaluation import GATE_CHECK, RESEARCH_CHECK, bar_lines, missed_bars
from keepoff_dagster.assets.partitions import sequence_partitions
from keepoff_dagster.records import latest_materialisation
from keepoff_dagster.resources.tables import table_frame

NAN = float("nan")


def latest_metadata(instance: DagsterInstance, key: str, partition: str | None = None) -> dict[str, Any]:
    """The latest materialisation's metadata of an asset (of one partition), as plain values; {} if none."""
    record = latest_materialisation(instance, AssetKey(key), partition)
    return {k: v.value for k, v in record.asset_materialization.metadata.items()} if record else {}


@dataclass(frozen=True)
class Traversal:
    """traversal_terrain: the audio classifier on a drive, where the drive has ground truth."""

    accuracy: float
    points: int
    ece: float


@dataclass(frozen=True)
class Trajectory:
    """fused_trajectory: absolute trajectory errors, where the drive has true poses."""

    gps_m: float
    vo_from_true_start_m: float
    fused_m: float
    over_best_single: float


@dataclass(frozen=True)
class Shards:
    """labelled_radar_shards: how many scans, and how good their weak labels are."""

    scans: int
    files: int
    route_precision: float
    non_route_precision: float
    route_coverage: float


@dataclass(frozen=True)
class SequenceResult:
    sequence_id: str
    traversal: Traversal | None
    trajectory: Trajectory | None
    shards: Shards | None


@dataclass(frozen=True)
class Segmentation:
    """route_segmentation_evaluation: every method's scores and the registered model's goals."""

    test_scans: int
    table: pd.DataFrame
    goals: pd.DataFrame | None
    mlflow_run: str
    bands: pd.DataFrame | None = None  # a row a method, range mode and band of distance from the radar
    gate: pd.DataFrame | None = None  # the registry's bars: a row a baseline and range mode


def band_pivot(bands: pd.DataFrame, column: str) -> pd.DataFrame:
    """One figure of the band table (route_iou, precision, recall) as a row a method and a column a range band."""
    table = bands.assign(where=bands["range_mode"] + " " + bands["band"])
    order = list(dict.fromkeys(table["where"]))
    return table.pivot(index="method", columns="where", values=column).reindex(
        index=list(dict.fromkeys(table["method"])), columns=order
    )


@dataclass(frozen=True)
class RouteMap:
    sequence_id: str
    fused_iou: float
    single_scan_iou: float
    path: str


@dataclass(frozen=True)
class Classifier:
    """One terrain CNN: its feature, held-out test accuracy and MLflow run."""

    asset: str
    feature: Any
    accuracy: float
    run: Any


CLASSIFIERS = ("audio_terrain_classifier", "mel_terrain_classifier")


@dataclass(frozen=True)
class DemoReport:
    """Everything the demo's summary says, as read from the instance."""

    simulated: dict[str, Any] | None  # preset, seed, scans: None when raw/ holds real recordings
    terrain_sessions: Any
    sequence_count: Any
    classifiers: list[Classifier]  # the CNNs the drives' labels average
    feature_ranking: pd.DataFrame | None  # feature, accuracy_mean, accuracy_std, seeds, paper: best first
    clip_lengths: pd.DataFrame | None  # the gammatonegram's clip_s, accuracy_mean, accuracy_std, seeds
    sequences: list[SequenceResult]
    segmentation: Segmentation | None
    registered: tuple[str, str] | None  # (uri, version)
    route_maps: list[RouteMap] = field(default_factory=list)  # those scored against ground truth
    route_maps_made: bool = False


def read_report(instance: DagsterInstance) -> DemoReport:
    """The demo's results from the latest materialisations: the one place their metadata keys are named."""
    keys = instance.get_dynamic_partitions(sequence_partitions.name)
    sequences = []
    for key in keys:
        audio = latest_metadata(instance, "traversal_terrain", key)
        fused = latest_metadata(instance, "fused_trajectory", key)
        shards = latest_metadata(instance, "labelled_radar_shards", key)
        sequences.append(
            SequenceResult(
                key,
                Traversal(audio["traversal_accuracy"], audio["ground_truth_points"], audio.get("traversal_ece", NAN))
                if "traversal_accuracy" in audio
                else None,
                Trajectory(
                    fused["ate_gps_m"],
                    fused["ate_vo_from_true_start_m"],
                    fused["ate_smoothed_m"],
                    fused["smoothed_over_best_single"],
                )
                if "ate_smoothed_m" in fused
                else None,
                Shards(
                    shards["scans"],
                    shards["shard_files"],
                    shards.get("route_precision", NAN),
                    shards.get("non_route_precision", NAN),
                    shards.get("route_coverage", NAN),
                )
                if shards
                else None,
            )
        )
    simulated = latest_metadata(instance, "simulated_recordings")
    catalogue = latest_metadata(instance, "recording_catalogue")
    classifiers = [(name, latest_metadata(instance, name)) for name in CLASSIFIERS]
    comparison = latest_metadata(instance, "audio_feature_comparison")
    evaluation = latest_metadata(instance, "route_segmentation_evaluation")
    registered = latest_metadata(instance, "registered_route_model")
    maps = [(key, latest_metadata(instance, "route_map", key)) for key in keys]
    return DemoReport(
        simulated={k: simulated[k] for k in ("preset", "seed", "scans")} if simulated.get("simulated") else None,
        terrain_sessions=catalogue.get("terrain_sessions"),
        sequence_count=catalogue.get("sequences"),
        classifiers=[
            Classifier(name, found.get("feature"), found.get("test_accuracy", NAN), found.get("mlflow_run"))
            for name, found in classifiers
            if found
        ],
        feature_ranking=table_frame(comparison["feature_ranking"]) if "feature_ranking" in comparison else None,
        clip_lengths=table_frame(comparison["clip_length_table"]) if "clip_length_table" in comparison else None,
        sequences=sequences,
        segmentation=Segmentation(
            evaluation["test_scans"],
            table_frame(evaluation["evaluation"]),
            table_frame(evaluation["goals"]) if "goals" in evaluation else None,
            evaluation["mlflow_run"],
            table_frame(evaluation["evaluation_by_range"]) if "evaluation_by_range" in evaluation else None,
            table_frame(evaluation["gate"]) if "gate" in evaluation else None,
        )
        if evaluation
        else None,
        registered=(registered["uri"], registered["version"]) if registered else None,
        route_maps=[
            RouteMap(key, found["fused_route_iou"], found["single_scan_route_iou"], found["map"])
            for key, found in maps
            if "fused_route_iou" in found
        ],
        route_maps_made=any(found for _, found in maps),
    )


@dataclass(frozen=True)
class Where:
    """Where a reader looks next: the lake, the instance, the UI and MLflow, the logs."""

    lake_root: str
    dagster_home: str
    ui_port: str
    assets: int
    mlflow_ui: str
    log: str


def summary_lines(report: DemoReport, where: Where) -> list[str]:
    """The demo's summary, a line each."""
    lines = [f"data lake:        {where.lake_root}"]
    if report.simulated:
        sim = report.simulated
        lines.append(
            f"simulated:        preset {sim['preset']}, seed {sim['seed']}, {sim['scans']} scans; "
            f"preview {where.lake_root}/raw/preview.png"
        )
    lines.append(f"raw recordings:   {report.terrain_sessions} terrain sessions, {report.sequence_count} sequences")
    for classifier in report.classifiers:
        lines.append(f"audio classifier: {classifier.feature} CNN, held-out test accuracy {classifier.accuracy:.4f}")
        lines.append(f"  MLflow run:     {classifier.run}")
    if (ranking := report.feature_ranking) is not None:
        seeds = int(ranking["seeds"].min())
        ranked = [f"{r.feature} {r.accuracy_mean:.4f} +- {r.accuracy_std:.4f} ({r.paper:.3f})" for r in ranking.itertuples()]
        lines.append(
            f"audio features:   held-out clip accuracy, mean +- sd over {seeds} seed{'s' * (seeds != 1)} (the paper's): "
            + ", ".join(ranked)
        )
    else:
        lines.append("audio features:   not compared yet (audio_feature_comparison)")
    if (lengths := report.clip_lengths) is not None:
        lines.append(
            "  clip lengths:   gammatonegram "
            + ", ".join(f"{r.clip_s:g} s {r.accuracy_mean:.4f} +- {r.accuracy_std:.4f}" for r in lengths.itertuples())
            + " (the paper: longer clips score higher)"
        )
    for sequence in report.sequences:
        lines.append(f"sequence {sequence.sequence_id}:")
        if (audio := sequence.traversal) is not None:
            lines.append(
                f"  traversal audio accuracy {audio.accuracy:.4f} at {audio.points} GPS epochs x wheels, ECE {audio.ece:.4f}"
            )
        if (fused := sequence.trajectory) is not None:
            lines.append(
                f"  ATE: GPS {fused.gps_m:.2f} m, VO {fused.vo_from_true_start_m:.2f} m (from the true start), "
                f"fused {fused.fused_m:.2f} m (x{fused.over_best_single:.2f} of the better)"
            )
        if (shards := sequence.shards) is not None:
            lines.append(
                f"  labelled scans {shards.scans} in {shards.files} shards; label precision route "
                f"{shards.route_precision:.3f}, not route {shards.non_route_precision:.3f}, "
                f"route coverage {shards.route_coverage:.4f}"
            )
    lines += [
        f"Dagster instance: {where.dagster_home} (open with `make ui`, http://127.0.0.1:{where.ui_port}; {where.assets} assets)",
        f"MLflow:           `make mlflow`, {where.mlflow_ui}",
        "difficulty:       `make bench` (bench/difficulty.py) measures the simulator's bounds",
        f"Dagster's logs:   {where.log}",
    ]
    if (evaluation := report.segmentation) is not None:
        lines.append(f"route segmentation on {evaluation.test_scans} hand-labelled test scans (unseen places):")
        lines.append(evaluation.table.to_markdown(index=False, floatfmt=".3f"))
        if evaluation.bands is not None:
            for column, name in (("route_iou", "route IoU"), ("precision", "precision"), ("recall", "recall")):
                lines.append(f"{name} by distance from the radar (all: the range mode's scans pooled):")
                lines.append(band_pivot(evaluation.bands, column).to_markdown(floatfmt=".3f"))
        if evaluation.gate is not None:
            lines.append(f"the registry's gate ({GATE_CHECK}, blocking): stage 2 at its stored decision, by a margin, over")
            lines.append("what a user has without it:")
            lines.append(evaluation.gate.to_markdown(index=False, floatfmt=".3f"))
            missed = missed_bars(evaluation.gate)
            verdict = "passed" if missed.empty else "failed: " + "; ".join(bar_lines(missed))
            lines.append(f"gate:             {verdict}")
        if evaluation.goals is not None:
            lines.append(f"research goals ({RESEARCH_CHECK}, not blocking: the paper's and issue 17's, not the product's bar):")
            lines.append(evaluation.goals.to_markdown(index=False, floatfmt=".3f"))
        lines.append(f"  MLflow run:     {evaluation.mlflow_run}")
    if report.registered is not None:
        lines.append(f"registered model: {report.registered[0]} (version {report.registered[1]})")
    elif evaluation is not None:
        lines.append(f"registered model: none; the gate ({GATE_CHECK}) did not pass")
    for found in report.route_maps:
        lines.append(
            f"route map {found.sequence_id}: route IoU fused {found.fused_iou:.3f}, single scans "
            f"{found.single_scan_iou:.3f} ({found.fused_iou - found.single_scan_iou:+.3f}; the goal +0.10); {found.path}"
        )
    if not report.route_maps_made:
        lines.append("route maps:       none; they wait on a registered model (keepoff route-map maps a drive with any model)")
    return lines
