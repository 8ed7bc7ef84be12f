"""Audio group: clips of the per-terrain sessions, three feature sets, their comparison, the
terrain classifier (MLflow), and per-sequence terrain predictions of the traversal audio."""

import tempfile
from dataclasses import asdict
from functools import partial
from pathlib import Path

import numpy as np
import pandas as pd
from dagster import (
    AssetCheckExecutionContext,
    AssetCheckResult,
    AssetExecutionContext,
    AssetKey,
    Config,
    MetadataValue,
    Output,
    asset_check,
)
from pydantic import Field
from upath import UPath

from keepoff_dagster.assets.partitions import catalogued_sequence, sequence_partitions
from keepoff_dagster.assets.settings import domain_of, settings
from keepoff_dagster.assets.versions import versioned_asset
from keepoff_dagster.audio import features as feat
from keepoff_dagster.audio.clips import ClipSet
from keepoff_dagster.audio.config import TrainConfig
from keepoff_dagster.audio.dataset import featurise, session_clips
from keepoff_dagster.audio.labelling import LabellingConfig
from keepoff_dagster.formats import TERRAINS
from keepoff_dagster.formats.audio import PIPELINE_SAMPLE_RATE
from keepoff_dagster.formats.catalogue import catalogued_sessions
from keepoff_dagster.formats.errors import recorded_warnings
from keepoff_dagster.formats.shards import decode_arrays, encode_arrays, read_shards
from keepoff_dagster.resources import Compute, MlflowTracking
from keepoff_dagster.resources.compute import HOW_NOT_WHAT, SETTINGS_READ
from keepoff_dagster.resources.tables import parquet_metadata, table_metadata, warnings_metadata
from keepoff_dagster.viz import confusion_png, feature_examples_png, png_markdown, reliability_png
from keepoff_dagster.workers import machine_cores

# The assets that train or run the CNN import torch (via audio.comparison, .model, .training)
# in their bodies, so loading the code location does not.

FEATURE_ASSETS = {"stft": "spectrograms", "mel": "mel_spectrograms", "gammatone": "gammatonegrams"}
KEY_COLUMNS = ["session", "terrain", "label", "split", "clip", "channel"]


TRAINING = TrainConfig()  # the one source of the classifier training's defaults


class ClipSettings(Config):
    clip_s: float = Field(0.5, description="clip length, seconds (the paper: 0.5 s)")
    block_s: float = Field(10.0, description="contiguous seconds of a session that go whole to one split")


TrainingSettings = settings(
    "TrainingSettings",
    TRAINING,
    {
        "epochs": ("epochs", "at most this many passes over the training clips"),
        "patience": ("patience", "stop after this many epochs without improvement"),
        "batch_size": ("batch_size", "clips a step"),
        "learning_rate": ("learning_rate", "Adam's step size"),
        "width": ("cnn.width", "channels of the CNN's first block"),
        "augment_probability": (
            "augment.probability",
            "share of training clips changed (speed-like resampling, background, gain); 0: none",
            {"ge": 0, "le": 1},
        ),
        "augment_tilt_db": (
            "augment.tilt_db",
            "changed clips' spectra tilted by up to +- this, dB an octave about 1 kHz (a duller or brighter terrain); 0: none",
            {"ge": 0},
        ),
    },
)


class ComparisonSettings(TrainingSettings):
    seeds: list[int] = Field(default_factory=lambda: [0, 1, 2])
    clip_lengths: list[float] = Field(default_factory=lambda: [0.25, 0.5, 1.0])
    block_s: float = 10.0
    workers: int = Field(
        default_factory=machine_cores,
        gt=0,
        description="trainings at once, in processes of a thread each on the CPU (the figures are the same whatever the count)",
        json_schema_extra=HOW_NOT_WHAT,
    )


class ClassifierSettings(TrainingSettings):
    feature: str = Field("gammatone", description="stft | mel | gammatone (the paper's choice)")
    accuracy_bound: float = Field(0.95, description="the blocking check's bound on held-out test accuracy")


class MelClassifierSettings(ClassifierSettings):
    feature: str = Field("mel", description="stft | mel | gammatone (the second CNN: it hears a terrain's character otherwise)")


LABELLING = LabellingConfig()  # the one source of the drives' labelling defaults

