"""The one training entry point resumes from its checkpoints: killed and started again, it ends with the same weights."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import labelled_shards
from upath import UPath

from keepoff_dagster.presets import curriculum
from keepoff_dagster.segmentation.config import curriculum_from_dict
from keepoff_dagster.segmentation.curriculum import train_curriculum
from keepoff_dagster.segmentation.distributed import TrainingSpec, train_from_spec

BIN = Path(sys.executable).parent


class StoppedError(Exception):
    """Stands for the process dying: raised from the log callback at a log point, before that step's checkpoint."""


def scans(n: int = 4, width: int = 64) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    images = rng.normal(size=(n, width, width)).astype(np.float32)
    labels = np.full((n, width, width), 255, np.uint8)
    labels[:, 28:36, 8:56] = 1
    labels[:, 8:14, 8:56] = 0
    return images, labels


def weights(artifact: dict) -> dict[str, torch.Tensor]:
    return artifact["state_dict"]


def same_weights(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize(
    ("stages", "stop_at", "where"),
    [(("stage1",), 20, "disk"), (("stage1", "stage2"), 50, "disk"), (("stage1",), 20, "object store")],
    ids=["within stage 1", "within stage 2 of two", "within stage 1, checkpoints on an object store"],
)
def test_an_interrupted_run_resumes_to_the_same_weights(
    tmp_path: Path, stages: tuple[str, ...], stop_at: int, where: str
) -> None:
    if where != "disk":  # as a lake on s3:// keeps them (memory:// stands in for the bucket)
        tmp_path = UPath(f"memory://checkpoints-{tmp_path.name}")
    config = curriculum("tiny")
    images, labels = scans()
    options = {"preset": "tiny", "seed": 3, "groups": ["short"] * len(images)}
    whole, history, _ = train_curriculum(config, stages, images, labels, **options)

    def interrupt(step: int, row: dict) -> None:
        if step == stop_at:
            raise StoppedError

    with pytest.raises(StoppedError):
        train_curriculum(config, stages, images, labels, checkpoints=tmp_path, on_log=interrupt, **options)
    assert list(tmp_path.glob("*.pt"))  # the state it stopped in
    resumed, resumed_history, _ = train_curriculum(config, stages, images, labels, checkpoints=tmp_path, **options)
    assert same_weights(weights(whole), weights(resumed))
    assert resumed_history == history


def test_a_checkpoint_of_other_inputs_is_not_resumed(tmp_path: Path) -> None:
    config = curriculum("tiny")
    images, labels = scans()
    options = {"preset": "tiny", "seed": 3, "checkpoints": tmp_path}
    train_curriculum(config, ("stage1",), images, labels, **options)  # leaves its final checkpoint
    other = labels.copy()
    other[:, 40:44, 8:56] = 0
    fresh, *_ = train_curriculum(config, ("stage1",), images, other, preset="tiny", seed=3)
    again, *_ = train_curriculum(config, ("stage1",), images, other, **options)
    assert same_weights(weights(fresh), weights(again))


def test_the_curriculum_travels_as_json() -> None:
    for name in ("tiny", "demo", "paper"):
        config = curriculum(name)
        assert curriculum_from_dict(json.loads(json.dumps(asdict(config)))) == config


# About 6 s of training on a free core (50 ms an iteration): the kill, 0.3 s after the first checkpoint, lands a tenth of
# the way in, and the two processes' time is mostly their training's.
ITERATIONS = 120


def spec_for(tmp_path: Path, name: str, checkpoints: Path | None) -> Path:
    config = replace(curriculum("tiny"), stage1=replace(curriculum("tiny").stage1, iterations=ITERATIONS, log_every=5))
    spec = TrainingSpec(
        folders=(str(tmp_path / "shards"),),
        curriculum=config,
        preset="tiny",
        stages=("stage1",),
        out=str(tmp_path / f"{name}.pt"),
        threads=1,
        checkpoints=str(checkpoints) if checkpoints else "",
    )
    return spec.write(tmp_path / f"{name}.json")


def train_process(spec: Path) -> subprocess.Popen:
    command = [str(BIN / "python"), "-m", "keepoff_dagster.training_process", str(spec)]
    return subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def test_killed_and_started_again_the_training_process_ends_with_the_same_weights(tmp_path: Path) -> None:
    """A real kill (SIGKILL, mid-run) of `python -m keepoff_dagster.training_process`, then the same spec again."""
    labelled_shards(tmp_path / "shards")
    checkpoints = tmp_path / "checkpoints"
    killed = train_process(spec_for(tmp_path, "resumed", checkpoints))
    checkpoint = checkpoints / "0-stage1.pt"  # rank 0 alone saves, every rank resumes from it
    deadline = time.monotonic() + 240
    while not checkpoint.exists() and killed.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)  # a few more checkpoints, so the kill may land mid-write (the writes are atomic)
    killed.send_signal(signal.SIGKILL)
    killed.wait(timeout=60)
    assert killed.returncode == -signal.SIGKILL, killed.stderr.read()[-2000:]
    state = torch.load(checkpoint, weights_only=True)
    assert 0 < state["step"] < ITERATIONS and not (tmp_path / "resumed.pt").exists()  # killed mid-run, before the end
    again = train_process(spec_for(tmp_path, "resumed", checkpoints))
    assert again.wait(timeout=600) == 0, again.stderr.read()[-2000:]
    train_from_spec(TrainingSpec.read(spec_for(tmp_path, "whole", None)), lambda _: None)  # uninterrupted: in this process
    resumed, uninterrupted = (torch.load(tmp_path / f"{n}.pt", weights_only=True) for n in ("resumed", "whole"))
    assert same_weights(weights(resumed), weights(uninterrupted))
    history = json.loads((tmp_path / "resumed.history.json").read_text())
    assert history == json.loads((tmp_path / "whole.history.json").read_text())
