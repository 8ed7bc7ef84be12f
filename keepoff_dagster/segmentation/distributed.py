"""One training stage as its own process, single or under `torchrun` (DistributedDataParallel), for Dagster Pipes.

    torchrun --nproc_per_node N -m keepoff_dagster.segmentation.distributed SPEC.json

SPEC names the shard folders, the preset, the stage (stage1 or baseline: the audio labels),
the seed, the device and where rank 0 writes the model artifact. Each rank draws its own
crops (seed + rank); DDP averages the gradients (gloo on the CPU, NCCL on GPUs), so N ranks
train on N times the batch. Launched by Dagster (Pipes), rank 0 reports progress and metadata.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from keepoff_dagster.segmentation.data import load_scans, normalise
from keepoff_dagster.segmentation.presets import curriculum
from keepoff_dagster.segmentation.training import new_model, train_stage
from keepoff_dagster.segmentation.unet import to_artifact


def train_from_spec(spec: dict, say=print) -> dict:
    """Train one stage from a spec; every rank returns the history, rank 0 also writes the artifact."""
    rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    device = torch.device(spec.get("device", "cpu"))
    if world > 1:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    try:
        config = curriculum(spec["preset"], **{spec["stage"]: int(spec.get("iterations", 0))})
        stage = getattr(config, spec["stage"])
        scans = load_scans([Path(f) for f in spec["folders"]], config.train_width)
        model = new_model(config.unet, int(spec["seed"]))
        net = DistributedDataParallel(model) if world > 1 else model
        torch.set_num_threads(max(1, int(spec.get("threads", os.cpu_count() or 1)) // world))

        def on_log(step: int, row: dict) -> None:
            if rank == 0:
                say(f"{spec['stage']}: iteration {step}/{stage.iterations}, loss {row['loss']:.4f}, IoU {row['label_iou']:.3f}")

        history = train_stage(
            net, normalise(scans.images), scans.labels, stage, int(spec["seed"]) + rank, on_log, device, list(scans.range_modes)
        )
        if rank == 0:
            artifact = to_artifact(model, {"train_width": config.train_width, "preset": spec["preset"], "ranks": world})
            out = Path(spec["out"])
            tmp = out.with_name(f".{out.name}.tmp")
            torch.save(artifact, tmp)
            os.replace(tmp, out)
            out.with_suffix(".history.json").write_text(json.dumps(history))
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
