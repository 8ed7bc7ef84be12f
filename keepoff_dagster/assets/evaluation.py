"""Evaluation group: the segmenters on the unseen test places, and the stage-2 model registered when it passes."""

import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from dagster import (
    AssetCheckKey,
    AssetCheckResult,
    AssetCheckSeverity,
    AssetCheckSpec,
    AssetExecutionContext,
    AssetKey,
    AutomationCondition,
    DagsterInstance,
    Failure,
    MaterializeResult,
    MetadataValue,
    Output,
)
from pydantic import Field
from upath import UPath

from keepoff_dagster.assets.partitions import of_split
from keepoff_dagster.assets.settings import domain_of, settings
from keepoff_dagster.assets.versions import versioned_asset
from keepoff_dagster.records import latest_check_evaluation, latest_materialisation
from keepoff_dagster.resources import Compute, MlflowTracking
from keepoff_dagster.resources.mlflow import ALIAS, CHALLENGER, MODEL_NAME
from keepoff_dagster.resources.tables import table_metadata
from keepoff_dagster.segmentation.goals import Bars, ChampionRule
from keepoff_dagster.viz import image_grid_png, overlay, png_markdown

# The methods scored, by key (their MLflow metric prefix, so the compare view shows them side by side), with the
# label of their row in the table; the paper's row is no run's.
METHODS = {
    "stage1": "stage 1 (whole scans)",
    "stage2": "stage 2",
    "no_curriculum": "no curriculum (sparse labels, whole scans)",
    "full_supervision": "full supervision (hand labels: an oracle, never registered)",
    "threshold": "best single threshold (smoothed scan)",
    "share_threshold": "label-free threshold: the stored route share (smoothed scan)",
    "audio_threshold": "label-free threshold: the audio labels' balanced accuracy (smoothed scan)",
    "all_route": "all route",
    "champion": "the registered champion (before this evaluation)",
}
if TYPE_CHECKING:
    import torch

    from keepoff_dagster.segmentation.config import CurriculumConfig
    from keepoff_dagster.segmentation.data import ScanSet

GATE_CHECK = "stage2_beats_the_label_free_baselines"  # blocking: the registry's bar
RESEARCH_CHECK = "stage2_research_goals"  # not blocking: the research goals, reported
GATED_AGAINST = ("share_threshold", "audio_threshold", "no_curriculum")  # what a user has without stage 2


EvaluationSettings = settings(
    "EvaluationSettings",
    Bars(),
    {
        "gate_margin": (
            "gate.margin",
            "the route IoU stage 2 must add, at short range, over each label-free threshold and the no-curriculum "
            "baseline to be registered (at long range too where the baseline beats all route)",
        ),
        "short_iou_bound": ("goals.iou.short", "short-range route IoU the registered model must reach (the paper's 39.8 %)"),
        "long_iou_bound": ("goals.iou.long", "long-range route IoU the registered model must reach"),
        "short_over_threshold": ("goals.over_threshold.short", "short range: at least the best single threshold plus this"),
        "long_over_threshold": ("goals.over_threshold.long", "long range: at least the best single threshold plus this"),
        "share_of_reference": ("goals.share_of_reference", "at each range, at least this share of the full-supervision IoU"),
        "undriven_recall_bound": ("goals.undriven_recall", "recall on the paths the vehicle never drove"),
        "champion_margin": (
            "rule.margin",
            "the short-range route IoU a new model must add over the champion, both scored here, to replace it",
        ),
    },
    figure_scans=(int, Field(4, description="test scans in the figure grid")),
)


