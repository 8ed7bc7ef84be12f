"""Trajectory group: each sequence's GPS and VO fused (EKF + RTS), and its audio predictions placed on the wheels."""

import tempfile
from pathlib import Path

import pandas as pd
from dagster import AssetCheckResult, AssetCheckSpec, AssetExecutionContext, MetadataValue, Output
from pydantic import Field

from keepoff_dagster.assets.partitions import catalogued_sequence, sequence_partitions
from keepoff_dagster.assets.settings import domain_of, settings
from keepoff_dagster.assets.versions import versioned_asset
from keepoff_dagster.formats import TERRAINS
from keepoff_dagster.formats.errors import recorded_warnings
from keepoff_dagster.resources.tables import table_metadata, warnings_metadata
from keepoff_dagster.trajectory.fusion import FusionConfig, fuse_recording, gps_in_frame
from keepoff_dagster.trajectory.geodesy import LocalFrame
from keepoff_dagster.trajectory.odometry import integrate_vo, trajectory_errors
from keepoff_dagster.trajectory.terrain_track import label_track
from keepoff_dagster.viz import png_markdown, trajectory_png

FUSION = FusionConfig()  # the one source of the fusion's defaults


FusionSettings = settings(
    "FusionSettings",
    FUSION,
    {
        "gps_sigma_scale": ("gps_sigma_scale", "the receiver's sigmas are inflated by this"),
        "gps_bias_sigma_m": ("gps_bias_sigma_m", "the GPS's slowly wandering error (Gauss-Markov), per axis"),
        "gps_bias_time_s": ("gps_bias_time_s", "its correlation time"),
        "gate_chi2": ("gate_chi2", "Mahalanobis gate on GPS innovations (13.8: 99.9 % for 2 dof)"),
    },
    ate_ratio_bound=(
        float,
        Field(
            0.75,
            description="the check: smoothed ATE at most this share of the GPS's alone (where truth exists). VO "
            "dead-reckoned from the fused or the true start is reported beside it, but is no bar: from the fused start "
            "it borrows the fusion, from the true start it knows what no real system does",
        ),
    ),
)


@versioned_asset(
    group_name="trajectory",
    code_version="3",
    kinds={"parquet"},
    partitions_def=sequence_partitions,
    check_specs=[
        AssetCheckSpec(
            "fused_ate_beats_gps",
            asset="fused_trajectory",
            blocking=True,
            description="Where the true poses exist, the smoothed ATE is at most ate_ratio_bound of the GPS's alone.",
        )
    ],
)
def fused_trajectory(context: AssetExecutionContext, config: FusionSettings, recording_catalogue: pd.DataFrame):
    """The vehicle's trajectory: VO-driven EKF corrected by gated GPS, then RTS-smoothed (labelling is offline)."""
    sequence = catalogued_sequence(recording_catalogue, context.partition_key)
    origin = sequence.config.origin
    frame = LocalFrame(origin.latitude, origin.longitude, origin.altitude)
    with recorded_warnings() as warned:  # a VO gap, say: recorded in the metadata, not only logged
        gps, vo = sequence.gps(), sequence.vo()
    fused, counts = fuse_recording(gps, vo, frame, domain_of(config))
    gps_xy, _, gps_us = gps_in_frame(gps, frame)
    truth = sequence.true_poses() if sequence.truth_path("poses.csv").exists() else None
    start = fused.iloc[0]
    dead_reckoned = integrate_vo(vo, float(start["x"]), float(start["y"]), float(start["yaw"]))
    tracks = {"GPS": (gps_xy[:, 0], gps_xy[:, 1]), "VO alone": (dead_reckoned["x"], dead_reckoned["y"])}
    tracks["fused (smoothed)"] = (fused["x"], fused["y"])
    metadata = {"gps_fixes_used": counts["gps_used"], "gps_fixes_rejected": counts["gps_rejected"], "poses": len(fused)}
    metadata |= warnings_metadata(context, warned)
    errors = {}
    if truth is not None:
        tracks["truth"] = (truth["x"], truth["y"])
        errors = trajectory_errors(gps_xy, gps_us, vo, fused, truth)
        metadata.update({k if k.startswith("smoothed_over") else f"ate_{k}_m": round(v, 3) for k, v in errors.items()})
        sources = [k for k in errors if not k.startswith("smoothed_over")]
        table = pd.DataFrame({"source": sources, "ATE (m)": [errors[k] for k in sources]})
        metadata["ate_table"] = table_metadata(table, digits=2)
        context.log.info(f"{context.partition_key}: ATE " + ", ".join(f"{k} {v:.2f}" for k, v in errors.items()))
    with tempfile.TemporaryDirectory() as tmp:
        picture = trajectory_png(tracks, Path(tmp) / "trajectory.png", f"{context.partition_key}: GPS, VO, fused, truth")
        metadata["trajectory"] = MetadataValue.md(png_markdown(picture, "trajectories"))
    yield Output(fused, metadata=metadata)
    if errors:
        passed = errors["smoothed_over_gps"] <= config.ate_ratio_bound
        note = (
            f"smoothed / GPS = {errors['smoothed_over_gps']:.2f} (bound {config.ate_ratio_bound}); "
            f"smoothed / better of GPS and VO from the fused start = {errors['smoothed_over_best_realisable']:.2f}"
        )
    else:
        passed, note = True, "no true poses: nothing to measure against"
    yield AssetCheckResult(check_name="fused_ate_beats_gps", passed=passed, metadata={"result": note})


@versioned_asset(group_name="trajectory", code_version="1", kinds={"parquet"}, partitions_def=sequence_partitions)
def terrain_labelled_trajectory(
    context: AssetExecutionContext,
    recording_catalogue: pd.DataFrame,
    fused_trajectory: pd.DataFrame,
    traversal_terrain: pd.DataFrame,
) -> Output[pd.DataFrame]:
    """Each 2 Hz audio prediction of each microphone placed at its wheel (start, centre, end of its clip)."""
    sequence = catalogued_sequence(recording_catalogue, context.partition_key)
    track = label_track(traversal_terrain, fused_trajectory, sequence.config.microphones)
    track.insert(0, "sequence_id", context.partition_key)
    tracks = {"fused (smoothed)": (fused_trajectory["x"], fused_trajectory["y"])}
    for terrain in TERRAINS:
        rows = track[(track["terrain"] == terrain) & (track["confidence"] >= 0.9)]
        tracks[f"{terrain} (p >= 0.9)"] = (rows["x"], rows["y"])
    with tempfile.TemporaryDirectory() as tmp:
        picture = trajectory_png(
            tracks, Path(tmp) / "terrain.png", f"{context.partition_key}: terrain under the wheels", dots=tuple(list(tracks)[1:])
        )
        image = png_markdown(picture, "terrain-labelled trajectory")
    return Output(
        track,
        metadata={
            "clips": len(track),
            "dropped_outside_trajectory": len(traversal_terrain) - len(track),
            "mean_confidence": float(track["confidence"].mean()),
            **{f"share_{t}": float((track["terrain"] == t).mean()) for t in TERRAINS},
            "terrain_track": MetadataValue.md(image),
        },
    )


TRAJECTORY_ASSETS = [fused_trajectory, terrain_labelled_trajectory]
