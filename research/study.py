"""The route study: each configuration trained with several seeds on the labelled shards of one or more parks, and
scored per range band, so that a lever is judged by a mean and a spread, never by one run. Research, beside the
package: it imports the product, never the reverse.

It calls what the product calls: `curriculum.train_curriculum` for every training, `pseudo.pseudo_label_scans`
between stage 1 and stage 2 (a generator a training sequence, as the `pseudo_labels` asset seeds them),
`evaluation.model_probability` (what `evaluation.route_masks` decides on), `threshold_predictions` and `band_table` for
the scores. Each trained model is scored at p >= 0.5 as the product predicts with it (its weight average over its
views) and, beside that, by its last iterate and on the scan alone, so the study measures what the weight average and
the rotation averaging each do. The product's scoring is repeated at the model's stored cut (`decision.share_cuts`:
the cut that calls `route_share` of the training scans route, the product's decision), to tell how well a model
ranks pixels apart from where its p = 0.5 falls.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from keepoff_dagster.formats.masks import ROUTE, UNKNOWN
from keepoff_dagster.radar.shards import png_image, shard_split
from keepoff_dagster.segmentation.config import CurriculumConfig, PseudoLabelConfig, StageConfig
from keepoff_dagster.segmentation.curriculum import Trained, train_curriculum
from keepoff_dagster.segmentation.data import ScanSet, load_scans, normalise
from keepoff_dagster.segmentation.decision import decide, scan_cuts
from keepoff_dagster.segmentation.evaluation import band_table, model_probability, threshold_predictions
from keepoff_dagster.segmentation.pseudo import pseudo_label_scans
from keepoff_dagster.segmentation.threshold import best_threshold_iou
from keepoff_dagster.segmentation.unet import from_artifact

METHODS = ("stage1", "stage2", "reference")  # the reference: the same curriculum on the hand labels (an oracle)
DECISION = "p >= 0.5"
# best_threshold_route_iou (the range mode's scans pooled only): the IoU at the threshold on the model's probability
# that the test truth picks, an oracle: how well the model ranks pixels, apart from where p >= 0.5 falls.
FIGURES = ("route_iou", "precision", "recall", "undriven_route_recall", "best_threshold_route_iou")


@dataclass(frozen=True)
class Park:
    """One simulated dataset's labelled shards: its training scans at the training width, its test scans as stored."""

    name: str
    train: ScanSet
    test: ScanSet
    stage1_labels: np.ndarray | None = None  # what stage 1 learns from where not the weak labels (a research factor)

    def learning_also(self, others: Sequence[Park]) -> Park:
        """This park's test scans, learnt from its own training scans and the others' (more parks to learn from)."""
        if not others:
            return self
        parks = [self, *others]
        train = ScanSet.joined([p.train for p in parks], [p.name for p in parks])
        return Park(f"{self.name}, learnt with {', '.join(p.name for p in others)}", train, self.test)


def shards_by_split(folders: Sequence[Path]) -> dict[str, list[Path]]:
    """Sequences' shard folders by the split their shards record (train, test), each in sequence order."""
    out: dict[str, list[Path]] = {"train": [], "test": []}
    for folder in sorted(folders):
        out.setdefault(shard_split(folder), []).append(folder)
    return out


def load_park(name: str, folders: Sequence[Path], train_width: int) -> Park:
    """A park from its sequences' shard folders, split as the shards record it."""
    splits = shards_by_split(folders)
    train, test = splits["train"], splits["test"]
    if not train or not test:
        raise ValueError(f"{name}: needs training and test shards, found {len(train)} and {len(test)} in {list(folders)}")
    test_scans = load_scans(test, None)
    if test_scans.hand_labels is None:
        raise ValueError(f"{name}: the test sequences have no hand-labelled masks to score against")
    return Park(name, load_scans(train, train_width), test_scans)


@dataclass(frozen=True)
class Variant:
    """How a trained model is scored: its weight average or its last iterate, over how many views of each scan."""

    weights: str  # "average" (what the product saves) or "last iterate"
    views: int


def variants(config: CurriculumConfig) -> list[Variant]:
    """The product's way (the average over the curriculum's views) first, then each averaging taken away alone."""
    chosen = [Variant("average", config.views), Variant("average", 1), Variant("last iterate", 1)]
    return list(dict.fromkeys(chosen))


