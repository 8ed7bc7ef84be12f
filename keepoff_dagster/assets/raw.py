"""Raw group: the simulated recordings (when a simulator preset is chosen) and the catalogue of the raw area."""

from collections.abc import Iterator

import pandas as pd
from dagster import (
    AssetCheckResult,
    AssetCheckSeverity,
    AssetCheckSpec,
    AssetExecutionContext,
    Config,
    MaterializeResult,
    MetadataValue,
    Output,
)
from pydantic import Field

from keepoff_dagster import presets
from keepoff_dagster.assets.partitions import sequence_partitions
from keepoff_dagster.assets.versions import versioned_asset
from keepoff_dagster.formats import discover_recordings
from keepoff_dagster.resources import Compute, DataLake
from keepoff_dagster.resources.compute import HOW_NOT_WHAT, SETTINGS_READ
from keepoff_dagster.resources.lake import RAW
from keepoff_dagster.resources.tables import table_metadata
from keepoff_dagster.sim.config import parse_override
from keepoff_dagster.viz import png_markdown


class SimulationSettings(Config):
    """Which simulated dataset to write into `raw/`; every preset field can be overridden."""

    enabled: bool = Field(True, description="False leaves raw/ to real recordings put there by hand.")
    preset: str = Field(
        "", description=f"one of {', '.join(presets.NAMES)}; empty: the preset of the compute resource (compute.training_preset)"
    )
    seed: int = Field(0, ge=0, lt=2**32, description="the park and drives drawn (what NumPy takes as a seed)")
    overrides: list[str] = Field(default_factory=list, description="section.field=value, e.g. radar.gravel_db=-3")
    workers: int = Field(
        2, description="parallel simulation processes (the files are the same whatever the count)", json_schema_extra=HOW_NOT_WHAT
    )


@versioned_asset(
    group_name="raw", code_version="sim-3", kinds={"python"}, metadata={SETTINGS_READ: ["compute.training_preset"]}
)  # 3: test drives start by a never-driven path
def simulated_recordings(
    context: AssetExecutionContext, config: SimulationSettings, lake: DataLake, compute: Compute
) -> MaterializeResult:
    """Terrain audio sessions and train/test sequences of the simulated park, in the real sensor formats."""
    from keepoff_dagster.sim.dataset import simulate, worker_processes  # scipy.signal and more: loaded where the park is made
    from keepoff_dagster.sim.preview import write_preview

    raw_area = MetadataValue.path(str(lake.readable(RAW)))  # where readers find it: the lake, not the write cache
    if not config.enabled:
        context.log.info(f"simulation disabled: {raw_area.value} is left as it is")
        return MaterializeResult(metadata={"raw_area": raw_area, "simulated": False})
    raw = lake.local_path(RAW)
    name = config.preset or compute.training_preset
    if name != compute.training_preset:
        context.log.warning(f"simulating preset {name} while compute.training_preset is {compute.training_preset}")
    sim_config = presets.simulation(name, dict(parse_override(item) for item in config.overrides))
    context.log.info(f"simulating preset {name} (seed {config.seed}) into {raw}")
    workers, capped = worker_processes(sim_config, config.workers)
    if capped:
        context.log.info(f"{workers} worker processes ({capped})")
    results = simulate(sim_config, raw, seed=config.seed, workers=workers, force=True)  # raw/ is this asset's own
    sequences = pd.DataFrame([r for r in results if "sequence_id" in r])
    preview = png_markdown(write_preview(raw, raw / "preview.png", sim_config.cartesian), "preview of the simulated park")
    lake.publish(RAW)  # a remote lake gets what was written into the cache
    return MaterializeResult(
        metadata={
            "raw_area": raw_area,
            "simulated": True,
            "preset": name,
            "seed": config.seed,
            "terrain_sessions": len(results) - len(sequences),
            "sequences": table_metadata(sequences, digits=2),
            "scans": int(sequences["scans"].sum()),
            "preview": MetadataValue.md(preview),
        }
    )


READABLE_CHECK = "every_recording_is_readable"


@versioned_asset(
    group_name="raw",
    code_version="2",
    kinds={"parquet"},
    deps=[simulated_recordings],
    check_specs=[
        AssetCheckSpec(
            READABLE_CHECK,
            asset="recording_catalogue",
            description="Every folder and session of raw/ could be catalogued; the ones that could not are named.",
        )
    ],
)
def recording_catalogue(context: AssetExecutionContext, lake: DataLake) -> Iterator[Output[pd.DataFrame] | AssetCheckResult]:
    """Terrain audio sessions and recording sequences found under `raw/` (headers only, no bulk reads).

    A recording that cannot be read is left out and named, and fails only this asset's own
    check, so the good sequences are still registered and processed.
    """
    raw = lake.readable(RAW)  # read through fsspec where the lake is remote, headers only
    catalogue, skipped = discover_recordings(raw)
    sessions = catalogue[catalogue["kind"] == "terrain_session"]
    sequences = catalogue[catalogue["kind"] == "sequence"]
    context.log.info(f"{raw}: {len(sessions)} terrain sessions, {len(sequences)} sequences")
    for row in skipped.itertuples():
        context.log.warning(f"skipped {row.path}: {row.problem}")
    known = set(context.instance.get_dynamic_partitions(sequence_partitions.name))
    new = [key for key in sequences["recording_id"] if key not in known]
    if new:
        context.instance.add_dynamic_partitions(sequence_partitions.name, new)
        context.log.info(f"added sequence partitions: {', '.join(new)}")
    yield Output(
        catalogue,
        metadata={
            "raw_area": MetadataValue.path(str(raw)),
            "terrain_sessions": len(sessions),
            "sequences": len(sequences),
            "scans": int(sequences["num_scans"].sum()) if len(sequences) else 0,
            "terrain_audio_minutes": round(float(sessions["duration_s"].sum()) / 60, 2),
            "catalogue": table_metadata(catalogue.drop(columns="path")),
            "skipped": len(skipped),
            "skipped_recordings": table_metadata(skipped),
        },
    )
    yield AssetCheckResult(
        check_name=READABLE_CHECK,
        passed=skipped.empty,
        severity=AssetCheckSeverity.ERROR,
        description="; ".join(f"{row.path}: {row.problem}" for row in skipped.itertuples()) or "every recording was catalogued",
        metadata={"skipped": len(skipped)},
    )
