"""Data-parallel training under torchrun (2 ranks, gloo on the CPU): a step on a global batch is one process's step on it,
and the ranks end with identical weights."""

import json
import subprocess
import sys
from pathlib import Path

import ddp_step
import pytest
import torch
from conftest import labelled_shards

from keepoff_dagster.presets import curriculum
from keepoff_dagster.segmentation.distributed import TrainingSpec, train_from_spec
from keepoff_dagster.segmentation.parallel import world_from_environment
from keepoff_dagster.segmentation.unet import weights_digest

BIN = Path(sys.executable).parent


def train(tmp_path: Path, command: list[str] | None, name: str) -> dict:
    """Stage 1 of the tiny curriculum from a spec: under `command` (torchrun), or in this process when None."""
    spec = TrainingSpec(
        folders=(str(tmp_path / "shards"),),
        curriculum=curriculum("tiny", stage1=6),
        preset="tiny",
        stages=("stage1",),
        out=str(tmp_path / f"{name}.pt"),
        threads=1,  # one a rank, as every test process has
    )
    spec.write(tmp_path / f"{name}.json")
    if command is None:
        train_from_spec(spec, say=lambda _: None)
        return torch.load(tmp_path / f"{name}.pt", weights_only=True)
    done = subprocess.run(
        [*command, "-m", "keepoff_dagster.training_process", str(tmp_path / f"{name}.json")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return torch.load(tmp_path / f"{name}.pt", weights_only=True)


TORCHRUN = [str(BIN / "torchrun"), "--standalone", "--nproc_per_node=2"]


def test_torchrun_two_ranks_end_with_identical_weights_and_rank_zero_writes_the_model(tmp_path: Path) -> None:
    labelled_shards(tmp_path / "shards")
    single = train(tmp_path, None, "single")
    ranks = train(tmp_path, TORCHRUN, "ddp")
    assert single["config"]["ranks"] == 1 and ranks["config"]["ranks"] == 2
    assert {k: v.shape for k, v in single["state_dict"].items()} == {k: v.shape for k, v in ranks["state_dict"].items()}
    assert json.loads((tmp_path / "ddp.history.json").read_text())[-1]["step"] == 6
    digests = json.loads((tmp_path / "ddp.ranks.json").read_text())["weights_sha256"]  # every rank's, gathered by rank 0
    assert len(digests) == 2 and digests[0] == digests[1] == weights_digest(ranks["state_dict"])


def test_one_step_of_two_ranks_on_a_global_batch_is_one_process_step_on_it(tmp_path: Path) -> None:
    """Sharded sampler, batch norm over the global batch, losses over global counts: gradients and statistics alike."""
    done = subprocess.run(
        [*TORCHRUN, str(Path(__file__).with_name("ddp_step.py")), str(tmp_path)], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-3000:]
    single = ddp_step.step(0, 1, torch.device("cpu"))
    for rank in (0, 1):
        ranked = torch.load(tmp_path / f"rank{rank}.pt", weights_only=True)
        for loss, values in single.items():
            for name, value in values.items():
                torch.testing.assert_close(ranked[loss][name], value, rtol=1e-4, atol=1e-6, msg=f"{loss} {name} rank {rank}")


def test_the_world_comes_from_the_environment(monkeypatch) -> None:
    monkeypatch.setenv("RANK", "3")
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "4")
    assert world_from_environment("cpu") == (3, 1, 4, torch.device("cpu"))
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="no CUDA device"):
            world_from_environment("cuda")