TraversalSettings = settings(
    "TraversalSettings",
    LABELLING,
    {
        "drive_prior": ("drive_prior", "re-weight the CNNs by the drive's own terrain shares (EM over its clips)"),
        "quiet_db": (
            "quiet_db",
            "a wheel's clip this many dB below the other wheel's level is heard as nothing; 0: off",
            {"ge": 0},
        ),
        "switch": (
            "switch",
            "a terrain change's probability a clip along each wheel's track; 0: no smoothing",
            {"ge": 0, "lt": 1},
        ),
        "centred_on_fixes": ("centred_on_fixes", "cut the clips about the GPS fixes, where the labels are read"),
    },
)


def _clip_samples(clips: pd.DataFrame) -> np.ndarray:
    """The clips' waveforms [n, samples], float32 in [-1, 1]."""
    return decode_arrays(clips["pcm16"], "int16", (-1,)).astype(np.float32) / 32767


def _by_feature(spectrograms: UPath, mel_spectrograms: UPath, gammatonegrams: UPath) -> dict[str, UPath]:
    """The three feature assets' folders by feature name (FEATURE_ASSETS' keys)."""
    folders = {"spectrograms": spectrograms, "mel_spectrograms": mel_spectrograms, "gammatonegrams": gammatonegrams}
    return {feature: folders[name] for feature, name in FEATURE_ASSETS.items()}


def _load_features(folder: UPath, feature: str, clips: pd.DataFrame) -> ClipSet:
    """A feature asset's clip set from its folder, with the waveforms of the clips it was computed from (augmentation)."""
    frame = read_shards(folder)
    shape = (int(frame["bands"].iloc[0]), int(frame["frames"].iloc[0]))
    data = ClipSet(decode_arrays(frame["feature"], "float16", shape), frame["label"].to_numpy(), frame["split"].to_numpy())
    if not frame[KEY_COLUMNS].reset_index(drop=True).equals(clips[KEY_COLUMNS].reset_index(drop=True)):
        name = FEATURE_ASSETS[feature]
        raise ValueError(f"{name} does not hold the clips of terrain_audio_clips in their order: materialise it again")
    data.samples = _clip_samples(clips)
    data.recompute = partial(featurise, feature=feature, config=feat.FeatureConfig())
    return data


@versioned_asset(group_name="audio", code_version="1", kinds={"parquet"})
def terrain_audio_clips(
    context: AssetExecutionContext, config: ClipSettings, compute: Compute, recording_catalogue: pd.DataFrame
) -> Output[pd.DataFrame]:
    """Clips of every catalogued terrain session and channel with their terrain label and leak-free split (PCM16 bytes)."""
    clips = session_clips(catalogued_sessions(recording_catalogue), config.clip_s, config.block_s, seed=compute.seed)
    samples = np.stack(clips["samples"].to_numpy())
    frame = clips.drop(columns="samples")
    frame["pcm16"] = encode_arrays(np.round(np.clip(samples, -1, 1) * 32767), "int16")
    frame["clip_s"] = config.clip_s
    counts = frame.groupby(["split", "terrain"]).size().unstack(fill_value=0)
    context.log.info(f"{len(frame)} clip-channels from {frame['session'].nunique()} sessions")
    return Output(
        frame,
        metadata={
            "clips": len(frame),
            "sessions": int(frame["session"].nunique()),
            "clip_s": config.clip_s,
            "split_by_terrain": table_metadata(counts.reset_index()),
        },
    )


def _feature_asset(feature: str, name: str, title: str):
    description = f"{title} of every clip (10 ms window, 5 ms hop, up to fs/2; dB, per-clip standardised), as Parquet shards."

    @versioned_asset(
        name=name,
        group_name="audio",
        code_version="1",
        kinds={"parquet"},
        description=description,
        io_manager_key="dataset_io_manager",  # a folder of Parquet shards, handed on as its path
    )
    def _features(context: AssetExecutionContext, terrain_audio_clips: pd.DataFrame) -> Output[pd.DataFrame]:
        samples = _clip_samples(terrain_audio_clips)
        config = feat.FeatureConfig()
        x = featurise(samples, feature, config)
        frame = terrain_audio_clips[KEY_COLUMNS].copy()
        frame["feature"] = encode_arrays(x, "float16")
        frame["bands"], frame["frames"] = x.shape[1], x.shape[2]
        examples = {t: x[np.flatnonzero(frame["terrain"].to_numpy() == t)[0]] for t in TERRAINS if (frame["terrain"] == t).any()}
        with tempfile.TemporaryDirectory() as tmp:
            picture = feature_examples_png(examples, Path(tmp) / "examples.png", f"{title}, one clip")
            image = png_markdown(picture, title)
        context.log.info(f"{name}: {len(frame)} clips of {x.shape[1]} x {x.shape[2]}")
        return Output(
            frame,
            metadata={
                "clips": len(frame),
                "bands": int(x.shape[1]),
                "frames": int(x.shape[2]),
                **parquet_metadata(frame, len(frame)),
                "encoding": "feature: float16 little-endian bytes of [bands, frames], log-normalised",
                "examples": MetadataValue.md(image),
            },
        )

    return _features


