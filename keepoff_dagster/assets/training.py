"""Training group: the two-stage curriculum (stage 1 on crops, pseudo-labels, stage 2 on whole scans) and the baseline."""

import json
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from dagster import AssetExecutionContext, AssetIn, AutomationCondition, Config, MetadataValue, Output
from pydantic import Field
from upath import UPath

from keepoff_dagster import presets
from keepoff_dagster.assets.partitions import of_split, sequence_partitions, sequences_of
from keepoff_dagster.assets.versions import versioned_asset
from keepoff_dagster.resources import Compute, DataLake, MlflowTracking
from keepoff_dagster.resources.lake import CHECKPOINTS
from keepoff_dagster.resources.tables import parquet_metadata, table_metadata
from keepoff_dagster.viz import image_grid_png, overlay, png_markdown, pyplot, save_figure

if TYPE_CHECKING:
    from keepoff_dagster.segmentation.config import CurriculumConfig
    from keepoff_dagster.segmentation.data import ScanSet

PROCESS = "keepoff_dagster.training_process"  # the module torchrun starts a rank of
GPU_POOL = "gpu_training"  # a concurrency pool: its limit (dagster.yaml) is how many trainings share the GPUs
# Where the k8s job executor runs a step a pod: what a training pod asks for (ignored by other executors).
TRAINING_RESOURCES = {
    "dagster-k8s/config": {
        "container_config": {"resources": {"requests": {"cpu": "4", "memory": "16Gi"}, "limits": {"nvidia.com/gpu": "1"}}}
    }
}
# What the three trained-model assets share: the GPU pool and pod, the group, storage and kinds.
TRAINED_MODEL = {
    "pool": GPU_POOL,
    "op_tags": TRAINING_RESOURCES,
    "group_name": "training",
    "code_version": "8",  # 6: logged as an MLflow model too; 7: the weight average (EMA) is the model; 8: its cut
    "io_manager_key": "model_io_manager",
    "kinds": {"pytorch", "mlflow"},
}


class StageSettings(Config):
    iterations: int = Field(0, description="0: the training preset's number (compute.training_preset)")


def history_png(histories: dict[str, list[dict]], path: Path) -> Path:
    """Loss and label IoU against training step, a line per stage."""
    fig, axes = pyplot().subplots(1, 2, figsize=(8, 3))
    for name, history in histories.items():
        steps = [h["step"] for h in history]
        axes[0].plot(steps, [h["loss"] for h in history], label=name)
        axes[1].plot(steps, [h["label_iou"] for h in history], label=name)
    axes[0].set_ylabel("masked loss")
    axes[1].set_ylabel("route IoU on its labels")
    for ax in axes:
        ax.set_xlabel("iteration")
        ax.legend(fontsize=8)
    return save_figure(fig, path)


def _train(
    context: AssetExecutionContext,
    compute: Compute,
    mlflow: MlflowTracking,
    lake: DataLake,
    scans: "ScanSet",
    labels: np.ndarray,
    stages: tuple[str, ...],
    iterations: int,
    *,
    start: dict | None = None,
    torchrun_labels: tuple[list[Path], str] | None = None,
) -> tuple[dict, dict]:
    """Train the curriculum `stages` (from `start`, else a new U-Net) with an MLflow run; (artifact, metadata).

    One entry point (`segmentation.curriculum.train_curriculum`), in process or, with
    `compute.training_processes` above 1 and `torchrun_labels` (the shard folders and which of
    their labels), under torchrun through Dagster Pipes (`_trained`).
    """
    from keepoff_dagster.segmentation.data import normalise

    name = context.asset_key.to_user_string()
    config = presets.curriculum(compute.training_preset, **{stages[0]: iterations})  # 0: the preset's
    total = sum(getattr(config, stage).iterations for stage in stages)
    with mlflow.run(context) as run:
        run.log(params=_training_params(compute.training_preset, config, stages, len(scans), start))

        def curve(step: int, row: dict) -> None:
            run.log(metrics={"loss": row["loss"], "label_iou": row["label_iou"]}, step=step)

        def on_log(step: int, row: dict) -> None:
            curve(step, row)
            context.log.info(f"{name}: iteration {step}/{total}, loss {row['loss']:.4f}, label IoU {row['label_iou']:.3f}")

        artifact, history = _trained(context, compute, lake, config, stages, scans, labels, start, torchrun_labels, on_log)
        if compute.training_processes > 1 and torchrun_labels is not None and start is None:
            for row in history:  # the ranks' curve, logged once they are done
                curve(row["step"], row)
        with tempfile.TemporaryDirectory() as tmp:
            model_file, picture = _training_files(name, artifact, history, Path(tmp))
            run.log(files=[model_file, picture])
            image = png_markdown(picture, "training curves")
        run.log_model(artifact, normalise(scans.images[:1])[:, None])  # one training scan: the input example
    # The model's identity travels with it: what an evaluation scores, it can name (registration registers that).
    artifact = {**artifact, "config": {**artifact["config"], "logged_model": run.model_uri}}
    return artifact, _training_metadata(total, history, len(scans), labels, image, run.metadata(), artifact)


