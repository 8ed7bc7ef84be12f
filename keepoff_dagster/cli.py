"""The `keepoff` console script (formats.md section 6)."""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from keepoff_dagster.formats import BadDataError

Handler = Callable[[argparse.Namespace], int]


def _simulate(args: argparse.Namespace) -> int:
    """Write a simulated dataset (and its preview) in the real sensor formats."""
    from pydantic import ValidationError

    from keepoff_dagster.sim import parse_override, preset, simulate
    from keepoff_dagster.sim.preview import write_preview

    try:
        config = preset(args.preset, dict(parse_override(item) for item in args.set))
    except (ValidationError, ValueError) as error:
        first = str(error).splitlines()
        print(f"keepoff simulate: bad configuration: {' '.join(first[:3])}", file=sys.stderr)
        return 2
    started = time.perf_counter()
    results = simulate(config, args.out, seed=args.seed, workers=args.workers)
    sequences = [r for r in results if "sequence_id" in r]
    print(f"simulated preset {args.preset} (seed {args.seed}) into {args.out} in {time.perf_counter() - started:.0f} s:")
    print(f"  terrain audio: {len(results) - len(sequences)} sessions")
    for r in sequences:
        gravel = 100 * float(r["gravel_share"])
        print(f"  {r['split']}/{r['sequence_id']}: {r['scans']} scans, wheels on gravel {gravel:.0f}% of the time")
    if args.preview:
        print(f"  preview: {write_preview(args.out, Path(args.out) / 'preview.png')}")
    return 0


def _classify_audio(args: argparse.Namespace) -> int:
    """Terrain of every clip of a WAV, per channel, as CSV (formats.md section 6)."""
    from keepoff_dagster.audio.dataset import classify_samples
    from keepoff_dagster.audio.model import from_artifact, load_artifact
    from keepoff_dagster.formats import read_wav
    from keepoff_dagster.formats.errors import atomic_path
    from keepoff_dagster.resources.lake import default_lake_root

    model_path = Path(args.model) if args.model else Path(default_lake_root()) / "assets" / "audio_terrain_classifier.pt"
    if not model_path.is_file():
        print(
            f"keepoff classify-audio: {model_path}: no classifier (materialise audio_terrain_classifier or pass --model)",
            file=sys.stderr,
        )
        return 2
    model, config = from_artifact(load_artifact(model_path))
    config = {**config, "clip_s": args.clip}
    samples, rate = read_wav(args.wav, sample_rate=int(config["features"]["sample_rate"]))
    stem = Path(args.wav).stem
    start_us = int(stem) if stem.isdigit() else 0
    predictions = classify_samples(model, config, samples, rate, start_us)
    with atomic_path(args.out) as tmp:
        predictions.to_csv(tmp, index=False, float_format="%.5f")
    counts = predictions["terrain"].value_counts().to_dict()
    print(f"{args.wav}: {len(predictions)} clips of {args.clip} s ({counts}) -> {args.out}")
    return 0


def _registered_model(lake: Path) -> Path:
    """The model file of the registry's champion in the lake's MLflow store; else, said on stderr, the lake's stage-2 model."""
    database = lake / "mlflow" / "mlflow.db"
    if database.is_file():
        import mlflow

        from keepoff_dagster.assets.evaluation import ALIAS, MODEL_NAME

        uri = f"sqlite:///{database}"
        try:  # no registered model, or none with the alias: an MlflowException
            version = mlflow.MlflowClient(uri).get_model_version_by_alias(MODEL_NAME, ALIAS)
        except mlflow.exceptions.MlflowException:
            version = None
        if version is not None:
            folder = mlflow.artifacts.download_artifacts(version.source, tracking_uri=uri)
            print(f"keepoff segment: model {MODEL_NAME}@{ALIAS} (version {version.version})", file=sys.stderr)
            return Path(folder) / "stage2_route_model.pt"
    fallback = lake / "assets" / "stage2_route_model.pt"
    print(f"keepoff segment: no registered model in {lake}; using the lake's stage-2 model {fallback}", file=sys.stderr)
    return fallback