spectrograms = _feature_asset("stft", "spectrograms", "STFT spectrograms")
mel_spectrograms = _feature_asset("mel", "mel_spectrograms", "mel spectrograms")
gammatonegrams = _feature_asset("gammatone", "gammatonegrams", "gammatonegrams")


@versioned_asset(group_name="audio", code_version="4", kinds={"parquet"})
def audio_feature_comparison(
    context: AssetExecutionContext,
    config: ComparisonSettings,
    compute: Compute,
    recording_catalogue: pd.DataFrame,
    terrain_audio_clips: pd.DataFrame,
    spectrograms: UPath,
    mel_spectrograms: UPath,
    gammatonegrams: UPath,
) -> Output[pd.DataFrame]:
    """The paper's table: the CNN's test accuracy on each feature over seeds (trained alike), and the clip-length study
    (the catalogued sessions cut again at other lengths)."""
    from keepoff_dagster.audio import comparison

    device = compute.torch_device()
    train_config = domain_of(config)
    folders = _by_feature(spectrograms, mel_spectrograms, gammatonegrams)
    datasets = {feature: _load_features(folders[feature], feature, terrain_audio_clips) for feature in feat.FEATURES}
    with tempfile.TemporaryDirectory() as scratch:  # the clip sets, mapped by the workers that train on them
        table = comparison.compare(
            datasets,
            catalogued_sessions(recording_catalogue),
            train_config,
            config.seeds,
            config.clip_lengths,
            Path(scratch),
            block_s=config.block_s,
            split_seed=compute.seed,  # terrain_audio_clips' split: every length holds out the same seconds
            workers=config.workers,
            device=device,
            report=context.log.info,
        )
    features = table[table["study"] == "feature"]
    clip_lengths = comparison.summary_table(table[table["feature"] == "gammatone"], "clip_s")
    ranked = comparison.summary_table(features, "feature").sort_values("accuracy_mean", ascending=False)
    ranked["paper"] = ranked["feature"].map(comparison.PAPER)
    matrices = {f"{f}, {len(config.seeds)} seeds summed": m for f, m in comparison.summed_confusions(features).items()}
    with tempfile.TemporaryDirectory() as tmp:
        confusions = png_markdown(
            confusion_png(matrices, list(TERRAINS), Path(tmp) / "confusions.png"), "confusion matrices", 1200
        )
    return Output(
        table,
        metadata={
            "feature_table": MetadataValue.md(comparison.markdown_comparison(features)),
            "confusion_matrices": MetadataValue.md(confusions),
            "feature_ranking": table_metadata(ranked[["feature", "accuracy_mean", "accuracy_std", "seeds", "paper"]], digits=4),
            "clip_length_table": table_metadata(clip_lengths[["clip_s", "accuracy_mean", "accuracy_std", "seeds"]], digits=4),
            **{f"accuracy_{row.feature}": float(row.accuracy_mean) for row in ranked.itertuples()},
        },
    )


