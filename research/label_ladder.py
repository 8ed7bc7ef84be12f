"""What the weak labels lack (issue 41): the label ladder. The demo's stage 1 (U-Net, 64-pixel crops, 700 steps) trained
on hand labels restricted step by step to what the weak labels cover, and on the audio labels themselves, each with
several training seeds on a lake's training scans, scored on its test scans at the training width.

The rungs (hand labels diagnose only: nothing read off them becomes a setting):
- `hand@swaths`: hand labels on the pixels the audio labelled (the wheel swaths): coverage without the audio's errors;
- `hand@path-width`: those, and the hand route pixels of the driven path across its width (the route components
  within 4 m of the swaths that the swaths touch): the path's full width where the vehicle drove, nothing around it;
- `hand@track<R>m`: every hand label within R metres of the swaths (the path and what lies around the track);
- `hand@radar<R>m`: every hand label within R metres of the radar (dense near labels, driven or not);
- `hand`: every hand label (the reference's labels), with the masked loss and (`hand-pu`) with the reference's nnPU;
- `audio@swaths`: the audio labels with the masked loss (no unlabelled pixels), and `audio-pu`: the weak stage 1 as
  the product trains it (nnPU: the unlabelled pixels count);
- `grown`, `grown-pu`: a label-free factor, the audio labels grown by appearance (`grown_labels`), masked and nnPU;
- `hand-not-route@track12m`: hand labels on the swaths and the hand not-route labels within 12 m of the track (the
  ground about the track without the path's width or the other routes: how much of `hand@track12m` the not-route is);
- `unlike`, `unlike-pu`, `bright`, `bright-pu`: a label-free factor, the audio labels and not route where the ground
  within 12 m of the track looks unlike the route swaths, either side or only brighter (`unlike_labels`).
Hand rungs train with the masked, class-weighted loss (their labels are exact where given); each row also says how
many pixels a scan labels and their route share.

    .venv/bin/python research/label_ladder.py --lake data_lake --out research/results/label_ladder_seed0.jsonl
    .venv/bin/python research/label_ladder.py --table research/results/label_ladder_*.jsonl \\
        --steps-plot research/results/label_ladder_ceiling_steps.png
    .venv/bin/python research/label_ladder.py --labels data_lake /tmp/keepoff-seed1
    .venv/bin/python research/label_ladder.py --lake data_lake --out ... --rungs hand-pu --unet-width 16 --train-width 512

`--unet-width` and `--train-width` move the ceiling's model and resolution (item 1); a wider training width keeps the
crops and the elastic deformation at the same metres, so it costs the square of the ratio in pixels a step. `--polar`
(item 3's polar input) trains and predicts on range-azimuth images resampled from the stored Cartesian scans (a W x W
image: W azimuths, W range columns out to the square's corners; `to_polar`) and scores in the Cartesian frame.

One thread a process (run parks side by side); rows already in `--out` are not trained again.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import torch
from lakes import lake_splits, park_name
from looks import looks_images
from scipy import ndimage

from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE, UNKNOWN
from keepoff_dagster.presets import curriculum
from keepoff_dagster.resources.lake import DataLake
from keepoff_dagster.segmentation.config import StageConfig
from keepoff_dagster.segmentation.data import ScanSet, normalise
from keepoff_dagster.segmentation.decision import decide, share_cuts
from keepoff_dagster.segmentation.evaluation import threshold_predictions
from keepoff_dagster.segmentation.metrics import evaluate
from keepoff_dagster.segmentation.threshold import best_threshold_iou, smoothed_ring_normalised
from keepoff_dagster.segmentation.training import new_model, predict, train_stage

RUNGS = (
    "audio@swaths",
    "audio-pu",
    "hand@swaths",
    "hand@path-width",
    "hand@track1.2m",
    "hand@track3m",
    "hand@track6m",
    "hand@track12m",
    "hand@radar10m",
    "hand@radar20m",
    "hand",
    "hand-pu",
    "grown",
    "grown-pu",
    "hand-not-route@track12m",
    "unlike",
    "unlike-pu",
    "bright",
    "bright-pu",
)
PATH_REACH_M = 4.0  # a path is at most 6 m wide and the swaths lie on it: its width is within 4 m of them


def track_distance_m(scans: ScanSet) -> np.ndarray:
    """[n, W, W] metres from each pixel to the nearest audio-labelled pixel of its scan (inf on a scan without one)."""
    out = np.full(scans.labels.shape, np.inf, np.float32)
    for i, (labels, metres) in enumerate(zip(scans.labels, scans.resolutions, strict=True)):
        if (labels != UNKNOWN).any():
            out[i] = ndimage.distance_transform_edt(labels == UNKNOWN) * metres
    return out


def radar_distance_m(scans: ScanSet) -> np.ndarray:
    """[n, W, W] metres from each pixel to the radar at the scan's centre."""
    width = scans.labels.shape[-1]
    centre = (width - 1) / 2
    yy, xx = np.mgrid[:width, :width]
    pixels = np.hypot(yy - centre, xx - centre).astype(np.float32)
    return pixels[None] * scans.resolutions[:, None, None].astype(np.float32)


