"""The curriculum's stages as their own process, single or under `torchrun` (DistributedDataParallel), for Dagster Pipes.

    torchrun --nproc_per_node N -m keepoff_dagster.segmentation.distributed SPEC.json

SPEC names the shard folders and which of their labels to train on (audio or hand), the
curriculum (`dataclasses.asdict` of a CurriculumConfig) and its preset's name, the stages (e.g.
["stage1"]), the seed, the device, a checkpoint folder and where rank 0 writes the model
artifact. Every rank calls the one training entry point (`curriculum.train_curriculum`) with its
rank, local rank and world size from torchrun's environment, on its own GPU (`set_device(LOCAL_RANK)`)
or the CPU: the ranks share each global batch of N times the stage's batch (gloo on the CPU, NCCL
on GPUs) and take the steps one process would take on it (`parallel`). Rank 0 alone saves
checkpoints, the model and the history, and logs; at the end every rank's weights are compared and
a disagreement is an error. Launched by Dagster (Pipes), rank 0 reports progress and metadata;
killed and started again with the same SPEC, it resumes from its checkpoints.
"""

from __future__ import annotations

import io
import json
import os
import sys
from pathlib import Path

import torch
import torch.distributed as dist

from keepoff_dagster.formats.files import source, write_bytes_atomic, write_text_atomic
from keepoff_dagster.segmentation.config import curriculum_from_dict
from keepoff_dagster.segmentation.curriculum import train_curriculum
from keepoff_dagster.segmentation.data import load_scans, normalise
from keepoff_dagster.segmentation.parallel import world_from_environment
from keepoff_dagster.segmentation.unet import weights_digest


def train_from_spec(spec: dict, say=print) -> dict:
    """Train the spec's stages; every rank returns the history, rank 0 also writes the artifact and the history."""
    place = world_from_environment(spec.get("device", "cpu"))
    rank, world, device = place.rank, place.size, place.device
    if world > 1:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    try:
        stages = tuple(spec["stages"])
        config = curriculum_from_dict(spec["curriculum"])
        scans = load_scans([Path(f) for f in spec["folders"]], config.train_width)
        labels = scans.hand_labels if spec.get("labels", "audio") == "hand" else scans.labels
        if labels is None:
            raise ValueError(f"{spec['folders']}: no hand-labelled masks to train on")
        torch.set_num_threads(max(1, int(spec.get("threads", os.cpu_count() or 1)) // world))
        total = sum(getattr(config, stage).iterations for stage in stages)

        def on_log(step: int, row: dict) -> None:
            if rank == 0:
                say(f"{'+'.join(stages)}: iteration {step}/{total}, loss {row['loss']:.4f}, IoU {row['label_iou']:.3f}")

        artifact, history, _ = train_curriculum(
            config,
            stages,
            normalise(scans.images),
            labels,
            preset=spec["preset"],
            seed=int(spec["seed"]),
            device=device,
            groups=list(scans.range_modes),
            checkpoints=source(spec["checkpoints"]) if spec.get("checkpoints") else None,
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
            out = Path(spec["out"])
            buffer = io.BytesIO()
            torch.save(artifact, buffer)
            write_bytes_atomic(out, buffer.getvalue())
            write_text_atomic(out.with_suffix(".history.json"), json.dumps(history))
            write_text_atomic(out.with_suffix(".ranks.json"), json.dumps({"ranks": world, "weights_sha256": digests}))
        return {"history": history, "ranks": world, "rank": rank}
    finally:
        if world > 1:
            dist.destroy_process_group()


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    spec = json.loads(Path(args[0]).read_text())
    from dagster_pipes import DAGSTER_PIPES_CONTEXT_ENV_VAR, open_dagster_pipes

    if DAGSTER_PIPES_CONTEXT_ENV_VAR in os.environ and int(os.environ.get("RANK", "0")) == 0:  # launched by Dagster
        with open_dagster_pipes() as pipes:
            last = train_from_spec(spec, pipes.log.info)["history"][-1]
            pipes.report_asset_materialization(
                metadata={
                    "ranks": int(os.environ.get("WORLD_SIZE", "1")),
                    "final_loss": last["loss"],
                    "final_label_iou": last["label_iou"],
                }
            )
    else:
        train_from_spec(spec, lambda line: print(line, flush=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
