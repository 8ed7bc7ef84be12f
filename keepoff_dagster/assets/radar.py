"""Radar group: each sequence's scans motion-compensated, weakly labelled from the wheel tracks, written as shards."""

import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from dagster import AssetCheckResult, AssetCheckSpec, AssetExecutionContext, Config, MetadataValue, Output
from pydantic import Field

from keepoff_dagster.assets.partitions import catalogued_sequence, sequence_partitions
from keepoff_dagster.assets.settings import domain_of, settings
from keepoff_dagster.assets.versions import versioned_asset
from keepoff_dagster.formats import RadarConfig, RadarScan, Sequence, scan_to_cartesian
from keepoff_dagster.formats.cartesian import CartesianConfig
from keepoff_dagster.formats.catalogue import SPLITS
from keepoff_dagster.formats.errors import recorded_warnings
from keepoff_dagster.formats.files import source
from keepoff_dagster.formats.masks import ROUTE, UNKNOWN
from keepoff_dagster.formats.shards import shard_dataset
from keepoff_dagster.radar.labels import QUALITY_COUNTS, LabelConfig, summarise_precision
from keepoff_dagster.radar.scans import LabelledScan, label_scan
from keepoff_dagster.radar.shards import MAX_SHARD_BYTES, SCHEMA, ShardWriter, shard_row
from keepoff_dagster.resources import Compute, DataLake
from keepoff_dagster.resources.compute import SETTINGS_READ
from keepoff_dagster.resources.tables import parquet_metadata, table_metadata, warnings_metadata
from keepoff_dagster.viz import image_grid_png, overlay, png_markdown

LABELS = LabelConfig()  # the one source of the labelling's defaults


class GeometrySettings(Config):
    """The Cartesian geometry to label at, each 0 for the preset's."""

    cart_width: int = Field(0, ge=0, description="Cartesian width, pixels; 0: the preset's (docs/formats.md section 5)")
    short_range_resolution_m: float = Field(0.0, ge=0, description="metres a pixel at short range; 0: the preset's")
    long_range_resolution_m: float = Field(0.0, ge=0, description="metres a pixel at long range; 0: the preset's")

    def cartesian(self, preset: CartesianConfig) -> CartesianConfig:
        """The geometry to label at: the preset's, with any of these settings that are set in its place."""
        resolution = {"short": self.short_range_resolution_m, "long": self.long_range_resolution_m}
        return CartesianConfig(
            self.cart_width or preset.width, {mode: value or preset.resolution(mode) for mode, value in resolution.items()}
        )


LabellingSettings = settings(
    "LabellingSettings",
    LABELS,
    {
        "min_confidence": ("min_confidence", "audio predictions below this stay unknown (255)"),
        "wheel_width_m": ("wheel_width_m", "width painted under each wheel"),
        "max_misplacement_m": (
            "max_misplacement_m",
            "labels stop at the range where heading_sigmas of the scan pose's heading uncertainty moves them this far",
        ),
        "heading_sigmas": ("heading_sigmas", "how many sigmas of heading error max_misplacement_m allows"),
    },
    base=GeometrySettings,
    min_labelled_pixels=(int, Field(20, description="the coverage check: a scan with fewer labelled pixels is unlabelled")),
    min_labelled_share=(float, Field(0.9, description="the coverage check: at least this share of scans labelled")),
    turning_deg=(float, Field(2.0, description="scans turning more than this over their sweep are reported apart")),
)