def _classifier_asset(name: str, settings_type: type[ClassifierSettings], description: str):
    """A terrain CNN asset on its settings' feature, trained with augmented clips at the length they were cut at:
    state_dict plus config, with its MLflow run."""

    @versioned_asset(
        name=name,
        group_name="audio",
        code_version="3",
        kinds={"pytorch", "mlflow"},
        io_manager_key="model_io_manager",
        description=description,
    )
    def _classifier(
        context: AssetExecutionContext,
        config: settings_type,  # type: ignore[valid-type]
        compute: Compute,
        mlflow: MlflowTracking,
        terrain_audio_clips: pd.DataFrame,
        spectrograms: UPath,
        mel_spectrograms: UPath,
        gammatonegrams: UPath,
    ) -> Output[dict]:
        from keepoff_dagster.audio import comparison
        from keepoff_dagster.audio.training import artifact as classifier_artifact

        folder = _by_feature(spectrograms, mel_spectrograms, gammatonegrams)[config.feature]
        data = _load_features(folder, config.feature, terrain_audio_clips)
        clip_s = float(terrain_audio_clips["clip_s"].iloc[0])  # what terrain_audio_clips cut (its ClipSettings.clip_s)
        train_config = domain_of(config)
        with mlflow.run(context) as run:
            run.log(params=_classifier_params(config.feature, clip_s, compute.seed, train_config))

            def on_epoch(epoch: int, row: dict[str, float]) -> None:
                run.log(metrics={k: v for k, v in row.items() if k != "epoch"}, step=epoch)
                context.log.info(
                    f"epoch {epoch}: train loss {row['train_loss']:.4f}, validation accuracy {row['val_accuracy']:.4f}"
                )

            device = compute.torch_device()
            model, result, matrix, history = comparison.evaluate_on(data, train_config, compute.seed, on_epoch, device)
            run.log(metrics={f"test_{k}": v for k, v in result.items() if k not in ("test_clips", "epochs")})
            artifact = classifier_artifact(model, config.feature, clip_s, feat.FeatureConfig(), train_config)
            with tempfile.TemporaryDirectory() as tmp:
                files = _classifier_files(artifact, name, config.feature, matrix, Path(tmp))
                run.log(files=files)
                image = png_markdown(files[0], "confusion matrix")
            run.log_model(artifact, data.x[:1, None].astype(np.float32))  # one clip: the input example
        metadata = {
            "test_accuracy": result["accuracy"],
            "test_clips": result["test_clips"],
            "epochs": len(history),
            "accuracy_bound": config.accuracy_bound,
            "feature": config.feature,
            "clip_s": clip_s,
            "confusion_matrix": MetadataValue.md(image),
            **run.metadata(),
            **{k: v for k, v in result.items() if k.startswith(("precision_", "recall_"))},
        }
        return Output(artifact, metadata=metadata)

    return _classifier


audio_terrain_classifier = _classifier_asset(
    "audio_terrain_classifier",
    ClassifierSettings,
    "The terrain CNN on the paper's gammatonegram (config.feature: any of the three feature sets).",
)
mel_terrain_classifier = _classifier_asset(
    "mel_terrain_classifier",
    MelClassifierSettings,
    "The second terrain CNN, on the mel spectrogram: averaged with the first, it hears a terrain's character otherwise"
    ' (docs/audio.md, "Terrain sounds that overlap").',
)


def _classifier_params(feature: str, clip_s: float, seed: int, train_config: "TrainConfig") -> dict:
    """What the MLflow run records of the classifier's training: feature, clip length, seed, optimiser, augmentation."""
    return {
        "feature": feature,
        "clip_s": clip_s,
        "seed": seed,
        "epochs": train_config.epochs,
        "patience": train_config.patience,
        "batch_size": train_config.batch_size,
        "learning_rate": train_config.learning_rate,
        "width": train_config.cnn.width,
        **{f"augment_{k}": v for k, v in asdict(train_config.augment).items()},
    }


def _classifier_files(artifact: dict, name: str, feature: str, matrix: np.ndarray, folder: Path) -> list[Path]:
    """The run's files in `folder`: the held-out confusion matrix (PNG) and the classifier's model file (`name`.pt)."""
    from keepoff_dagster.audio.model import save_artifact

    picture = confusion_png({f"{feature}: held-out test clips": matrix}, list(TERRAINS), folder / "confusion_matrix.png")
    save_artifact(folder / f"{name}.pt", artifact)
    return [picture, folder / f"{name}.pt"]