def _training_metadata(
    total: int, history: list[dict], scans: int, labels: np.ndarray, image: str, tracked: dict, artifact: dict
) -> dict:
    """What the UI shows of a training: its length, its final fit, the labels it saw, its curves, runs and weights."""
    from keepoff_dagster.segmentation.unet import weights_digest

    return {
        "iterations": total,
        "final_loss": history[-1]["loss"],
        "final_label_iou": history[-1]["label_iou"],
        "scans": scans,
        "route_labels": int((labels == 1).sum()),
        "not_route_labels": int((labels == 0).sum()),
        "training": MetadataValue.md(image),
        **tracked,
        "weights_sha256": weights_digest(artifact["state_dict"]),
    }


def _training_params(preset: str, config: "CurriculumConfig", stages: tuple[str, ...], scans: int, start: dict | None) -> dict:
    """What the MLflow run records of a training: the preset, the geometry, the first stage's optimiser, the U-Net."""
    first = getattr(config, stages[0])
    return {
        "preset": preset,
        "train_width": config.train_width,
        "crop": first.crop,
        "iterations": sum(getattr(config, stage).iterations for stage in stages),
        "batch_size": first.batch_size,
        "learning_rate": first.learning_rate,
        "route_prior": first.route_prior,
        "unet_depth": config.unet.depth,
        "unet_width": config.unet.width,
        "scans": scans,
        "fine_tuned_from_stage1": bool(start),
    }


def _trained(
    context: AssetExecutionContext,
    compute: Compute,
    lake: DataLake,
    config: "CurriculumConfig",
    stages: tuple[str, ...],
    scans: "ScanSet",
    labels: np.ndarray,
    start: dict | None,
    torchrun_labels: tuple[list[Path], str] | None,
    on_log: Callable[[int, dict], None],
) -> tuple[dict, list[dict]]:
    """(artifact, history) of the stages, in process or under torchrun. Checkpoints live under the lake's
    `checkpoints/<asset>` while it trains, so a run started again after an interruption resumes; removed once done."""
    from keepoff_dagster.segmentation.curriculum import train_curriculum
    from keepoff_dagster.segmentation.data import normalise

    name = context.asset_key.to_user_string()
    checkpoints = lake.readable(CHECKPOINTS, name)  # on the lake itself: a step started again elsewhere resumes
    if compute.training_processes > 1 and torchrun_labels is not None and start is None:
        artifact, history = _train_with_torchrun(context, compute, config, stages, *torchrun_labels, checkpoints)
    else:
        artifact, history, _ = train_curriculum(
            config,
            stages,
            normalise(scans.images),
            labels,
            preset=compute.training_preset,
            seed=compute.seed,
            device=compute.torch_device(),
            groups=list(scans.range_modes),
            start=start,
            checkpoints=checkpoints,
            on_log=on_log,
        )
    lake.remove(CHECKPOINTS, name)  # trained: nothing left to resume
    return artifact, history


def _training_files(name: str, artifact: dict, history: list[dict], folder: Path) -> tuple[Path, Path]:
    """The run's files in `folder`: the model file (state_dict + config) and its training curves."""
    import torch

    torch.save(artifact, folder / f"{name}.pt")
    return folder / f"{name}.pt", history_png({name: history}, folder / "training.png")


def _train_with_torchrun(
    context: AssetExecutionContext,
    compute: Compute,
    config: "CurriculumConfig",
    stages: tuple[str, ...],
    folders: list[Path],
    labels: str,
    checkpoints: UPath,
) -> tuple[dict, list[dict]]:
    """The stages under `torchrun --nproc_per_node N` (`training_process`), launched and logged through Pipes."""
    import sys

    import torch
    from dagster import PipesSubprocessClient

    from keepoff_dagster.segmentation.distributed import TrainingSpec

    compute.torch_device()  # CUDA asked for but absent: one clear error here, not one per rank
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "model.pt"
        spec = TrainingSpec(
            folders=tuple(str(f) for f in folders),
            labels=labels,
            preset=compute.training_preset,
            curriculum=config,
            stages=stages,
            seed=compute.seed,
            device=compute.device,
            threads=compute.threads,
            checkpoints=str(checkpoints),
            out=str(out),
        ).write(Path(tmp) / "spec.json")
        torchrun = shutil.which("torchrun", path=str(Path(sys.executable).parent)) or "torchrun"
        command = [torchrun, "--standalone", f"--nproc_per_node={compute.training_processes}", "-m", PROCESS, str(spec)]
        PipesSubprocessClient().run(command=command, context=context).get_results()
        artifact = torch.load(out, weights_only=True)
        history = json.loads(out.with_suffix(".history.json").read_text())
    return artifact, history