def driven_path_width(scans: ScanSet, near_track: np.ndarray) -> np.ndarray:
    """[n, W, W] bool: hand route pixels within `PATH_REACH_M` of the swaths, in route components a swath's hand route
    pixel lies in (the driven path across its width, not a parallel path nearby)."""
    out = np.zeros(scans.labels.shape, bool)
    for i, (hand, labels) in enumerate(zip(scans.hand_labels, scans.labels, strict=True)):
        components, _ = ndimage.label((hand == ROUTE) & near_track[i])
        driven = np.unique(components[(labels != UNKNOWN) & (hand == ROUTE)])
        out[i] = np.isin(components, driven[driven > 0])
    return out


def route_swath_bands(scans: ScanSet, box: int) -> Iterator[tuple[int, np.ndarray, float, float, float]]:
    """Each scan with 10 route-swath pixels or more: its index, its smoothed ring-normalised scan, and that scan's 10th
    and 90th percentile on the route swaths with half their difference (the route's band and the margin about it)."""
    for i, (image, labels) in enumerate(zip(scans.images, scans.labels, strict=True)):
        route = labels == ROUTE
        if route.sum() >= 10:
            smoothed = smoothed_ring_normalised(image, box)
            low, high = np.quantile(smoothed[route], [0.1, 0.9])
            yield i, smoothed, float(low), float(high), float(high - low) / 2


def unlike_route(smoothed: np.ndarray, low: float, high: float, margin: float, bright_only: bool) -> np.ndarray:
    """Where a smoothed scan lies beyond the route's band [low, high] by `margin`: above it, or either side."""
    above = smoothed > high + margin
    return above if bright_only else above | (smoothed < low - margin)


def grown_labels(scans: ScanSet, box: int, reach_m: float = PATH_REACH_M, around_m: float = 12.0) -> np.ndarray:
    """The audio labels grown by appearance, no hand label read (a label-free factor): route across the driven path's
    width (pixels within `reach_m` of the swaths whose smoothed scan lies within the scan's route swaths' 10th to 90th
    percentile, in components a route swath touches), and not route for what lies within `around_m` of the track and
    looks unlike the route (beyond that band by half its width); the audio's own labels kept where they are."""
    out = scans.labels.copy()
    distance = track_distance_m(scans)
    for i, smoothed, low, high, margin in route_swath_bands(scans, box):
        labels = scans.labels[i]
        components, _ = ndimage.label((smoothed >= low) & (smoothed <= high) & (distance[i] <= reach_m))
        touched = np.unique(components[labels == ROUTE])
        grown = np.isin(components, touched[touched > 0])
        # beyond the band, so never a grown pixel (those lie in it)
        unlike = unlike_route(smoothed, low, high, margin, bright_only=False) & (distance[i] <= around_m)
        unknown = labels == UNKNOWN
        out[i][unknown & grown] = ROUTE
        out[i][unknown & unlike] = NOT_ROUTE
    return out


