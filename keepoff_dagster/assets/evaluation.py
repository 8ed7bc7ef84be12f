"""Evaluation group: the segmenters on the unseen test places, and the stage-2 model registered when it passes."""

import json
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
from dagster import (
    AssetCheckResult,
    AssetCheckSpec,
    AssetExecutionContext,
    AutomationCondition,
    Config,
    MaterializeResult,
    MetadataValue,
    Output,
    asset,
)
from pydantic import Field

from keepoff_dagster.assets.radar import labelled_radar_shards
from keepoff_dagster.assets.training import shard_folders
from keepoff_dagster.resources import Compute, DataLake, MlflowTracking
from keepoff_dagster.viz import image_grid_png, overlay, png_markdown

MODEL_NAME = "keepoff-route-segmenter"
ALIAS = "champion"


class EvaluationSettings(Config):
    iou_bound: float = Field(0.45, description="the blocking check: stage-2 route IoU on the test scans at least this")
    figure_scans: int = Field(4, description="test scans in the figure grid")


@asset(
    automation_condition=AutomationCondition.eager(),  # follows retraining_job when the automation sensor is on
    group_name="evaluation",
    code_version="3",
    kinds={"parquet", "mlflow"},
    deps=[labelled_radar_shards],
    check_specs=[
        AssetCheckSpec(
            "stage2_route_iou_above_bound",
            asset="route_segmentation_evaluation",
            blocking=True,
            description="The stage-2 model's route IoU on the hand-labelled test scans reaches the bound.",
        )
    ],
)
def route_segmentation_evaluation(
    context: AssetExecutionContext,
    config: EvaluationSettings,
    lake: DataLake,
    compute: Compute,
    mlflow: MlflowTracking,
    recording_catalogue: pd.DataFrame,
    stage1_route_model: dict,
    stage2_route_model: dict,
    no_curriculum_baseline: dict,
):
    """Pixel accuracy, route IoU, precision, recall and never-driven-path IoU on the test sequences' hand-labelled scans."""
    import mlflow as mlflow_api

    from keepoff_dagster.segmentation import unet
    from keepoff_dagster.segmentation.data import load_scans, normalise
    from keepoff_dagster.segmentation.evaluation import score_table, threshold_predictions
    from keepoff_dagster.segmentation.presets import curriculum
    from keepoff_dagster.segmentation.training import predict

    preset = curriculum(compute.training_preset)
    compute.torch_device()
    scans = load_scans(shard_folders(lake, recording_catalogue, "test"), preset.train_width)
    if scans.hand_labels is None:
        raise ValueError("the test sequences have no hand-labelled masks to evaluate against")
    images = normalise(scans.images)
    predictions, probabilities = {}, {}
    for name, artifact in (
        ("stage 1 (whole scans)", stage1_route_model),
        ("stage 2", stage2_route_model),
        ("no curriculum (sparse labels, whole scans)", no_curriculum_baseline),
    ):
        model, _ = unet.from_artifact(artifact)
        probabilities[name] = predict(model, images)
        predictions[name] = (probabilities[name] > 0.5).astype(np.uint8)
    predictions["best single threshold (smoothed scan)"], best = threshold_predictions(scans, preset.threshold_box)
    predictions["all route"] = np.ones_like(scans.hand_labels)
    table = score_table(predictions, scans)
    stage2 = table.set_index("method").loc["stage 2"]
    context.log.info("\n" + table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    picks = np.linspace(0, len(scans) - 1, config.figure_scans).round().astype(int)
    panels = []
    for k in picks:
        panels += [
            (
                f"{scans.sequence_ids[k]} {scans.timestamps[k]}",
                overlay(scans.images[k], np.full(scans.images[k].shape, 255, np.uint8)),
            ),
            ("hand labels", overlay(scans.images[k], scans.hand_labels[k])),
            ("stage 2", overlay(scans.images[k], predictions["stage 2"][k])),
            (
                "no curriculum",
                overlay(
                    scans.images[k],
                    predictions["no curriculum (sparse labels, whole scans)"][k],
                ),
            ),
        ]
    markdown = table.to_markdown(index=False, floatfmt=".3f")
    with mlflow.start_run(context) as run, tempfile.TemporaryDirectory() as tmp:
        grid = image_grid_png(panels, Path(tmp) / "test_scans.png", columns=4, size=2.8)
        (Path(tmp) / "evaluation.md").write_text(markdown + "\n")
        mlflow_api.log_params({"test_scans": len(scans), "preset": compute.training_preset, "threshold": best["threshold"]})
        mlflow_api.log_metrics(
            {
                f"stage2_{k}": float(stage2[k])
                for k in ("pixel_accuracy", "route_iou", "precision", "recall", "undriven_route_iou")
                if k in stage2 and pd.notna(stage2[k])
            }
        )
        mlflow_api.log_artifact(str(grid))
        mlflow_api.log_artifact(str(Path(tmp) / "evaluation.md"))
        image = png_markdown(grid, "test scans: scan, hand labels, stage 2, no curriculum", max_width=1100)
        link = mlflow.run_link(run)
    yield Output(
        table,
        metadata={
            "evaluation": MetadataValue.md(markdown),
            "test_scans": len(scans),
            "stage2_route_iou": float(stage2["route_iou"]),
            "stage2_pixel_accuracy": float(stage2["pixel_accuracy"]),
            "figure": MetadataValue.md(image),
            "mlflow_run": MetadataValue.url(link),
        },
    )
    yield AssetCheckResult(
        check_name="stage2_route_iou_above_bound",
        passed=bool(stage2["route_iou"] >= config.iou_bound),
        metadata={"stage2_route_iou": float(stage2["route_iou"]), "bound": config.iou_bound},
    )


@asset(
    automation_condition=AutomationCondition.eager(),  # follows retraining_job when the automation sensor is on
    group_name="evaluation",
    code_version="1",
    kinds={"mlflow"},
    deps=[route_segmentation_evaluation],
)
def registered_route_model(context: AssetExecutionContext, mlflow: MlflowTracking, stage2_route_model: dict) -> MaterializeResult:
    """The stage-2 model in the MLflow model registry, alias `champion` (reached only when the evaluation's check passed)."""
    import mlflow as mlflow_api
    import torch

    with mlflow.start_run(context) as run, tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "model"
        folder.mkdir()
        torch.save(stage2_route_model, folder / "stage2_route_model.pt")
        (folder / "config.json").write_text(json.dumps(stage2_route_model["config"], indent=2) + "\n")
        mlflow_api.log_artifacts(str(folder), artifact_path="model")
        source = f"{run.info.artifact_uri}/model"
    client = mlflow_api.MlflowClient(mlflow.resolved_tracking_uri())
    if not client.search_registered_models(filter_string=f"name = '{MODEL_NAME}'"):
        client.create_registered_model(MODEL_NAME, description="keepoff stage-2 route segmenter (state_dict + config)")
    version = client.create_model_version(MODEL_NAME, source=source, run_id=run.info.run_id)
    client.set_registered_model_alias(MODEL_NAME, ALIAS, version.version)
    context.log.info(f"registered {MODEL_NAME} version {version.version} as @{ALIAS}")
    summary = {"name": MODEL_NAME, "version": str(version.version), "alias": ALIAS, "run_id": run.info.run_id}
    return MaterializeResult(
        metadata={**summary, "uri": f"models:/{MODEL_NAME}@{ALIAS}", "mlflow_run": MetadataValue.url(mlflow.run_link(run))},
    )


EVALUATION_ASSETS = [route_segmentation_evaluation, registered_route_model]