def _train_from_scratch(
    context: AssetExecutionContext,
    config: StageSettings,
    lake: DataLake,
    compute: Compute,
    mlflow: MlflowTracking,
    labelled_radar_shards: dict[str, UPath],
    stages: tuple[str, ...],
    hand_labels: bool = False,
) -> Output[dict]:
    """A U-Net from scratch on the training sequences' shards: stage 1 or the baseline on their audio labels, or
    (`hand_labels`) the full-supervision reference on their hand labels."""
    from keepoff_dagster.segmentation.data import load_scans

    folders = list(of_split(labelled_radar_shards, "train").values())
    scans = load_scans(folders, compute.preset().curriculum.train_width)
    if hand_labels and scans.hand_labels is None:
        raise ValueError("the training sequences have no hand-labelled masks: no full-supervision reference")
    labels = scans.hand_labels if hand_labels else scans.labels
    artifact, metadata = _train(
        context,
        compute,
        mlflow,
        lake,
        scans,
        labels,
        stages,
        config.iterations,
        torchrun_labels=(folders, "hand" if hand_labels else "audio"),
    )
    return Output(artifact, metadata=metadata)


@versioned_asset(**TRAINED_MODEL)
def stage1_route_model(
    context: AssetExecutionContext,
    config: StageSettings,
    lake: DataLake,
    compute: Compute,
    mlflow: MlflowTracking,
    labelled_radar_shards: dict[str, UPath],
) -> Output[dict]:
    """Stage 1: the U-Net on small augmented crops of the training scans' sparse audio labels."""
    return _train_from_scratch(context, config, lake, compute, mlflow, labelled_radar_shards, ("stage1",))