def unlike_labels(scans: ScanSet, box: int, bright_only: bool, around_m: float = 12.0) -> np.ndarray:
    """The audio labels and, no hand label read (a label-free factor), not route for the ground within `around_m` of
    the track whose smoothed scan lies beyond the scan's route swaths' band by half its width (either side, or only
    brighter with `bright_only`): the not-route variety about the track that the swaths lack, no route grown."""
    out = scans.labels.copy()
    distance = track_distance_m(scans)
    for i, smoothed, low, high, margin in route_swath_bands(scans, box):
        unlike = unlike_route(smoothed, low, high, margin, bright_only)
        out[i][(scans.labels[i] == UNKNOWN) & unlike & (distance[i] <= around_m)] = NOT_ROUTE
    return out


def rung_labels(rung: str, scans: ScanSet, box: int = 5) -> np.ndarray:
    """The [n, W, W] uint8 labels a rung trains on (255 unlabelled)."""
    hand, audio = scans.hand_labels, scans.labels
    swaths = audio != UNKNOWN
    if rung in ("audio@swaths", "audio-pu"):
        return audio
    if rung in ("hand", "hand-pu"):
        return hand
    if rung in ("grown", "grown-pu"):
        return grown_labels(scans, box)
    if rung.removesuffix("-pu") in ("unlike", "bright"):
        return unlike_labels(scans, box, bright_only=rung.startswith("bright"))
    if rung == "hand@swaths":
        keep = swaths
    elif rung == "hand@path-width":
        keep = swaths | driven_path_width(scans, track_distance_m(scans) <= PATH_REACH_M)
    elif rung.startswith("hand@track"):
        keep = track_distance_m(scans) <= float(rung.removeprefix("hand@track").removesuffix("m"))
    elif rung.startswith("hand-not-route@track"):  # the swaths, and the not-route alone within R m of them
        near = track_distance_m(scans) <= float(rung.removeprefix("hand-not-route@track").removesuffix("m"))
        keep = swaths | ((hand == NOT_ROUTE) & near)
    elif rung.startswith("hand@radar"):
        keep = radar_distance_m(scans) <= float(rung.removeprefix("hand@radar").removesuffix("m"))
    else:
        raise SystemExit(f"label_ladder: no rung {rung!r} (known: {', '.join(RUNGS)})")
    return np.where(keep, hand, UNKNOWN).astype(np.uint8)


def stage_at(stage: StageConfig, train_width: int, preset_width: int) -> StageConfig:
    """`stage` at another training width, its crops and elastic deformation covering the same metres."""
    ratio = train_width / preset_width
    augment = stage.augment
    scaled = replace(
        augment, elastic_alpha_px=augment.elastic_alpha_px * ratio, elastic_sigma_px=augment.elastic_sigma_px * ratio
    )
    return replace(stage, crop=round(stage.crop * ratio), augment=scaled)


def polar_geometry(width: int) -> tuple[tuple[float, float], float]:
    """The Cartesian centre and the radius out to the square's corners that a W x W polar image spans."""
    return ((width - 1) / 2, (width - 1) / 2), width / np.sqrt(2)


def warp_polar(images: np.ndarray, flags: int) -> np.ndarray:
    """Each of [n, W, W] through cv2.warpPolar over `polar_geometry` with `flags` (linear in range, outliers filled)."""
    width = images.shape[-1]
    centre, radius = polar_geometry(width)
    flags |= cv2.WARP_POLAR_LINEAR | cv2.WARP_FILL_OUTLIERS
    return np.stack([cv2.warpPolar(image, (width, width), centre, radius, flags) for image in images])


def to_polar(images: np.ndarray, labels: bool = False) -> np.ndarray:
    """[n, W, W] Cartesian scans (float) or label masks (uint8, nearest) as [n, W, W] range-azimuth images: rows the
    azimuth, columns the range from the radar out to the corners; what lies outside the square is 0 (or unknown)."""
    if not labels:
        return warp_polar(images, cv2.INTER_LINEAR)
    shifted = warp_polar(images.astype(np.uint16) + 1, cv2.INTER_NEAREST)  # + 1: outside the square (0) is unknown
    return np.where(shifted == 0, UNKNOWN, shifted.astype(np.int32) - 1).astype(np.uint8)