def pseudo_labelled(
    model_artifact: dict, scans: ScanSet, config: CurriculumConfig, seed: int, device
) -> tuple[np.ndarray, np.ndarray]:
    """Stage 1's pseudo-labels merged with the audio labels [n, W, W] and the probability they were cut from (8-bit,
    as stored), a generator a training sequence (seed, index) as the `pseudo_labels` asset draws them."""
    model, _ = from_artifact(model_artifact)
    merged, probability = np.empty_like(scans.labels), np.empty(scans.labels.shape, np.float32)
    for index, sequence in enumerate(dict.fromkeys(scans.sequence_ids)):
        pick = np.flatnonzero(scans.sequence_ids == sequence)
        rng = np.random.default_rng([seed, index])
        table, _ = pseudo_label_scans(model, scans.select(pick), config.pseudo, rng, None, device)
        merged[pick] = np.stack([png_image(value) for value in table["pseudo_label_png"]])
        probability[pick] = np.stack([png_image(value) for value in table["probability_png"]]) / 255.0
    return merged, probability


STAGE2_PRIORS = ("preset", "stage1")


def unlabelled_route_share(merged: np.ndarray, probability: np.ndarray) -> float:
    """Stage 1's own estimate of the route share among the pixels stage 2's labels leave unlabelled (its mean
    probability there): label-free, what stage 2's PU risk could assume in place of the preset's prior, which was set
    for stage 1's scans, where the unlabelled pixels are nearly the whole scan (on the demo's parks it overshoots: 0.23
    to 0.31 where the hand labels say 0.07 to 0.14; docs/research_log.md)."""
    unlabelled = merged == UNKNOWN
    return float(probability[unlabelled].mean()) if unlabelled.any() else 0.0


def stage1_alone(config: CurriculumConfig) -> CurriculumConfig:
    """The curriculum with what stage 1 never reads (pseudo-labels, stage 2, the baseline) at their defaults: the
    product's checkpoint fingerprints the whole curriculum, so configurations that differ after stage 1 share its
    checkpoint only this way."""
    return replace(config, pseudo=PseudoLabelConfig(), stage2=StageConfig(), baseline=StageConfig())


def stage1_key(park: Park, config: CurriculumConfig, seed: int) -> str:
    """What stage 1 depends on (the park, whether it learns from labels of its own rather than the weak labels, the
    seed, and the curriculum as stage 1 reads it): configurations that differ after it share its training."""
    own_labels = park.stage1_labels is not None
    return json.dumps([park.name, own_labels, seed, asdict(stage1_alone(config))], default=str)


def stage1_checkpoints(folder: Path | None, key: str) -> Path | None:
    """Where stage 1 of `key` keeps its checkpoint (None: nowhere): a finished one is read back, not trained again;
    the product's checkpoint also fingerprints the scans and labels, so a stale one is trained afresh."""
    return folder / hashlib.sha1(key.encode()).hexdigest()[:16] if folder is not None else None