@versioned_asset(
    automation_condition=AutomationCondition.eager(),  # follows retraining_job when the automation sensor is on
    group_name="training",
    code_version="3",
    kinds={"parquet"},
    partitions_def=sequence_partitions,
    io_manager_key="dataset_io_manager",  # a folder of Parquet shards a training sequence, handed on as its path
    metadata={"rows_per_file": 256},
)
def pseudo_labels(
    context: AssetExecutionContext,
    compute: Compute,
    recording_catalogue: pd.DataFrame,
    labelled_radar_shards: UPath,
    stage1_route_model: dict,
) -> Output[pd.DataFrame | None]:
    """Stage-1 predictions of a training sequence's scans (tiled, rotation-averaged) merged with its audio labels;
    none for a test sequence."""
    from keepoff_dagster.radar.shards import png_image
    from keepoff_dagster.segmentation import unet
    from keepoff_dagster.segmentation.data import load_scans
    from keepoff_dagster.segmentation.pseudo import pseudo_label_scans

    key = context.partition_key
    train = sequences_of(recording_catalogue, "train")
    if key not in train:
        return Output(None, metadata={"skipped": f"{key} is not a training sequence: no pseudo-labels"})
    config = compute.preset().curriculum
    device = compute.torch_device()
    model, _ = unet.from_artifact(stage1_route_model)
    scans = load_scans([labelled_radar_shards], config.train_width)
    rng = compute.rng(train.index(key))

    def progress(done: int) -> None:
        if done % 20 == 0 or done == len(scans):
            context.log.info(f"{key}: pseudo-labelled {done}/{len(scans)} scans")

    table, sources = pseudo_label_scans(model, scans, config.pseudo, rng, progress, device)
    metadata = {
        "scans": len(table),
        "audio_labelled_pixels": int(table["audio_labelled"].sum()),
        "pseudo_labelled_pixels": int(table["pseudo_labelled"].sum()),
        **parquet_metadata(table, len(table)),
    }
    if sources is not None:
        metadata["label_sources"] = table_metadata(sources)
        for _, row in sources.iterrows():
            prefix = row["labels"].split(" ")[0]
            for column in ("route_precision", "non_route_precision", "route_coverage"):
                metadata[f"{prefix}_{column}"] = float(row[column])
    previews = []
    for k in (0, len(scans) // 2):
        previews += [
            (f"{scans.timestamps[k]}: audio labels", overlay(scans.images[k], scans.labels[k])),
            ("with pseudo-labels", overlay(scans.images[k], png_image(table["pseudo_label_png"][k]))),
        ]
        if scans.hand_labels is not None:
            previews.append(("hand labels", overlay(scans.images[k], scans.hand_labels[k])))
    with tempfile.TemporaryDirectory() as tmp:
        grid = image_grid_png(previews, Path(tmp) / "pseudo.png", columns=3 if scans.hand_labels is not None else 2)
        metadata["pseudo_labelled_scans"] = MetadataValue.md(png_markdown(grid, "audio labels, pseudo-labels, hand labels"))
    return Output(table, metadata=metadata)


@versioned_asset(
    **TRAINED_MODEL,
    automation_condition=AutomationCondition.eager(),  # follows retraining_job when the automation sensor is on
    ins={"pseudo_labels": AssetIn(metadata={"allow_missing_partitions": True})},  # test sequences have none
)
def stage2_route_model(
    context: AssetExecutionContext,
    config: StageSettings,
    lake: DataLake,
    compute: Compute,
    mlflow: MlflowTracking,
    labelled_radar_shards: dict[str, UPath],
    pseudo_labels: dict[str, UPath],
    stage1_route_model: dict,
) -> Output[dict]:
    """Stage 2: the stage-1 model fine-tuned on whole training scans with audio labels plus pseudo-labels."""
    from keepoff_dagster.formats.shards import read_shards
    from keepoff_dagster.radar.shards import png_image
    from keepoff_dagster.segmentation.data import load_scans

    train = of_split(labelled_radar_shards, "train")
    missing = sorted(set(train) - set(pseudo_labels))
    if missing:
        raise FileNotFoundError(f"no pseudo-labels for the training sequences {missing}: materialise pseudo_labels for them")
    scans = load_scans(list(train.values()), compute.preset().curriculum.train_width)
    pseudo = pd.concat([read_shards(pseudo_labels[key]) for key in train]).set_index(["sequence_id", "timestamp"])
    merged = np.stack(
        [png_image(pseudo.loc[(s, t), "pseudo_label_png"]) for s, t in zip(scans.sequence_ids, scans.timestamps, strict=True)]
    )
    artifact, metadata = _train(
        context, compute, mlflow, lake, scans, merged, ("stage2",), config.iterations, start=stage1_route_model
    )
    return Output(artifact, metadata=metadata)


@versioned_asset(**TRAINED_MODEL)
def no_curriculum_baseline(
    context: AssetExecutionContext,
    config: StageSettings,
    lake: DataLake,
    compute: Compute,
    mlflow: MlflowTracking,
    labelled_radar_shards: dict[str, UPath],
) -> Output[dict]:
    """The baseline: the same U-Net trained from scratch on whole scans with the sparse audio labels only."""
    return _train_from_scratch(context, config, lake, compute, mlflow, labelled_radar_shards, ("baseline",))


@versioned_asset(**{**TRAINED_MODEL, "code_version": "9"})  # 6: the curriculum's loss; 7: MLflow model; 8: the EMA; 9: its cut
def full_supervision_reference(
    context: AssetExecutionContext,
    config: StageSettings,
    lake: DataLake,
    compute: Compute,
    mlflow: MlflowTracking,
    labelled_radar_shards: dict[str, UPath],
) -> Output[dict]:
    """An oracle: the same U-Net, loss and budget (stage 1's crops, then stage 2's whole scans) on the training drives'
    hand labels. Only the evaluation reads it, to say how far weak labels fall short; nothing registered uses it.

    Its 255 (obstacles, shadows, beyond range) are unlabelled to the PU loss as the weak labels' are: on the demo
    that reference scored 0.428 short-range IoU, the plain cross-entropy on the known pixels 0.311 (it under-calls the
    rare class at p >= 0.5), in one pair of runs (runs spread by up to 0.09); the stronger of the two is the honest bar."""
    result = _train_from_scratch(
        context,
        config,
        lake,
        compute,
        mlflow,
        labelled_radar_shards,
        ("stage1", "stage2"),
        hand_labels=True,
    )
    metadata = {**result.metadata, "oracle": "trained on hand labels; never registered"}
    return Output(result.value, metadata=metadata)


TRAINING_ASSETS = [stage1_route_model, pseudo_labels, stage2_route_model, no_curriculum_baseline, full_supervision_reference]