def from_polar(polar: np.ndarray) -> np.ndarray:
    """[n, W, W] range-azimuth probabilities back in the Cartesian frame (bilinear), to score like every method."""
    return warp_polar(polar, cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)


def scores(probability: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Ranking (the best single threshold's IoU, an oracle) and the decision at p >= 0.5."""
    half = evaluate((probability >= 0.5).astype(np.uint8), truth)
    return {
        "ranking": best_threshold_iou(list(probability), list(truth))["iou"],
        "iou_at_half": half["route_iou"],
        "precision": half["precision"],
        "recall": half["recall"],
    }


def run(args: argparse.Namespace) -> None:
    torch.set_num_threads(1)
    lake = DataLake(root=str(Path(args.lake).resolve()))
    park = park_name(Path(lake.root))
    preset = curriculum("demo")
    width = args.train_width or preset.train_width
    unet = replace(preset.unet, width=args.unet_width or preset.unet.width)
    train, test = lake_splits(lake, width)
    bands = {mode: test.select(test.range_modes == mode) for mode in ("short", "long")}
    out = Path(args.out)
    done = set()
    if out.is_file():
        done = {run_key(r) for r in map(json.loads, out.read_text().splitlines())}
    if args.looks > 1:  # the inputs from registered looks (the oracle threshold on them too); the labels one scan's
        cache = Path(lake.root) / "research_looks"
        train = replace(train, images=looks_images(lake, train, args.looks, cache))
        bands = {mode: replace(s, images=looks_images(lake, s, args.looks, cache)) for mode, s in bands.items()}
    thresholds = {mode: threshold_predictions(s, preset.threshold_box)[1]["iou"] for mode, s in bands.items()}
    images = normalise(train.images)
    test_images = {mode: normalise(s.images) for mode, s in bands.items()}
    if args.polar:
        images, test_images = to_polar(images), {mode: to_polar(x) for mode, x in test_images.items()}
    back = from_polar if args.polar else np.asarray
    for rung in args.rungs:
        labels = rung_labels(rung, train, preset.threshold_box)
        labelled = labels != UNKNOWN
        coverage = {
            "labelled_per_scan": float(labelled.sum() / len(labels)),
            "route_share_of_labelled": float((labels == ROUTE).sum() / max(labelled.sum(), 1)),
            "not_route_per_scan": float((labels == NOT_ROUTE).sum() / len(labels)),
        }
        pu = rung.endswith("-pu")
        steps = preset.stage1.iterations * args.steps
        stage = stage_at(preset.stage1, width, preset.train_width)
        if args.polar:  # a turn of the scan is a shift along the azimuth rows there, not a rotation of the image
            stage = replace(stage, augment=replace(stage.augment, rotate=False))
        stage = replace(
            stage,
            iterations=steps,
            log_every=steps,
            route_prior=preset.stage1.route_prior if pu else 0.0,
        )
        framed = to_polar(labels, labels=True) if args.polar else labels
        for seed in args.seeds:
            row = {"park": park, "rung": rung, "seed": seed, "steps": steps, "looks": args.looks}
            row |= {"unet_width": unet.width, "train_width": width, "polar": args.polar}
            if run_key(row) in done:
                continue
            model = new_model(unet, seed)
            start = time.perf_counter()
            result = train_stage(model, images, framed, stage, seed=seed, groups=list(train.range_modes))
            seconds = time.perf_counter() - start
            row |= coverage | {"train_s": round(seconds, 1)}
            # the product's label-free decision: the cut above which the training scans' route share of the disc lies
            cuts = share_cuts(back(predict(model, images)), list(train.range_modes), preset.route_share)
            for weights in ("average", "last"):
                if weights == "last":
                    model.load_state_dict(result.last_iterate)
                for mode, scans in bands.items():
                    probability = back(predict(model, test_images[mode]))
                    figures = scores(probability, scans.hand_labels)
                    row |= {f"{mode}_{weights}_{k}": round(v, 4) for k, v in figures.items()}
                    if weights == "average":
                        decided = evaluate(decide(probability, cuts[mode]), scans.hand_labels)
                        row[f"{mode}_average_iou_at_share_cut"] = round(decided["route_iou"], 4)
                    if not args.polar:  # the control for polar input: a Cartesian model's output through the same resampling
                        resampled = from_polar(to_polar(probability))
                        row[f"{mode}_{weights}_ranking_resampled"] = round(scores(resampled, scans.hand_labels)["ranking"], 4)
            row |= {f"{mode}_oracle_threshold": round(v, 4) for mode, v in thresholds.items()}
            with out.open("a") as sink:
                sink.write(json.dumps(row) + "\n")
            print(json.dumps(row), flush=True)


# what runs from before these settings trained with
DEFAULTS = {"looks": 1, "unet_width": 8, "train_width": 256, "polar": False}
RUN_KEYS = ("rung", "seed", "steps", *DEFAULTS)  # what makes a run (a park's)


def run_key(row: dict) -> tuple:
    """What makes a run: its rung, seed, steps, looks, U-Net width, training width and frame."""
    row = DEFAULTS | row
    return tuple(row[k] for k in RUN_KEYS)


def read_rows(paths: list[str]) -> pd.DataFrame:
    """The runs of the JSON-lines files, a row each (runs from before a setting ran at its default); a run in two files
    (a rerun that scores more figures; training is deterministic) counts once, as the later file has it. A lake's
    park is named by its simulation's preset and seed alone, so parks simulated with other settings are tabled apart."""
    rows = pd.DataFrame([DEFAULTS | json.loads(line) for p in paths for line in Path(p).read_text().splitlines()])
    return rows.drop_duplicates(["park", *RUN_KEYS], keep="last")


def steps_plot(paths: list[str], out: Path) -> None:
    """The ceiling over steps (item 1): short- and long-range ranking of the hand rungs against stage 1's steps, a
    panel a park, each run a point and each rung's seed mean a line, the oracle threshold dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_rows(paths)
    rows = rows[rows["rung"].isin(["hand", "hand-pu"]) & (rows[list(DEFAULTS)] == pd.Series(DEFAULTS)).all(axis=1)]
    parks = sorted(rows["park"].unique())
    figure, axes = plt.subplots(1, len(parks), figsize=(5 * len(parks), 4), sharey=True, squeeze=False)
    for axis, park in zip(axes[0], parks, strict=True):
        runs = rows[rows["park"] == park]
        styles = {("hand", "short"): "C0-", ("hand-pu", "short"): "C1-", ("hand", "long"): "C0:", ("hand-pu", "long"): "C1:"}
        for (rung, band), style in styles.items():
            of = runs[runs["rung"] == rung]
            figure_name = f"{band}_average_ranking"
            axis.plot(of["steps"], of[figure_name], style[:2] + "o", alpha=0.4, linestyle="none")
            means = of.groupby("steps")[figure_name].mean()
            label = f"{band}, {'masked loss' if rung == 'hand' else 'nnPU (the reference)'}"
            axis.plot(means.index, means.values, style, label=label)
        axis.axhline(runs["short_oracle_threshold"].iloc[0], color="grey", linestyle="--", label="short, oracle threshold")
        axis.set(xscale="log", title=park, xlabel="stage 1 steps (crops of 64, batch 32)", ylabel="ranking (best-threshold IoU)")
        axis.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    figure.suptitle("Hand labels, the demo's U-Net: the ceiling over steps")
    figure.tight_layout()
    figure.savefig(out, dpi=100)
    print(out)


def cell(values: pd.Series) -> str:
    """Mean +- sd over seeds (n/a where no run has the figure; sd 0 for one run)."""
    if values.empty:
        return "n/a"
    return f"{values.mean():.3f} +- {values.std(ddof=1) if len(values) > 1 else 0:.3f}"


def table(paths: list[str]) -> None:
    """Mean +- sd over seeds a park and rung, of the weight average's figures (the model the product keeps)."""
    rows = read_rows(paths)
    figures = ["short_average_ranking", "short_average_iou_at_half", "long_average_ranking", "short_last_ranking"]
    figures += [f for f in ("short_average_iou_at_share_cut", "long_average_iou_at_share_cut") if f in rows]  # since stop 59
    order = {rung: i for i, rung in enumerate(RUNGS)}
    for (park, width), runs in rows.groupby(["park", "train_width"]):  # the oracle threshold is the resolution's
        oracle = runs["short_oracle_threshold"].iloc[0], runs["long_oracle_threshold"].iloc[0]
        print(f"\n{park} at {width} px: the oracle threshold on the smoothed scan {oracle[0]:.3f} short, {oracle[1]:.3f} long\n")
        print(
            "| labels | steps | looks | U-Net width | training width | polar | seeds | labelled px a scan (route share) | "
            + " | ".join(figures)
            + " | train s |"
        )
        print("| --- " * (len(figures) + 9) + "|")
        keys = [k for k in RUN_KEYS if k != "seed"]  # a row a setting, its seeds pooled
        groups = sorted(runs.groupby(keys), key=lambda g: (order.get(g[0][0], 99), *g[0][1:]))
        for (rung, steps, looks, unet_width, train_width, polar), runs_of in groups:
            cells = [cell(runs_of[f].dropna()) for f in figures]
            coverage = f"{runs_of['labelled_per_scan'].iloc[0]:.0f} ({runs_of['route_share_of_labelled'].iloc[0]:.2f})"
            seconds = runs_of["train_s"].mean()
            setting = f"{rung} | {steps} | {looks} | {unet_width} | {train_width} | {'yes' if polar else 'no'}"
            print(f"| {setting} | {len(runs_of)} | {coverage} | " + " | ".join(cells) + f" | {seconds:.0f} |")


def label_quality(lakes: list[str], rungs: list[str]) -> None:
    """Each rung's labels on each lake's training scans: pixels a scan, and the share of its route and not-route labels
    that the hand labels agree with (1 for the hand rungs; the audio's errors; how wrong growing by appearance is)."""
    print("| park | labels | labelled px a scan | route px a scan (right) | not-route px a scan (right) |")
    print("| --- | --- | --- | --- | --- |")
    for given in lakes:
        lake = DataLake(root=str(Path(given).resolve()))
        train, _ = lake_splits(lake, curriculum("demo").train_width)
        known = train.hand_labels != UNKNOWN
        for rung in [r for r in rungs if not r.endswith("-pu")]:  # a -pu rung labels as its masked twin
            labels = rung_labels(rung, train)
            route, not_route = (labels == ROUTE) & known, (labels == NOT_ROUTE) & known
            right = [(train.hand_labels[m] == value).mean() for m, value in ((route, ROUTE), (not_route, NOT_ROUTE))]
            print(
                f"| {park_name(Path(lake.root))} | {rung} | {(labels != UNKNOWN).sum() / len(labels):.0f} "
                f"| {route.sum() / len(labels):.0f} ({right[0]:.3f}) | {not_route.sum() / len(labels):.0f} ({right[1]:.3f}) |"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lake", help="a lake with labelled_radar_shards (make demo; research/park_lake.py)")
    parser.add_argument("--out", help="the JSON-lines file the runs are appended to")
    parser.add_argument("--rungs", nargs="+", default=list(RUNGS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=1, help="stage 1's iterations times this")
    parser.add_argument("--looks", type=int, default=1, help="the input from this many registered scans (looks.py)")
    parser.add_argument("--unet-width", type=int, default=0, help="the U-Net's first-level channels (0: the preset's)")
    parser.add_argument("--train-width", type=int, default=0, help="the scans' width to train and score at (0: the preset's)")
    parser.add_argument("--polar", action="store_true", help="train and predict on range-azimuth images (to_polar)")
    parser.add_argument("--table", nargs="+", help="summarise these JSON-lines files instead of training")
    parser.add_argument("--labels", nargs="+", metavar="LAKE", help="each rung's labels against the hand labels, no training")
    parser.add_argument("--steps-plot", type=Path, metavar="PNG", help="with --table: the hand rungs' ranking over steps")
    args = parser.parse_args()
    if args.table:
        table(args.table)
        if args.steps_plot:
            steps_plot(args.table, args.steps_plot)
    elif args.labels:
        label_quality(args.labels, args.rungs)
    else:
        if not args.lake or not args.out:
            parser.error("--lake and --out are needed to train")
        run(args)


if __name__ == "__main__":
    main()
