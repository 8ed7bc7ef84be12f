"""The curriculum's stages as their own process, single or under `torchrun` (DistributedDataParallel).

    torchrun --nproc_per_node N -m keepoff_dagster.training_process SPEC.json

SPEC (`TrainingSpec`, written as JSON) names the shard folders and which of their labels to train
on (audio or hand), the curriculum and its preset's name, the stages (e.g. ("stage1",)), the seed,
the device, a checkpoint folder and where rank 0 writes the model artifact. Every rank calls the
one training entry point (`curriculum.train_curriculum`) with its rank, local rank and world size
from torchrun's environment, on its own GPU (`set_device(LOCAL_RANK)`) or the CPU: the ranks share
each global batch of N times the stage's batch (gloo on the CPU, NCCL on GPUs) and take the steps
one process would take on it (`parallel`). Rank 0 alone saves checkpoints, the model and the
history; at the end every rank's weights are compared and a disagreement is an error. Killed and
started again with the same SPEC, it resumes from its checkpoints. The process's entry, which
reports to Dagster through Pipes when Dagster launched it, is `keepoff_dagster.training_process`.
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import torch
import torch.distributed as dist

from keepoff_dagster.formats.files import source, write_bytes_atomic, write_text_atomic
from keepoff_dagster.segmentation.config import CurriculumConfig, curriculum_from_dict
from keepoff_dagster.segmentation.curriculum import train_curriculum
from keepoff_dagster.segmentation.data import load_scans, normalise
from keepoff_dagster.segmentation.parallel import world_from_environment
from keepoff_dagster.segmentation.unet import weights_digest


@dataclass(frozen=True)
class TrainingSpec:
    """What a training process trains: handed from the asset that launches it to every rank, as a JSON file."""

    folders: tuple[str, ...]  # the labelled radar shard folders
    curriculum: CurriculumConfig
    preset: str  # the curriculum's preset name (recorded in the artifact)
    stages: tuple[str, ...]  # e.g. ("stage1",)
    out: str  # where rank 0 writes the model artifact (and beside it .history.json, .ranks.json)
    labels: Literal["audio", "hand"] = "audio"
    seed: int = 0
    device: str = "cpu"
    threads: int = os.cpu_count() or 1  # split between the ranks
    checkpoints: str = ""  # a folder to resume from and checkpoint into ("" for none)

    def write(self, path: Path) -> Path:
        path.write_text(json.dumps(asdict(self)))
        return path

    @classmethod
    def read(cls, path: Path) -> TrainingSpec:
        fields = json.loads(Path(path).read_text())
        fields["curriculum"] = curriculum_from_dict(fields["curriculum"])
        return cls(**{**fields, "folders": tuple(fields["folders"]), "stages": tuple(fields["stages"])})


def train_from_spec(spec: TrainingSpec, say=print) -> dict:
    """Train the spec's stages; every rank returns the history, rank 0 also writes the artifact and the history."""
    place = world_from_environment(spec.device)
    rank, world, device = place.rank, place.size, place.device
    if world > 1:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    try:
        config, stages = spec.curriculum, spec.stages
        scans = load_scans([Path(f) for f in spec.folders], config.train_width)
        labels = scans.hand_labels if spec.labels == "hand" else scans.labels
        if labels is None:
            raise ValueError(f"{list(spec.folders)}: no hand-labelled masks to train on")
        torch.set_num_threads(max(1, spec.threads // world))
        total = sum(getattr(config, stage).iterations for stage in stages)

        def on_log(step: int, row: dict) -> None:
            if rank == 0:
                say(f"{'+'.join(stages)}: iteration {step}/{total}, loss {row['loss']:.4f}, IoU {row['label_iou']:.3f}")

        artifact, history, _ = train_curriculum(
            config,
            stages,
            normalise(scans.images),
            labels,
            preset=spec.preset,
            seed=spec.seed,
            device=device,
            groups=list(scans.range_modes),
            checkpoints=source(spec.checkpoints) if spec.checkpoints else None,
            on_log=on_log,
            rank=rank,
            world=world,
        )
        digests = [weights_digest(artifact["state_dict"])] * world
        if world > 1:
            dist.all_gather_object(digests, digests[0])
        if len(set(digests)) > 1:
            raise RuntimeError(f"the {world} ranks ended with different weights: {digests}")
        if rank == 0:
            out = Path(spec.out)
            buffer = io.BytesIO()
            torch.save(artifact, buffer)
            write_bytes_atomic(out, buffer.getvalue())
            write_text_atomic(out.with_suffix(".history.json"), json.dumps(history))
            write_text_atomic(out.with_suffix(".ranks.json"), json.dumps({"ranks": world, "weights_sha256": digests}))
        return {"history": history, "ranks": world, "rank": rank}
    finally:
        if world > 1:
            dist.destroy_process_group()
