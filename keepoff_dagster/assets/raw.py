"""Raw group: what recordings the data lake's raw area holds."""

import pandas as pd
from dagster import AssetExecutionContext, MetadataValue, Output, asset

from keepoff_dagster.formats import discover_recordings
from keepoff_dagster.resources import DataLake


@asset(group_name="raw", code_version="1", kinds={"parquet"})
def recording_catalogue(context: AssetExecutionContext, lake: DataLake) -> Output[pd.DataFrame]:
    """Terrain audio sessions and recording sequences found under `raw/` (headers only, no bulk reads)."""
    raw = lake.local_path("raw")
    catalogue = discover_recordings(raw)
    sessions = catalogue[catalogue["kind"] == "terrain_session"]
    sequences = catalogue[catalogue["kind"] == "sequence"]
    context.log.info(f"{raw}: {len(sessions)} terrain sessions, {len(sequences)} sequences")
    summary = catalogue.drop(columns="path").to_markdown(index=False) if len(catalogue) else "_the raw area is empty_"
    return Output(
        catalogue,
        metadata={
            "raw_area": MetadataValue.path(str(raw)),
            "terrain_sessions": len(sessions),
            "sequences": len(sequences),
            "scans": int(sequences["num_scans"].sum()) if len(sequences) else 0,
            "terrain_audio_minutes": round(float(sessions["duration_s"].sum()) / 60, 2),
            "catalogue": MetadataValue.md(summary),
        },
    )