@versioned_asset(
    group_name="audio",
    code_version="3",
    kinds={"parquet"},
    partitions_def=sequence_partitions,
    metadata={SETTINGS_READ: []},  # compute only says where the classifiers run
)
def traversal_terrain(
    context: AssetExecutionContext,
    config: TraversalSettings,  # type: ignore[valid-type]
    compute: Compute,
    recording_catalogue: pd.DataFrame,
    audio_terrain_classifier: dict,
    mel_terrain_classifier: dict,
) -> Output[pd.DataFrame]:
    """Terrain under each wheel from the sequence's traversal audio, at 2 Hz (0.5 s clips centred on the GPS fixes),
    per microphone: the two CNNs averaged, the drive's own terrain shares, a wheel under the motor heard as nothing,
    smoothed along each wheel's track (`audio.labelling`).

    Where the sequence has ground truth: the accuracy, and how far the confidence can be trusted (ECE, reliability).
    """
    from keepoff_dagster.audio import comparison
    from keepoff_dagster.audio.model import from_artifact

    members = [from_artifact(audio_terrain_classifier), from_artifact(mel_terrain_classifier)]
    sequence = catalogued_sequence(recording_catalogue, context.partition_key)
    with recorded_warnings() as warned:  # a truncated WAV, say: recorded in the metadata, not only logged
        predictions, result = comparison.traversal_test(members, sequence, domain_of(config), compute.torch_device())
    predictions.insert(0, "sequence_id", context.partition_key)
    metadata = {"clips": len(predictions), **{f"share_{t}": float((predictions["terrain"] == t).mean()) for t in TERRAINS}}
    metadata["share_quiet"] = float(predictions["quiet"].mean()) if len(predictions) else 0.0
    metadata |= warnings_metadata(context, warned)
    if result:
        with tempfile.TemporaryDirectory() as tmp:
            title = f"{context.partition_key}: traversal predictions against the true terrain"
            diagram = png_markdown(
                reliability_png(result["reliability"], result["ece"], Path(tmp) / "reliability.png", title), title
            )
        metadata.update(
            {
                "traversal_accuracy": result["accuracy"],
                "ground_truth_points": result["points"],
                "traversal_ece": result["ece"],
                "reliability": table_metadata(result["reliability"]),
                "reliability_diagram": MetadataValue.md(diagram),
            }
        )
        context.log.info(
            f"{context.partition_key}: traversal accuracy {result['accuracy']:.4f} at {result['points']} GPS epochs x wheels,"
            f" expected calibration error {result['ece']:.4f}"
        )
    return Output(predictions, metadata=metadata)


@asset_check(
    asset=AssetKey("recording_catalogue"), blocking=True, description="Every terrain session is 2-channel audio at 44.1 kHz."
)
def terrain_sessions_are_stereo_44k(recording_catalogue: pd.DataFrame) -> AssetCheckResult:
    sessions = recording_catalogue[recording_catalogue["kind"] == "terrain_session"]
    bad = sessions[(sessions["sample_rate"] != PIPELINE_SAMPLE_RATE) | (sessions["channels"] != 2)]
    return AssetCheckResult(
        passed=bool(len(sessions)) and bad.empty,
        metadata={
            "sessions": len(sessions),
            "bad": MetadataValue.md(bad[["path", "sample_rate", "channels"]].to_markdown(index=False) if len(bad) else "none"),
        },
    )


@asset_check(
    asset=terrain_audio_clips, blocking=True, description="Each split holds every terrain, none under 20 % of its clips."
)
def clip_classes_are_balanced(terrain_audio_clips: pd.DataFrame) -> AssetCheckResult:
    shares = terrain_audio_clips.groupby("split")["terrain"].value_counts(normalize=True).unstack(fill_value=0.0)
    shares = shares.reindex(columns=list(TERRAINS), fill_value=0.0)
    return AssetCheckResult(
        passed=bool((shares.to_numpy() >= 0.2).all()), metadata={"shares": MetadataValue.md(shares.to_markdown(floatfmt=".3f"))}
    )


def _accuracy_check(classifier):
    """The blocking check of a classifier asset: its held-out test accuracy at least its configured bound."""
    key = classifier.key

    @asset_check(
        asset=classifier,
        name="classifier_accuracy_above_bound",
        blocking=True,
        description="Held-out test accuracy at least the configured bound.",
    )
    def _check(context: AssetCheckExecutionContext) -> AssetCheckResult:
        event = context.instance.get_latest_materialization_event(key)
        metadata = event.asset_materialization.metadata if event and event.asset_materialization else {}
        accuracy, bound = metadata.get("test_accuracy"), metadata.get("accuracy_bound")
        if accuracy is None or bound is None:
            return AssetCheckResult(passed=False, metadata={"reason": "no test accuracy recorded"})
        return AssetCheckResult(
            passed=accuracy.value >= bound.value, metadata={"test_accuracy": accuracy.value, "bound": bound.value}
        )

    return _check


AUDIO_ASSETS = [
    terrain_audio_clips,
    spectrograms,
    mel_spectrograms,
    gammatonegrams,
    audio_feature_comparison,
    audio_terrain_classifier,
    mel_terrain_classifier,
    traversal_terrain,
]
AUDIO_CHECKS = [
    terrain_sessions_are_stereo_44k,
    clip_classes_are_balanced,
    *(_accuracy_check(classifier) for classifier in (audio_terrain_classifier, mel_terrain_classifier)),
]
