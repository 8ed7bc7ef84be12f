"""The one way a route U-Net is trained: a curriculum's stages in order, resumable from checkpoints.

In process (the assets, the research scripts) and under torchrun (`segmentation.distributed`, one call a
rank) alike. A stage saves the model, the optimiser, the learning-rate schedule, its crop sampler's
random state and its step at its log points, so an interrupted run (the paper preset's 20 000
iterations on a GPU) resumes where it stopped and ends with the weights an uninterrupted run has.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from keepoff_dagster.formats.sequence import RANGE_MODES
from keepoff_dagster.segmentation.config import CurriculumConfig
from keepoff_dagster.segmentation.decision import ShareCuts
from keepoff_dagster.segmentation.parallel import World, distribute
from keepoff_dagster.segmentation.runtime import for_scans
from keepoff_dagster.segmentation.training import Checkpoint, new_model, predict, train_stage
from keepoff_dagster.segmentation.unet import from_artifact, to_artifact

STAGES = ("stage1", "stage2", "baseline")
CUT_BATCH = 64  # training scans predicted at a time for the stored cut (ShareCuts counts them)


class Trained(NamedTuple):
    """A curriculum's result: the model artifact (the weight average, with its route cuts), the history, and the
    last iterate's artifact (no cuts: they are the average's)."""

    artifact: dict
    history: list[dict[str, float]]
    last_iterate: dict


def fingerprint(config: CurriculumConfig, stages: Sequence[str], images: np.ndarray, labels: np.ndarray, seed: int) -> str:
    """A digest of what a training run depends on: the curriculum, the stages, the seed, the scans and their labels."""
    digest = hashlib.sha1(json.dumps([asdict(config), list(stages), seed], sort_keys=True, default=str).encode())
    for array in (images, labels):
        digest.update(str(array.shape).encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def train_curriculum(
    config: CurriculumConfig,
    stages: Sequence[str],
    images: np.ndarray,
    labels: np.ndarray,
    *,
    preset: str,
    seed: int,
    device: torch.device | str = "cpu",
    groups: list[str] | None = None,
    start: dict | None = None,
    checkpoints: Path | None = None,
    on_log: Callable[[int, dict[str, float]], None] | None = None,
    rank: int = 0,
    world: int = 1,
) -> Trained:
    """Train the stages named (e.g. ("stage1",) or ("stage1", "stage2")) on normalised images and labels [n, W, W].

    From `start` (a model artifact) or a new U-Net seeded by `seed`; in a torchrun world (`rank` of
    `world`, on `device`, the rank's own GPU) every rank trains on its share of each global batch of
    `world` times the stage's batch size, with batch norm and the loss over that global batch, so N
    ranks take the steps one process would take on the global batch (`parallel`). With
    `checkpoints`, a folder, each stage resumes from its checkpoint there. Returns the model artifact
    (each stage ends on its weight average, which the next stage starts from), the logged history,
    `on_log(step, row)` called as it goes, the steps counted across stages, and the last stage's
    last iterate as an artifact too (what the average is measured against). The artifact stores its decision
    (`decision`): per range mode of `groups` (without them, one cut for every mode), the cut that calls
    `config.route_share` of the training scans' disc route, seen over the curriculum's views.
    """
    unknown = [name for name in stages if name not in STAGES]
    if unknown:
        raise ValueError(f"unknown training stages {unknown}; choose from {STAGES}")
    model = from_artifact(start)[0] if start else new_model(config.unet, seed)
    device = torch.device(device)
    net = distribute(model, World(rank, device.index or 0, world, device))  # placed, then wrapped (a world > 1)
    key = fingerprint(config, stages, images, labels, seed) if checkpoints else ""
    history: list[dict[str, float]] = []
    done = 0
    for number, name in enumerate(stages):
        stage = getattr(config, name)
        checkpoint = Checkpoint(checkpoints / f"{number}-{name}.pt", key) if checkpoints else None  # rank 0's

        def log(step: int, row: dict[str, float], done: int = done) -> None:
            if on_log:
                on_log(done + step, {**row, "step": done + step})

        rows, last = train_stage(
            net,
            images,
            labels,
            stage,
            seed,
            log,
            device,
            groups,
            checkpoint=checkpoint,
            rank=rank,
            world=world,
        )
        history += [{**row, "step": done + row["step"]} for row in rows]
        done += stage.iterations
    model.to(memory_format=torch.contiguous_format)  # trained channels-last on the CPU; stored and scored as built
    modes = list(groups) if groups is not None else [RANGE_MODES[0]] * len(images)
    counter = ShareCuts(config.route_share)
    scoring = for_scans(model, device, *images.shape[-2:], pixels=images.size * config.views)  # all the chunks' work
    for start in range(0, len(images), CUT_BATCH):  # predict leaves the model on the CPU
        chunk = slice(start, start + CUT_BATCH)
        counter.add(predict(scoring, images[chunk], device=device, views=config.views), modes[chunk])
    cuts = counter.cuts()
    if groups is None:
        cuts = dict.fromkeys(RANGE_MODES, cuts[RANGE_MODES[0]])
    geometry = {"train_width": config.train_width, "preset": preset, "ranks": world, "views": config.views}
    artifact = to_artifact(model, geometry)
    last_iterate = {**artifact, "state_dict": last}
    return Trained({**artifact, "config": {**artifact["config"], "route_cuts": cuts}}, history, last_iterate)
