"""Mapping group: each drive's scans segmented by the registered route model and fused into a route map."""

from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from dagster import AssetExecutionContext, MaterializeResult, MetadataValue
from pydantic import Field
from upath import UPath

from keepoff_dagster.assets.evaluation import registered_route_model
from keepoff_dagster.assets.partitions import catalogued_sequence, sequence_partitions
from keepoff_dagster.assets.settings import domain_of, settings
from keepoff_dagster.assets.versions import versioned_asset
from keepoff_dagster.mapping.grid import RouteMapConfig
from keepoff_dagster.radar.shards import shard_geometry
from keepoff_dagster.resources import Compute, DataLake, MlflowTracking
from keepoff_dagster.resources.compute import SETTINGS_READ
from keepoff_dagster.resources.lake import ROUTE_MAPS
from keepoff_dagster.resources.mlflow import ALIAS, MODEL_NAME
from keepoff_dagster.viz import png_markdown

if TYPE_CHECKING:
    from keepoff_dagster.mapping.drive import DriveMap


MAP = RouteMapConfig()  # the one source of the route map's defaults


RouteMapSettings = settings(
    "RouteMapSettings",
    MAP,
    {
        "short_resolution_m": ("resolution_m.short", "cell size of short-range maps (scans at 0.2 m a pixel)", {"gt": 0}),
        "long_resolution_m": ("resolution_m.long", "cell size of long-range maps (scans at 0.78 m a pixel)", {"gt": 0}),
        "extent_m": ("extent_m", "side of a square map centred on the origin; unset: what the scans reach", {"gt": 0}),
        "clamp": ("clamp", "bound on each cell's |log-odds|, so later looks can still turn it", {"gt": 0}),
        "probability_floor": ("probability_floor", "one look moves a cell by at most logit(1 - floor)", {"gt": 0, "lt": 0.5}),
        "range_decay": (
            "range_decay",
            "a look at range r weighs exp(-r / (range_decay x the scan's reach)); unset: all weigh 1",
            {"gt": 0},
        ),
        "route_threshold": ("route_threshold", "fused probability at and above which a cell is route (free)", {"gt": 0, "lt": 1}),
    },
    shadow_depth_m=(float, Field(30.0, gt=0, description="evaluation: how far behind an obstacle a shadow false route counts")),
)


def _rounded(scores: dict[str, float]) -> dict[str, float | int]:
    """Scores as they mean something: ratios to 3 places, counts whole; NaN (no such cells) left out."""
    return {k: (round(v, 3) if isinstance(v, float) else int(v)) for k, v in scores.items() if not pd.isna(v)}


@versioned_asset(
    group_name="mapping",
    code_version="2",  # 2: each scan recentred on the model's stored cut before it is fused
    kinds={"numpy", "mlflow"},
    partitions_def=sequence_partitions,
    deps=[registered_route_model],  # the champion, read from the MLflow registry
    metadata={SETTINGS_READ: []},  # compute only says where the champion runs
)
def route_map(
    context: AssetExecutionContext,
    config: RouteMapSettings,
    lake: DataLake,
    compute: Compute,
    mlflow: MlflowTracking,
    recording_catalogue: pd.DataFrame,
    fused_trajectory: pd.DataFrame,
    labelled_radar_shards: UPath,  # the Cartesian geometry the drive's scans were labelled at
) -> MaterializeResult:
    """The drive's route map in the ROS map_server layout (route free, not route occupied, unobserved unknown), in the
    local frame at sequence.json's origin, from the registered champion's per-scan probabilities fused as log-odds.
    Waits on registered_route_model: while the evaluation's blocking check fails, there is no champion and no map."""
    from keepoff_dagster.mapping.drive import map_drive, save_drive_map  # torch: imported when a map is made
    from keepoff_dagster.segmentation.unet import from_artifact, load_artifact

    champion = mlflow.champion()
    if champion is None:
        raise RuntimeError(f"no {MODEL_NAME}@{ALIAS} in the registry: materialise registered_route_model (its check must pass)")
    model, model_config = from_artifact(load_artifact(champion[0]))
    sequence = catalogued_sequence(recording_catalogue, context.partition_key)
    route_config = domain_of(config)
    drive = map_drive(
        sequence,
        fused_trajectory,
        model,
        int(model_config["train_width"]),
        shard_geometry(labelled_radar_shards),
        config=route_config,
        device=compute.torch_device(),
        shadow_depth_m=config.shadow_depth_m,
        progress=lambda done, total: _log_progress(context, done, total),
        views=int(model_config.get("views", 1)),
        route_cuts=model_config.get("route_cuts"),
    )
    folder = lake.local_path(*ROUTE_MAPS, context.partition_key)
    yaml_path = save_drive_map(folder, drive, sequence.config.origin, config.route_threshold)
    metadata = _map_metadata(drive, folder, champion[1])
    metadata["map"] = MetadataValue.path(str(lake.readable(*ROUTE_MAPS, context.partition_key, yaml_path.name)))
    with mlflow.run(context) as run:
        run.log(
            params={"model_version": champion[1], **asdict(route_config)},
            metrics={f"map_{k}": v for k, v in _rounded(drive.scores or {}).items()},
            files=[folder / "route_map.png", yaml_path],
        )
    metadata["mlflow_run"] = run.metadata()["mlflow_run"]
    lake.publish(*ROUTE_MAPS, context.partition_key)  # a remote lake: sent there, and the cache cleared
    return MaterializeResult(metadata=metadata)


def _log_progress(context: AssetExecutionContext, done: int, total: int) -> None:
    if done % 40 == 0 or done == total:
        context.log.info(f"{context.partition_key}: {done}/{total} scans segmented and fused")


def _map_metadata(drive: "DriveMap", folder: Path, model_version: str) -> dict:
    route_map = drive.route_map
    observed = route_map.observed
    metadata: dict = {
        "model": f"{MODEL_NAME} version {model_version}",
        "cells": f"{route_map.shape[1]} x {route_map.shape[0]} at {route_map.resolution:g} m",
        "observed_share": round(float(observed.mean()), 3),
        "route_share_of_observed": round(float(route_map.route().sum() / max(int(observed.sum()), 1)), 3),
        "median_looks": float(np.median(route_map.observations[observed])) if observed.any() else 0.0,
    }
    if drive.scores is not None:
        metadata.update(_rounded(drive.scores))
        metadata["fused_minus_single_iou"] = round(drive.scores["fused_route_iou"] - drive.scores["single_scan_route_iou"], 3)
    metadata["route_map"] = MetadataValue.md(
        png_markdown(folder / "route_map.png", f"{drive.sequence_id}: route map over the track")
    )
    return metadata


MAPPING_ASSETS = [route_map]