def train_methods(
    park: Park,
    config: CurriculumConfig,
    methods: Sequence[str],
    *,
    preset: str,
    seed: int,
    device,
    stage1_runs: dict[str, Trained] | None = None,
    checkpoints: Path | None = None,
    stage2_prior: str = "preset",
    say: Callable[[str], None] = print,
) -> dict[str, Trained]:
    """The methods trained on a park with one seed: stage 1 on the audio labels, stage 2 fine-tuned from it on its
    pseudo-labels, the reference (both stages) on the hand labels. `stage1_runs` keeps stage 1 by `stage1_key`
    across calls, so a configuration that changes only the pseudo-labels or stage 2 reuses it; `checkpoints`, a
    folder, keeps it across processes. `stage2_prior` "stage1": stage 2's PU prior is stage 1's estimate of the route
    share among the pixels its pseudo-labels leave unlabelled (`unlabelled_route_share`)."""
    if stage2_prior not in STAGE2_PRIORS:
        raise ValueError(f"stage2_prior {stage2_prior!r}: choose from {STAGE2_PRIORS}")
    images, groups = normalise(park.train.images), list(park.train.range_modes)
    options = {"preset": preset, "seed": seed, "device": device, "groups": groups}
    trained: dict[str, Trained] = {}
    if "stage1" in methods or "stage2" in methods:
        runs = {} if stage1_runs is None else stage1_runs
        key = stage1_key(park, config, seed)
        if key not in runs:
            labels = park.train.labels if park.stage1_labels is None else park.stage1_labels
            folder = stage1_checkpoints(checkpoints, key)
            runs[key] = train_curriculum(stage1_alone(config), ("stage1",), images, labels, checkpoints=folder, **options)
        trained["stage1"] = runs[key]
    if "stage2" in methods:
        merged, probability = pseudo_labelled(trained["stage1"].artifact, park.train, config, seed, device)
        estimate, stage2 = unlabelled_route_share(merged, probability), config
        if stage2_prior == "stage1":
            stage2 = replace(config, stage2=replace(config.stage2, route_prior=estimate))
        if park.train.hand_labels is not None:  # a diagnostic only: the hand labels never set the prior
            unlabelled = merged == UNKNOWN
            truth = float((park.train.hand_labels[unlabelled] == ROUTE).mean()) if unlabelled.any() else 0.0
            say(
                f"{park.name}, seed {seed}: stage 2's unlabelled pixels {unlabelled.mean():.1%} of the scans, route "
                f"share by stage 1 {estimate:.3f}, by the hand labels {truth:.3f}; "
                f"prior {stage2.stage2.route_prior:.3f}"
            )
        trained["stage2"] = train_curriculum(stage2, ("stage2",), images, merged, start=trained["stage1"].artifact, **options)
    if "reference" in methods:
        if park.train.hand_labels is None:
            raise ValueError(f"{park.name}: the training sequences have no hand labels: no reference")
        trained["reference"] = train_curriculum(config, ("stage1", "stage2"), images, park.train.hand_labels, **options)
    return {method: trained[method] for method in methods}


def run_study(
    parks: Sequence[Park],
    config: CurriculumConfig,
    seeds: Sequence[int],
    methods: Sequence[str] = METHODS,
    *,
    preset: str,
    configuration: str = "preset",
    device: torch.device | str = "cpu",
    say: Callable[[str], None] = print,
    stage1_runs: dict[str, Trained] | None = None,
    product_only: bool = False,
    checkpoints: Path | None = None,
    stage2_prior: str = "preset",
) -> pd.DataFrame:
    """A row a park, seed, method, scoring variant, range mode and band (`evaluation.band_table`'s figures).

    The best single threshold is scored once a park (it has no seed; it is chosen with the test truth in hand).
    Pass the same `stage1_runs` dict to the calls of one study to train each distinct stage 1 once; `product_only`
    scores each model the product's way alone (and at the share cut), not also without each averaging;
    `checkpoints` and `stage2_prior` as `train_methods` takes them.
    """
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown study methods {unknown}; choose from {METHODS}")
    rows = []
    for park in parks:
        factor = park.test.images.shape[-1] // config.train_width
        threshold, _ = threshold_predictions(park.test, config.threshold_box * factor)
        frames = [band_table({"threshold": threshold}, park.test).assign(seed=-1, weights="", views=0, cut="")]
        for seed in seeds:
            say(f"{park.name}, seed {seed}: training {', '.join(methods)}")
            for method, trained in train_methods(
                park,
                config,
                methods,
                preset=preset,
                seed=seed,
                device=device,
                stage1_runs=stage1_runs,
                checkpoints=checkpoints,
                stage2_prior=stage2_prior,
                say=say,
            ).items():
                chosen = variants(config)
                for variant in chosen[:1] if product_only else chosen:
                    artifact = trained.artifact if variant.weights == "average" else trained.last_iterate
                    probability = model_probability(artifact, park.test.images, device, views=variant.views)
                    table = band_table({method: (probability >= 0.5).astype(np.uint8)}, park.test)
                    table["best_threshold_route_iou"] = [
                        _best_threshold(probability, park.test, mode) if band == "all" else np.nan
                        for mode, band in zip(table["range_mode"], table["band"], strict=True)
                    ]
                    frames.append(table.assign(seed=seed, weights=variant.weights, views=variant.views, cut=DECISION))
                    if variant == chosen[0]:  # the product's scoring, also at the model's stored cut
                        decided = decide(probability, scan_cuts(artifact["config"], park.test.range_modes))
                        table = band_table({method: decided}, park.test)
                        cut = share_cut_label(config)
                        frames.append(table.assign(seed=seed, weights=variant.weights, views=variant.views, cut=cut))
        rows += [frame.assign(park=park.name) for frame in frames]
    runs = pd.concat(rows, ignore_index=True).assign(configuration=configuration)
    front = ["configuration", "park", "method", "weights", "views", "cut", "seed", "range_mode", "band"]
    return runs[front + [c for c in runs.columns if c not in front]]


