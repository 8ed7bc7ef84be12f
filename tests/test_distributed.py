"""The training entry point under torchrun (2 ranks, gloo on the CPU) gives a model of the same shape as one process."""

import json
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import torch
from conftest import labelled_shards

from keepoff_dagster.presets import curriculum

BIN = Path(sys.executable).parent


def train(tmp_path: Path, command: list[str], name: str) -> dict:
    spec = {
        "folders": [str(tmp_path / "shards")],
        "labels": "audio",
        "preset": "tiny",
        "curriculum": asdict(curriculum("tiny", stage1=6)),
        "stages": ["stage1"],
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
    labelled_shards(tmp_path / "shards")
    single = train(tmp_path, [str(BIN / "python")], "single")
    ranks = train(tmp_path, [str(BIN / "torchrun"), "--standalone", "--nproc_per_node=2"], "ddp")
    assert single["config"]["ranks"] == 1 and ranks["config"]["ranks"] == 2
    assert {k: v.shape for k, v in single["state_dict"].items()} == {k: v.shape for k, v in ranks["state_dict"].items()}
    assert json.loads((tmp_path / "ddp.history.json").read_text())[-1]["step"] == 6