@versioned_asset(
    automation_condition=AutomationCondition.eager(),  # follows retraining_job when the automation sensor is on
    group_name="evaluation",
    code_version="8",  # 7: each model's stored cut; 8: the label-free thresholds and the gate on them
    kinds={"parquet", "mlflow"},
    check_specs=[
        AssetCheckSpec(
            GATE_CHECK,
            asset="route_segmentation_evaluation",
            blocking=True,
            description="The registry's bar: stage 2, at the decision it stores, beats each label-free threshold and the "
            "no-curriculum baseline by the gate's margin of route IoU at short range (and at long range where the "
            "baseline beats calling everything route), on the hand-labelled test scans of this evaluation.",
        ),
        AssetCheckSpec(
            RESEARCH_CHECK,
            asset="route_segmentation_evaluation",
            blocking=False,
            description="The research goals, reported and not gated: the IoU bounds, the margins over the best single "
            "threshold (an oracle), the share of the full-supervision reference and the never-driven-path recall.",
        ),
    ],
)
def route_segmentation_evaluation(
    context: AssetExecutionContext,
    config: EvaluationSettings,
    compute: Compute,
    mlflow: MlflowTracking,
    labelled_radar_shards: dict[str, UPath],
    stage1_route_model: dict,
    stage2_route_model: dict,
    no_curriculum_baseline: dict,
    full_supervision_reference: dict,
):
    """Pixel accuracy, route IoU (per range mode), precision, recall and never-driven-path scores on the test
    sequences' hand-labelled scans, at the stored Cartesian geometry; the goals the registration is gated on."""
    from keepoff_dagster.segmentation.data import load_scans
    from keepoff_dagster.segmentation.unet import load_artifact

    preset = compute.preset().curriculum
    scans = load_scans(list(of_split(labelled_radar_shards, "test").values()), None)  # the stored geometry: what is scored
    if scans.hand_labels is None:
        raise ValueError("the test sequences have no hand-labelled masks to evaluate against")
    models = {
        "stage1": stage1_route_model,
        "stage2": stage2_route_model,
        "no_curriculum": no_curriculum_baseline,
        "full_supervision": full_supervision_reference,
    }
    champion = mlflow.champion()  # scored here too, for the champion rule
    if champion is not None:
        models["champion"] = load_artifact(champion[0])
    training = of_split(labelled_radar_shards, "train").values()
    predictions, cuts, threshold = _predictions(models, scans, training, preset, compute.torch_device())
    bars: Bars = domain_of(config)  # the gate, goals and champion rule this run asks for, built once
    table, bands, gate, goals = tables = _tables(predictions, scans, bars)
    for shown in tables:
        context.log.info("\n" + shown.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    by_method = table.set_index("method")
    figures, passed = _stage2_figures(by_method.loc[METHODS["stage2"]]), missed_bars(gate).empty
    identity = scored_identity(stage2_route_model, champion, models.get("champion"), by_method, bars.rule)
    context.log.info(f"scored {identity['scored_model']}: {identity['decision']} ({identity['decision_reason']})")
    with mlflow.run(context) as run, tempfile.TemporaryDirectory() as tmp:
        run.log(
            params={"test_scans": len(scans), "preset": compute.training_preset, "threshold": threshold},
            metrics=_metrics(predictions, by_method, bands) | cuts,
            tags={"registration": "allowed: the gate passed" if passed else f"blocked by {GATE_CHECK}"}
            | {f"keepoff.{k}": v for k, v in identity.items()},
            files=_evaluation_files(tables, _figure_panels(scans, predictions["stage2"], config.figure_scans), Path(tmp)),
        )
        image = png_markdown(Path(tmp) / "test_scans.png", "test scans: scan, hand labels, weak labels, stage 2", max_width=1100)
    geometry = f"{scans.images.shape[-1]} px stored, models at {preset.train_width} px, predictions scaled up before the decision"
    shown = dict(zip(("evaluation", "evaluation_by_range", "gate", "goals"), map(table_metadata, tables), strict=True))
    metadata = {**shown, "test_scans": len(scans), "geometry": geometry, **figures, **cuts, **identity}
    yield Output(table, metadata={**metadata, "figure": MetadataValue.md(image), **run.metadata()})
    yield from _check_results(gate, goals, figures)


def _tables(
    predictions: dict[str, np.ndarray], scans: "ScanSet", bars: Bars
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """(scores a method, scores a method and range band, the gate, the research goals)."""
    from keepoff_dagster.segmentation.evaluation import band_table, gate_table, goal_table, score_table

    labelled = {METHODS[key]: predicted for key, predicted in predictions.items()}
    table, bands = score_table(labelled, scans), band_table(labelled, scans)
    gate = gate_table(table, METHODS["stage2"], [METHODS[k] for k in GATED_AGAINST], METHODS["all_route"], bars.gate)
    goals = goal_table(table, METHODS["stage2"], METHODS["full_supervision"], METHODS["threshold"], bars.goals)
    return table, bands, gate, goals


def _evaluation_files(tables: tuple[pd.DataFrame, ...], panels: list, folder: Path) -> list[Path]:
    """The run's files in `folder`: the figure grid (test_scans.png) and every table as markdown (evaluation.md)."""
    grid = image_grid_png(panels, folder / "test_scans.png", columns=4, size=2.8)
    markdown = "\n\n".join(t.to_markdown(index=False, floatfmt=".3f") for t in tables)
    (folder / "evaluation.md").write_text(markdown + "\n")
    return [grid, folder / "evaluation.md"]


def _predictions(
    models: dict[str, dict], scans: "ScanSet", training: Iterable[UPath], preset: "CurriculumConfig", device: "torch.device"
) -> tuple[dict[str, np.ndarray], dict[str, float], float]:
    """Every method's decisions on the test scans [n, W, W] (each model as the product predicts: its weight average,
    over its views, scaled up, cut where it stores; the thresholds on the box-smoothed scans; all route), each model's
    and each label-free threshold's cut per range mode, and the oracle threshold's value."""
    from keepoff_dagster.segmentation.data import load_scans
    from keepoff_dagster.segmentation.decision import mode_cut
    from keepoff_dagster.segmentation.evaluation import (
        label_free_threshold_predictions,
        route_masks,
        smoothed_scans,
        threshold_predictions,
    )

    predictions = {key: route_masks(artifact, scans.images, scans.range_modes, device) for key, artifact in models.items()}
    cuts = {  # where each model decides, per range mode (segmentation.decision; p >= 0.5 where it stores none)
        f"{key}_route_cut_{mode}": mode_cut(artifact["config"].get("route_cuts"), mode)
        for key, artifact in models.items()
        for mode in sorted(set(scans.range_modes))
    }
    box = preset.threshold_box * (scans.images.shape[-1] // preset.train_width)
    smoothed = smoothed_scans(scans.images, box)
    predictions["threshold"], best = threshold_predictions(scans, box, smoothed)
    drives = (load_scans([folder], None) for folder in training)  # a training drive at a time
    label_free, label_free_cuts = label_free_threshold_predictions(drives, scans, smoothed, box, preset.route_share)
    predictions["share_threshold"], predictions["audio_threshold"] = label_free["share"], label_free["audio"]
    predictions["all_route"] = np.ones_like(scans.hand_labels)
    return predictions, cuts | label_free_cuts, best["threshold"]


def _stage2_figures(stage2: pd.Series) -> dict[str, float]:
    """The stage-2 figures a run compares by (asset and check metadata), to 3 places."""
    names = ("pixel_accuracy", "route_iou", "route_iou_short", "route_iou_long", "precision", "recall", "undriven_route_iou")
    return {f"stage2_{k}": round(float(stage2[k]), 3) for k in names if k in stage2 and pd.notna(stage2[k])}


def _metrics(predictions: dict, by_method: pd.DataFrame, bands: pd.DataFrame) -> dict[str, float]:
    """Every method's scores at full precision, prefixed by method (e.g. stage2_route_iou), and by range band (e.g.
    stage2_short_15_30m_route_iou): MLflow's compare view shows them side by side."""
    from keepoff_dagster.segmentation.metrics import RANGE_BANDS_M, band_key, band_name

    metrics = {
        f"{key}_{column}": float(value)
        for key in predictions
        for column, value in by_method.loc[METHODS[key]].items()
        if column != "scans" and pd.notna(value)
    }
    keys = {label: key for key, label in METHODS.items()}
    band_keys = {band_name(band): band_key(band) for mode in RANGE_BANDS_M.values() for band in mode}
    for row in bands[bands["band"] != "all"].itertuples():
        prefix = f"{keys[row.method]}_{row.range_mode}_{band_keys[row.band]}"
        for column in ("route_iou", "precision", "recall", "undriven_route_recall"):
            if pd.notna(getattr(row, column)):
                metrics[f"{prefix}_{column}"] = float(getattr(row, column))
    return metrics


def _figure_panels(scans: "ScanSet", stage2: np.ndarray, count: int) -> list[tuple[str, np.ndarray]]:
    """`count` test scans spread over the set, four panels each: the scan, its hand labels, its weak labels, stage 2."""
    panels = []
    for k in np.linspace(0, len(scans) - 1, count).round().astype(int):
        image = scans.images[k]
        panels += [
            (f"{scans.sequence_ids[k]} {scans.timestamps[k]}", overlay(image, np.full(image.shape, 255, np.uint8))),
            ("hand labels", overlay(image, scans.hand_labels[k])),
            ("weak (audio) labels", overlay(image, scans.labels[k])),
            (METHODS["stage2"], overlay(image, stage2[k])),
        ]
    return panels


def _check_results(gate: pd.DataFrame, goals: pd.DataFrame, figures: dict) -> Iterator[AssetCheckResult]:
    """The gate (blocking) and the research goals (a warning); a failed gate fails the run, naming the bars missed."""
    passed = missed_bars(gate).empty
    yield AssetCheckResult(
        check_name=GATE_CHECK,
        passed=passed,
        description="; ".join(bar_lines(gate)),
        metadata={**figures, "gate": table_metadata(gate), "failed": len(missed_bars(gate))},
    )
    yield AssetCheckResult(
        check_name=RESEARCH_CHECK,
        passed=bool(goals["passed"].all()),
        severity=AssetCheckSeverity.WARN,
        description="; ".join(f"{g.goal}: {g.figure:.3f} {'>=' if g.passed else '<'} {g.bound:.3f}" for g in goals.itertuples()),
        metadata={**figures, "goals": table_metadata(goals), "failed": int((~goals["passed"]).sum())},
    )
    if not passed:  # the run's failure names the check and the bars missed, not only "1 blocking asset check failed"
        missed = "; ".join(bar_lines(missed_bars(gate)))
        raise Failure(description=f"blocking check {GATE_CHECK} failed, so the model is not registered: {missed}")


def missed_bars(gate: pd.DataFrame) -> pd.DataFrame:
    """The gate's rows that count and that stage 2 did not clear: the registration waits while there is one."""
    return gate[gate["gated"] & ~gate["passed"]]


def bar_lines(gate: pd.DataFrame) -> list[str]:
    """A line a bar of the gate: stage 2's figure against the bound, by how much, or why it is not gated."""
    lines = []
    for bar in gate.itertuples():
        if not bar.gated:
            lines.append(f"{bar.bar}: {bar.figure:.3f}, not gated (the baseline {bar.baseline:.3f} is no better than all route)")
        else:
            sign = ">=" if bar.passed else "<"
            lines.append(f"{bar.bar}: {bar.figure:.3f} {sign} {bar.bound:.3f} (by {bar.figure - bar.bound:+.3f})")
    return lines


def scored_identity(
    stage2: dict, champion: tuple[Path, str] | None, champion_model: dict | None, by_method: pd.DataFrame, rule: "ChampionRule"
) -> dict[str, str | float]:
    """What the evaluation scored, by name and weights hash, against the champion it scored beside it, and what the
    champion rule makes of the two: the registration registers exactly this, or refuses."""
    from keepoff_dagster.segmentation.unet import weights_digest

    new = float(by_method.loc[METHODS["stage2"], rule.figure])
    identity: dict[str, str | float] = {
        "scored_model": str(stage2["config"].get("logged_model", "")),
        "scored_weights_sha256": weights_digest(stage2["state_dict"]),
        f"scored_{rule.figure}": new,
    }
    held = None
    if champion is not None and champion_model is not None:
        held = float(by_method.loc[METHODS["champion"], rule.figure])
        identity |= {
            "champion_version": champion[1],
            "champion_weights_sha256": weights_digest(champion_model["state_dict"]),
            f"champion_{rule.figure}": held,
        }
    if identity.get("champion_weights_sha256") == identity["scored_weights_sha256"]:
        decision, reason = "unchanged", f"the scored model is the champion, version {identity['champion_version']}"
    else:
        decision, reason = rule.decide(new, held)
    return identity | {"decision": decision, "decision_reason": reason, "champion_margin": rule.margin}


def passed_evaluation(instance: DagsterInstance) -> dict[str, object]:
    """The latest evaluation's metadata values, when its blocking check passed in the same run; else a Failure."""
    key = AssetKey("route_segmentation_evaluation")
    record = latest_materialisation(instance, key, None)
    if record is None:
        raise Failure(description="no evaluation to register from: materialise route_segmentation_evaluation")
    evaluation, run_id = latest_check_evaluation(instance, AssetCheckKey(key, GATE_CHECK))
    if evaluation is None or run_id != record.run_id:
        raise Failure(description=f"the latest evaluation (run {record.run_id}) has no {GATE_CHECK} result: not registered")
    if not evaluation.passed:
        raise Failure(description=f"the latest evaluation failed {GATE_CHECK}: not registered")
    return {name: value.value for name, value in record.asset_materialization.metadata.items()}


@versioned_asset(
    automation_condition=AutomationCondition.eager(),  # follows retraining_job when the automation sensor is on
    group_name="evaluation",
    code_version="4",  # 3: the model the evaluation scored, by weights hash, and the champion rule; 4: the gate's check
    kinds={"mlflow"},
    deps=[route_segmentation_evaluation],
)
def registered_route_model(context: AssetExecutionContext, mlflow: MlflowTracking) -> MaterializeResult:
    """The stage-2 model that the evaluation scored (its MLflow model, checked by weights hash) registered as a new
    version of `keepoff-route-segmenter`: `@champion` if it beat the champion by the margin in that evaluation, else
    `@challenger`. Refused when the evaluation's check did not pass or the logged weights are not the scored ones."""
    from keepoff_dagster.segmentation.unet import load_artifact, weights_digest

    scored = passed_evaluation(context.instance)
    model_uri, digest, decision = (str(scored.get(k, "")) for k in ("scored_model", "scored_weights_sha256", "decision"))
    if not model_uri or not digest:
        raise Failure(description="the evaluation names no scored model and weights hash: evaluate again")
    reason = str(scored["decision_reason"])
    if decision == "unchanged":
        context.log.info(f"{model_uri} is already @{ALIAS} (version {scored['champion_version']}): nothing registered")
        version = str(scored["champion_version"])
        metadata = {"name": MODEL_NAME, "version": version, "alias": ALIAS, "decision": reason}
        metadata["uri"] = f"models:/{MODEL_NAME}@{ALIAS}"
        return MaterializeResult(metadata=metadata)
    logged = load_artifact(mlflow.network(model_uri))  # validated as any model file
    if weights_digest(logged["state_dict"]) != digest:
        raise Failure(description=f"{model_uri} does not hold the weights the evaluation scored ({digest[:12]}): refused")
    alias = ALIAS if decision == "champion" else CHALLENGER
    comparison = {k: str(v) for k, v in scored.items() if k.startswith(("scored_", "champion_", "decision"))}
    tags = {**comparison, "evaluation_run": str(scored.get("mlflow_run_id", ""))}
    registered = mlflow.register(model_uri, alias, f"@{alias}: {reason}", tags)
    context.log.info(f"registered {MODEL_NAME} version {registered['version']} ({model_uri}) as @{alias}: {reason}")
    metadata = {**registered, "decision": reason, "weights_sha256": digest}
    return MaterializeResult(metadata=metadata)


EVALUATION_ASSETS = [route_segmentation_evaluation, registered_route_model]