def _truth_edges(truth: np.ndarray) -> np.ndarray:
    route = (truth == ROUTE).astype(np.uint8)
    return cv2.morphologyEx(route, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0


def _with_edges(image: np.ndarray, edges: np.ndarray) -> np.ndarray:
    picture = overlay(image, np.full(image.shape, 255, np.uint8))
    picture[edges] = (255, 220, 0)
    return picture


def _quality_table(scans: pd.DataFrame, turning_deg: float) -> pd.DataFrame:
    rows = []
    for name, subset in (
        ("all scans", scans),
        (f"scans turning > {turning_deg:g} deg", scans[scans["turn_deg"].abs() > turning_deg]),
    ):
        for label, prefix in (("motion-compensated", ""), ("not compensated", "raw_")):
            counts = subset[[prefix + k for k in QUALITY_COUNTS]].set_axis(list(QUALITY_COUNTS), axis=1)
            rows.append({"scans": f"{name} ({len(subset)})", "image": label, **summarise_precision(counts)})
    return pd.DataFrame(rows)


@versioned_asset(
    group_name="radar",
    code_version="3",  # 3: the split column
    kinds={"parquet"},
    partitions_def=sequence_partitions,
    io_manager_key="dataset_io_manager",  # a folder of Parquet shards a sequence, handed on as its path
    metadata={SETTINGS_READ: ["compute.training_preset"]},  # the geometry; the seed draws nothing here
    check_specs=[
        AssetCheckSpec(
            "labelled_scan_coverage",
            asset="labelled_radar_shards",
            blocking=True,
            description="Most scans carry weak labels (at least min_labelled_pixels).",
        ),
        AssetCheckSpec(
            "shard_schema",
            asset="labelled_radar_shards",
            blocking=True,
            description="Shards read back with pyarrow.dataset in the documented schema, a row a scan, files under 128 MB.",
        ),
    ],
)
def labelled_radar_shards(
    context: AssetExecutionContext,
    config: LabellingSettings,
    lake: DataLake,
    compute: Compute,
    recording_catalogue: pd.DataFrame,
    fused_trajectory: pd.DataFrame,
    terrain_labelled_trajectory: pd.DataFrame,
):
    """Every scan in Cartesian, motion-compensated with the fused poses, with the wheel tracks painted in; Parquet shards
    (streamed through the shard writer into a staging folder, which the dataset IO manager moves into place)."""
    sequence = catalogued_sequence(recording_catalogue, context.partition_key)
    split = sequence.root.parent.name  # raw/<split>/<sequence_id> (docs/formats.md section 1)
    if split not in SPLITS:
        raise ValueError(f"{sequence.root}: not under raw/train or raw/test, so of no split")
    cartesian = config.cartesian(compute.preset().geometry)
    folder = lake.staging_folder(f"labelled_radar_shards-{context.partition_key}")
    tracks = terrain_labelled_trajectory
    with recorded_warnings() as warned:
        labelled = _label_scans(context, sequence, split, fused_trajectory, tracks, cartesian, config, folder)
    scans = labelled.stats
    metadata = {
        **warnings_metadata(context, warned),
        "scans": len(scans),
        "shard_mb": round(sum(p.stat().st_size for p in labelled.files) / 1e6, 1),
        **parquet_metadata(SCHEMA, len(scans)),
        "median_labelled_pixels": float(scans["labelled"].median()),
        "route_pixels_per_scan": float(scans["route"].mean()),
        **_label_pictures(labelled, sequence.config.radar, cartesian, config.turning_deg),
    }
    schema_check = _schema_check(folder, len(scans))  # before the folder moves into place
    yield Output(folder, metadata=metadata)
    labelled_share = float((scans["labelled"] >= config.min_labelled_pixels).mean())
    yield AssetCheckResult(
        check_name="labelled_scan_coverage",
        passed=labelled_share >= config.min_labelled_share,
        metadata={
            "labelled_share": labelled_share,
            "bound": config.min_labelled_share,
            "min_labelled_pixels": int(scans["labelled"].min()),
        },
    )
    yield schema_check


@dataclass
class LabelledSequence:
    """What labelling a sequence's scans left besides its shards: each scan's statistics, three scans to show, the scan
    that turned most in its sweep (before and after motion compensation), and the shard files written."""

    stats: pd.DataFrame
    previews: list[LabelledScan]
    most_turning: tuple[RadarScan, LabelledScan]
    files: list[Path]


def _label_scans(
    context: AssetExecutionContext,
    sequence: Sequence,
    split: str,
    fused: pd.DataFrame,
    wheel_tracks: pd.DataFrame,
    cartesian: CartesianConfig,
    config: LabellingSettings,
    folder: Path,
) -> LabelledSequence:
    """Every scan of the sequence labelled (`label_scan`) and streamed into shards in `folder`, one scan in memory."""
    radar, key = sequence.config.radar, context.partition_key
    resolution, labels = cartesian.resolution(radar.range_mode), domain_of(config)
    stats, previews = [], []
    most_turning: tuple[RadarScan, LabelledScan] | None = None
    total = len(sequence.scan_timestamps)
    preview_at = set(np.linspace(0, total - 1, 3).round().astype(int).tolist())
    with ShardWriter(folder) as writer:
        for k, scan in enumerate(sequence.iter_scans()):
            labelled = label_scan(scan, sequence, fused, wheel_tracks, cartesian, labels)
            writer.add(shard_row(labelled, key, split, radar.range_mode, radar.range_resolution_m, resolution))
            stats.append(_scan_stats(labelled))
            if k in preview_at:
                previews.append(labelled)
            if most_turning is None or abs(labelled.sweep_turn_deg) > abs(most_turning[1].sweep_turn_deg):
                most_turning = (scan, labelled)
            if (k + 1) % 20 == 0 or k + 1 == total:
                context.log.info(f"{key}: {k + 1}/{total} scans labelled, {len(writer.files)} shard files")
    return LabelledSequence(pd.DataFrame(stats), previews, most_turning, list(writer.files))


def _label_pictures(labelled: LabelledSequence, radar: RadarConfig, cartesian: CartesianConfig, turning_deg: float) -> dict:
    """The metadata people look at: scans with their weak (and hand) labels, and, where hand labels exist, the labels'
    quality table and the most-turning scan before and after motion compensation."""
    previews, resolution = labelled.previews, cartesian.resolution(radar.range_mode)
    metadata = {}
    with tempfile.TemporaryDirectory() as tmp:
        panels = []
        for s in previews:
            panels.append((f"{s.timestamp_us}: weak labels", overlay(s.image, s.labels)))
            if s.hand_labels is not None:
                panels.append(("hand labels", overlay(s.image, s.hand_labels)))
        grid = image_grid_png(panels, Path(tmp) / "labels.png", columns=2 if previews[0].hand_labels is not None else 3)
        metadata["labelled_scans"] = MetadataValue.md(png_markdown(grid, "scans with weak labels"))
        if previews[0].hand_labels is not None:
            quality = _quality_table(labelled.stats, turning_deg)
            metadata["label_quality"] = table_metadata(quality)
            for key, value in quality.iloc[0].items():
                if key not in ("scans", "image"):
                    metadata[key] = round(float(value), 4)
            picture = Path(tmp) / "compensation.png"
            before_after = _compensation_picture(*labelled.most_turning, radar.range_resolution_m, resolution, picture)
            metadata["motion_compensation"] = MetadataValue.md(png_markdown(before_after, "before and after motion compensation"))
    return metadata


def _scan_stats(s: LabelledScan) -> dict:
    stats = {"timestamp": s.timestamp_us, "labelled": int((s.labels != UNKNOWN).sum()), "route": int((s.labels == ROUTE).sum())}
    stats.update({"turn_deg": s.sweep_turn_deg, "travel_m": s.sweep_travel_m, **s.quality})
    stats.update({f"raw_{k}": v for k, v in s.quality_without_compensation.items()})
    return stats


def _compensation_picture(scan: RadarScan, after: LabelledScan, range_resolution: float, resolution: float, path: Path) -> Path:
    """A scan without and with motion compensation, the true route edges drawn on both."""
    before = np.clip(np.round(scan_to_cartesian(scan, range_resolution, after.image.shape[0], resolution)), 0, 255)
    edges = _truth_edges(after.hand_labels)
    return image_grid_png(
        [
            (
                f"not compensated (turn {after.sweep_turn_deg:.1f} deg, {after.sweep_travel_m:.2f} m in the sweep)",
                _with_edges(before.astype(np.uint8), edges),
            ),
            ("motion-compensated", _with_edges(after.image, edges)),
        ],
        path,
        columns=2,
        size=4.5,
    )


def _schema_check(folder: Path, scans: int) -> AssetCheckResult:
    dataset = shard_dataset(folder)
    rows = dataset.count_rows()
    largest = max(p.stat().st_size for p in source(folder).glob("*.parquet"))
    same = dataset.schema.remove_metadata().equals(SCHEMA)
    return AssetCheckResult(
        check_name="shard_schema",
        passed=same and rows == scans and largest <= MAX_SHARD_BYTES,
        metadata={"schema_matches": same, "rows": rows, "scans": scans, "largest_file_bytes": largest},
    )


RADAR_ASSETS = [labelled_radar_shards]