def share_cut_label(config: CurriculumConfig) -> str:
    """How the study's tables name the stored cut (`decision.share_cuts` at the curriculum's `route_share`)."""
    return f"route share {config.route_share:.0%}"


def _best_threshold(probability: np.ndarray, test: ScanSet, mode: str) -> float:
    """The route IoU at the best threshold on the probability over the mode's test scans (chosen with the truth)."""
    pick = np.flatnonzero(test.range_modes == mode)
    return best_threshold_iou([probability[k] for k in pick], [test.hand_labels[k] for k in pick])["iou"]


def summarise(runs: pd.DataFrame) -> pd.DataFrame:
    """Mean, standard deviation (over seeds, n - 1) and seed count of each figure, a row a configuration, park,
    method, variant, range mode and band."""
    keys = ["configuration", "park", "method", "weights", "views", "cut", "range_mode", "band"]
    grouped = runs.groupby(keys, sort=False, dropna=False)
    out = grouped[[f for f in FIGURES if f in runs]].agg(["mean", "std"])
    out.columns = [f"{figure}_{stat}" for figure, stat in out.columns]
    out["seeds"] = grouped.size()
    return out.reset_index()


def read_runs(path: str | Path) -> pd.DataFrame:
    """A study's saved *_runs.csv as `run_study` returned it: the threshold's empty variant strings kept, and a run
    saved before the stored cut was scored (no cut, or no cut column) marked as what it was scored at, p >= 0.5."""
    runs = pd.read_csv(path, keep_default_na=False, na_values=[""])
    for column in ("weights", "cut"):
        runs[column] = runs[column].fillna("") if column in runs else ""
    runs.loc[(runs["cut"] == "") & (runs["method"] != "threshold"), "cut"] = DECISION
    return runs


def markdown(summary: pd.DataFrame, figure: str = "route_iou") -> str:
    """One table a park: a row a configuration, method and variant, a column a range band, cells `mean +- std`."""
    parts = []
    for park, rows in summary.groupby("park", sort=False):
        cells = rows.assign(
            where=rows["range_mode"] + " " + rows["band"],
            row=rows["configuration"]
            + " | "
            + rows["method"]
            + " | "
            + np.where(
                rows["views"] > 0,
                rows["weights"]
                + ", "
                + rows["views"].astype(str)
                + np.where(rows["views"] > 1, " views", " view")
                + np.where(rows["cut"] == DECISION, "", ", cut at the " + rows["cut"]),
                "-",
            )
            + " | "
            + rows["seeds"].astype(str),
            cell=[_cell(m, s) for m, s in zip(rows[f"{figure}_mean"], rows[f"{figure}_std"], strict=True)],
        )
        table = cells.pivot(index="row", columns="where", values="cell")
        table = table.reindex(index=list(dict.fromkeys(cells["row"])), columns=list(dict.fromkeys(cells["where"])))
        header = "| configuration | method | scored as | seeds | " + " | ".join(table.columns) + " |"
        lines = [f"### {park}: {figure.replace('_', ' ')}, mean +- std over seeds", "", header]
        lines.append("|" + " --- |" * (4 + len(table.columns)))
        lines += [f"| {row} | " + " | ".join(table.loc[row].fillna("")) + " |" for row in table.index]
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def _cell(mean: float, std: float) -> str:
    if pd.isna(mean):
        return "n/a"
    return f"{mean:.3f}" if pd.isna(std) else f"{mean:.3f} +- {std:.3f}"
