"""What the experiment scripts read from a data lake: its park (the labelled shards, split as they record) and its
trained route models with their stored cuts. One place, so every script names and loads a lake alike."""

from __future__ import annotations

import json
from pathlib import Path

from study import Park, load_park, shards_by_split

from keepoff_dagster.resources.lake import DataLake
from keepoff_dagster.segmentation.data import ScanSet, load_scans
from keepoff_dagster.segmentation.evaluation import with_route_cuts
from keepoff_dagster.segmentation.unet import load_artifact
from keepoff_dagster.sim.dataset import MARKER


def park_name(lake: Path) -> str:
    """`demo seed 0` from the lake's simulation marker, else the lake's folder name."""
    marker = lake / "raw" / MARKER
    if marker.is_file():
        made = json.loads(marker.read_text())
        return f"{made.get('preset')} seed {made.get('seed')}"
    return lake.name


def lake_park(given: str | Path, train_width: int) -> tuple[DataLake, Park]:
    """The lake at `given` and its park, the training scans at `train_width`; FileNotFoundError without shards."""
    lake = DataLake(root=str(Path(given).resolve()))
    folders = list(lake.partition_folders("labelled_radar_shards").values())
    if not folders:
        raise FileNotFoundError(f"{given}: no labelled_radar_shards (materialise them: make demo)")
    return lake, load_park(park_name(Path(lake.root)), folders, train_width)


def lake_model(lake: DataLake, name: str, park: Park, share: float) -> dict:
    """The lake's model asset `name`, validated, with its stored cuts (fitted on the park's training scans for a model
    saved before it stored them: `evaluation.with_route_cuts`)."""
    return with_route_cuts(load_artifact(lake.asset_file(name, extension=".pt")), park.train, share)


def lake_splits(lake: DataLake, width: int) -> tuple[ScanSet, ScanSet]:
    """The lake's training and test scans, split as their shards record, both at `width` (the probes score at the
    training width; `lake_park` keeps the test scans as stored)."""
    splits = shards_by_split(list(lake.partition_folders("labelled_radar_shards").values()))
    return load_scans(splits["train"], width), load_scans(splits["test"], width)
