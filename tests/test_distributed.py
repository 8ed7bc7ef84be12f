"""The training entry point under torchrun (2 ranks, gloo on the CPU) gives a model of the same shape as one process."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from keepoff_dagster.radar.scans import LabelledScan
from keepoff_dagster.radar.shards import ShardWriter, shard_row

BIN = Path(sys.executable).parent


def write_shards(folder: Path) -> None:
    rng = np.random.default_rng(0)
    with ShardWriter(folder) as writer:
        for k in range(4):
            image = rng.integers(0, 255, (128, 128), dtype=np.uint8)
            labels = np.full((128, 128), 255, np.uint8)
            labels[60:68, 20:100] = 1
            labels[20:28, 20:100] = 0
            scan = LabelledScan(k, (0.0, 0.0, 0.0), 0.5, image, labels, None, None, {}, {}, 0.0, 0.0)
            writer.add(shard_row(scan, "seq", "short", 0.0438, 0.2))


def train(tmp_path: Path, command: list[str], name: str) -> dict:
    spec = {
        "folders": [str(tmp_path / "shards")],
        "preset": "tiny",
        "stage": "stage1",
        "iterations": 6,
        "seed": 0,
        "threads": 2,
        "out": str(tmp_path / f"{name}.pt"),
    }
    (tmp_path / f"{name}.json").write_text(json.dumps(spec))
    done = subprocess.run(
        [*command, "-m", "keepoff_dagster.segmentation.distributed", str(tmp_path / f"{name}.json")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return torch.load(tmp_path / f"{name}.pt", weights_only=True)


def test_torchrun_two_ranks_matches_one_process_in_shape(tmp_path: Path) -> None:
    write_shards(tmp_path / "shards")
    single = train(tmp_path, [str(BIN / "python")], "single")
    ranks = train(tmp_path, [str(BIN / "torchrun"), "--standalone", "--nproc_per_node=2"], "ddp")
    assert single["config"]["ranks"] == 1 and ranks["config"]["ranks"] == 2
    assert {k: v.shape for k, v in single["state_dict"].items()} == {k: v.shape for k, v in ranks["state_dict"].items()}
    assert json.loads((tmp_path / "ddp.history.json").read_text())[-1]["step"] == 6
