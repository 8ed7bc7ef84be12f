"""Partitions: one dynamic partition per recording sequence (added by the catalogue, and by the sensor)."""

import pandas as pd
from dagster import DynamicPartitionsDefinition
from upath import UPath

from keepoff_dagster.formats import Sequence
from keepoff_dagster.formats.catalogue import SPLITS
from keepoff_dagster.formats.files import source
from keepoff_dagster.radar.shards import shard_split

sequence_partitions = DynamicPartitionsDefinition(name="sequence")


def sequences_of(recording_catalogue: pd.DataFrame, split: str) -> list[str]:
    """The catalogued sequences of a split (train or test), sorted."""
    rows = recording_catalogue[(recording_catalogue["kind"] == "sequence") & (recording_catalogue["split"] == split)]
    return sorted(rows["recording_id"])


def of_split(labelled_radar_shards: dict[str, UPath], split: str) -> dict[str, UPath]:
    """The labelled shard folders (a sequence partition each) of a split's sequences, in sequence order (an error if
    there are none): the split is the one the shards record."""
    chosen = {key: labelled_radar_shards[key] for key in sorted(labelled_radar_shards)}
    chosen = {key: folder for key, folder in chosen.items() if shard_split(folder) == split}
    if not chosen:
        raise FileNotFoundError(f"no labelled radar shards of the {split} split among {sorted(labelled_radar_shards)}")
    return chosen


def catalogued_sequence(recording_catalogue: pd.DataFrame, sequence_id: str) -> Sequence:
    """The sequence folder a partition key names, as the recording catalogue found it.

    A sequence newer than the catalogue (the sensor launches its run beside a catalogue refresh)
    is looked for beside the catalogued ones, under raw/{train,test}/.
    """
    sequences = recording_catalogue[recording_catalogue["kind"] == "sequence"]
    row = sequences[sequences["recording_id"] == sequence_id]
    if not row.empty:
        return Sequence(row["path"].iloc[0])
    raw_roots = {source(p).parent.parent for p in sequences["path"]}
    for candidate in (root / split / sequence_id for root in raw_roots for split in SPLITS):
        if (candidate / "sequence.json").is_file():
            return Sequence(candidate)
    raise ValueError(f"sequence {sequence_id} is neither in the recording catalogue nor beside its sequences")