def _segment(args: argparse.Namespace) -> int:
    """A route mask and an overlay PNG a scan, named by the scan's timestamp (formats.md sections 5 and 6)."""
    import cv2
    import numpy as np

    from keepoff_dagster.formats import read_scan
    from keepoff_dagster.formats.errors import write_bytes_atomic
    from keepoff_dagster.formats.masks import write_mask
    from keepoff_dagster.resources.lake import default_lake_root
    from keepoff_dagster.segmentation.inference import range_resolution_for, segment
    from keepoff_dagster.segmentation.unet import from_artifact, load_artifact
    from keepoff_dagster.viz import overlay

    source = Path(args.scans)
    if not source.exists():
        raise BadDataError(source, "no such scan or folder")
    scans = sorted(source.glob("*.png")) if source.is_dir() else [source]
    if source.is_dir() and not scans and (source / "radar").is_dir():
        scans = sorted((source / "radar").glob("*.png"))
    if not scans:
        raise BadDataError(source, "no scan PNGs in the folder")
    range_resolution = args.range_resolution or range_resolution_for(source)
    if range_resolution is None:
        print(f"keepoff segment: {source}: no sequence.json beside the scans; give --range-resolution", file=sys.stderr)
        return 2
    model_path = Path(args.model) if args.model else _registered_model(Path(default_lake_root()))
    if not model_path.is_file():
        print(f"keepoff segment: {model_path}: no model (materialise stage2_route_model or pass --model)", file=sys.stderr)
        return 2
    model, config = from_artifact(load_artifact(model_path))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    route_share = []
    for path in scans:
        scan = read_scan(path)
        mask, image = segment(model, int(config["train_width"]), scan, range_resolution, args.cart_width, args.cart_resolution)
        write_mask(out / f"{scan.timestamp_us}.png", mask)
        ok, encoded = cv2.imencode(".png", overlay(image, mask)[:, :, ::-1])  # RGB -> OpenCV's BGR
        if not ok:
            raise RuntimeError("OpenCV failed to encode the overlay")
        write_bytes_atomic(out / f"{scan.timestamp_us}_overlay.png", encoded.tobytes())
        known = mask != 255
        route_share.append(float((mask[known] == 1).mean()) if known.any() else 0.0)
    seconds = time.perf_counter() - started
    print(f"{len(scans)} scans segmented in {seconds:.1f} s (route share {np.mean(route_share):.3f}) -> {out}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    """Pixel accuracy, route IoU, precision and recall of predicted masks against true ones, matched by file name."""
    import json

    from keepoff_dagster.formats.masks import read_mask
    from keepoff_dagster.segmentation.metrics import confusion, scores

    truths = sorted(p for p in Path(args.gt_dir).glob("*.png") if not p.stem.endswith("_overlay"))
    if not truths:
        raise BadDataError(args.gt_dir, "no mask PNGs to evaluate against")
    total = {"tp": 0, "fp": 0, "fn": 0, "tn": 0}
    for truth_path in truths:
        predicted_path = Path(args.pred_dir) / truth_path.name
        if not predicted_path.is_file():
            raise BadDataError(predicted_path, f"no prediction for {truth_path.name}")
        truth = read_mask(truth_path)
        predicted = read_mask(predicted_path)
        if predicted.shape != truth.shape:
            raise BadDataError(
                predicted_path,
                f"mask is {predicted.shape[1]} x {predicted.shape[0]}, the truth {truth_path.name} "
                f"is {truth.shape[1]} x {truth.shape[0]}",
            )
        for key, value in confusion(predicted, truth).items():
            total[key] += value
    print(json.dumps({**scores(total), "masks": len(truths), **total}, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="keepoff", description="Permissible driving routes from radar, with weak audio supervision."
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    simulate = commands.add_parser("simulate", help="write a simulated park dataset (terrain_audio/, train/, test/)")
    simulate.add_argument("--preset", choices=("tiny", "demo", "paper"), default="demo")
    simulate.add_argument("--out", required=True, help="raw area to write, e.g. data_lake/raw")
    simulate.add_argument("--seed", type=int, default=0)
    simulate.add_argument("--preview", action="store_true", help="also write preview.png beside the data")
    simulate.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override a preset field, e.g. radar.gravel_db=-3 (repeatable)",
    )
    simulate.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="parallel processes")
    simulate.set_defaults(handler=_simulate)

    classify = commands.add_parser("classify-audio", help="terrain of each clip of a wheel-microphone WAV, per channel")
    classify.add_argument("wav")
    classify.add_argument("--out", required=True, help="CSV: t_start_us,t_end_us,channel,terrain,p_grass,p_gravel,p_asphalt")
    classify.add_argument("--clip", type=float, default=0.5, help="clip length in seconds")
    classify.add_argument("--model", help="classifier file (default: the data lake's latest)")
    classify.set_defaults(handler=_classify_audio)

    segment = commands.add_parser("segment", help="route mask and overlay PNGs of radar scans")
    segment.add_argument("scans", metavar="PNG_OR_DIR")
    segment.add_argument("--out", required=True)
    segment.add_argument("--model", help="model file (default: the registered champion, else the lake's stage-2 model)")
    segment.add_argument("--cart-width", type=int, default=512)
    segment.add_argument("--cart-resolution", type=float, default=0.2)
    segment.add_argument("--range-resolution", type=float, help="metres a bin (default: from sequence.json)")
    segment.set_defaults(handler=_segment)

    evaluate = commands.add_parser("evaluate", help="pixel accuracy, route IoU, precision and recall as JSON")
    evaluate.add_argument("pred_dir")
    evaluate.add_argument("gt_dir")
    evaluate.set_defaults(handler=_evaluate)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; bad input gives one line on stderr and a non-zero exit."""
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except BadDataError as error:
        print(f"keepoff {args.command}: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
