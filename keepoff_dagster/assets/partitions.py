"""Partitions: one dynamic partition per recording sequence (added by the catalogue, and by the sensor)."""

import pandas as pd
from dagster import DynamicPartitionsDefinition

from keepoff_dagster.formats import Sequence

sequence_partitions = DynamicPartitionsDefinition(name="sequence")


def catalogued_sequence(recording_catalogue: pd.DataFrame, sequence_id: str) -> Sequence:
    """The sequence folder a partition key names, as the recording catalogue found it."""
    row = recording_catalogue[(recording_catalogue["kind"] == "sequence") & (recording_catalogue["recording_id"] == sequence_id)]
    if row.empty:
        raise ValueError(f"sequence {sequence_id} is not in the recording catalogue")
    return Sequence(row["path"].iloc[0])
