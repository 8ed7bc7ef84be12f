"""The `keepoff` console script (docs/formats.md section 6)."""

from __future__ import annotations

import argparse
import functools
import math
import os
import signal
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from keepoff_dagster import presets
from keepoff_dagster.formats import BadDataError, RadarScan, read_scan
from keepoff_dagster.formats.errors import DataWarning
from keepoff_dagster.formats.files import FolderBusyError, ForeignFolderError
from keepoff_dagster.formats.limits import TooLargeError
from keepoff_dagster.formats.sequence import RANGE_MODES
from keepoff_dagster.mapping.grid import RouteMapConfig

Handler = Callable[[argparse.Namespace], int]


INTERNAL_ERROR = "internal error"  # the one line of a fault that no rule above caught: a bug to report, not bad input


class RefusedError(Exception):
    """A request that would lose data or cannot be what the user meant: exit 2, one line, nothing written."""


def _file_ids(paths: Iterable[Path]) -> set[tuple[int, int]]:
    """(device, inode) of each existing file: every name of one file (`.`, `..`, symlinks, hard links) shares it."""
    return {(s.st_dev, s.st_ino) for s in (p.stat() for p in paths if p.exists())}


def _refuse_overwriting(inputs: set[tuple[int, int]], outputs: Iterable[Path]) -> None:
    """Refuse when an output path names one of the `inputs` files (their `_file_ids`)."""
    for output in outputs:
        if _file_ids([output]) & inputs:
            raise RefusedError(f"{output}: would overwrite an input; choose another --out")


def _number(kind: type, test: Callable[[float], bool], wanted: str) -> Callable[[str], float]:
    """An argparse type: `kind` parsed from the text and `test`ed, else argparse's one-line usage error. Every numeric
    flag takes one: its bounds, and `wanted` says them and why (a test holds every flag to it)."""

    def parse(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value) or not test(value):
            raise argparse.ArgumentTypeError(f"{text!r}: must be {wanted}")
        return value

    parse.wanted = wanted  # type: ignore[attr-defined]
    return parse


_workers = _number(int, lambda v: 0 < v <= 1024, "a whole number from 1 to 1024 (processes; capped by the cores and jobs)")
# Labels come at 2 Hz: a clip much over a minute spans many terrains, and its features stop fitting memory.
_clip_s = _number(float, lambda v: 0 < v <= 60, "seconds above 0 and at most 60")
# A Navtech bin is 4 to 18 cm: a millimetre to 10 m holds every radar with room.
_metres_a_bin = _number(float, lambda v: 0.001 <= v <= 10, "metres from 0.001 to 10 (a Navtech bin is 0.04 to 0.18)")
# |log-odds| 50 is a probability of 1 - 2e-22; beyond it a cell's evidence only overflows a float.
_log_odds_bound = _number(float, lambda v: 0 < v <= 50, "above 0 and at most 50 (log-odds 50: p = 1 - 2e-22)")
_seed = _number(int, lambda v: 0 <= v < 2**32, "a whole number from 0 to 2**32 - 1 (what NumPy takes as a seed)")
# A Navtech scan holds 3768 bins a side of the radar: beyond 8192 px across, pixels only interpolate the same bins.
_cart_width = _number(int, lambda v: 0 < v <= 8192, "a whole number of pixels from 1 to 8192 (twice a scan's bins and more)")
# Finer than a millimetre resolves nothing a radar bin (4 to 18 cm) can see; 20 km holds any park drive.
_metres_a_pixel = _number(float, lambda v: 0.001 <= v <= 100, "metres from 0.001 to 100")
_map_extent = _number(float, lambda v: 0 < v <= 20_000, "metres above 0 and at most 20000 (a park drive, with room)")


def _simulate(args: argparse.Namespace) -> int:
    """Write a simulated dataset (and its preview) in the real sensor formats."""
    from pydantic import ValidationError

    from keepoff_dagster.sim.config import parse_override
    from keepoff_dagster.sim.dataset import SimulationOutputError, simulate, worker_processes
    from keepoff_dagster.sim.preview import write_preview

    try:
        config = presets.simulation(args.preset, dict(parse_override(item) for item in args.set))
    except (ValidationError, ValueError) as error:
        first = str(error).splitlines()
        print(f"keepoff simulate: bad configuration: {' '.join(first[:3])}", file=sys.stderr)
        return 2
    workers, capped = worker_processes(config, args.workers)
    if capped:
        print(f"keepoff simulate: {workers} worker processes ({capped})", file=sys.stderr)
    started = time.perf_counter()
    try:
        # a link is followed: the folder it points to is the raw area, and the link stays (as for every --out)
        results = simulate(config, Path(args.out).resolve(), seed=args.seed, workers=workers, force=args.force)
    except SimulationOutputError as error:  # raised before anything is written
        raise RefusedError(str(error)) from error
    sequences = [r for r in results if "sequence_id" in r]
    print(f"simulated preset {args.preset} (seed {args.seed}) into {args.out} in {time.perf_counter() - started:.0f} s:")
    print(f"  terrain audio: {len(results) - len(sequences)} sessions")
    for r in sequences:
        gravel = 100 * float(r["gravel_share"])
        print(f"  {r['split']}/{r['sequence_id']}: {r['scans']} scans, wheels on gravel {gravel:.0f}% of the time")
    if args.preview:
        print(f"  preview: {write_preview(args.out, Path(args.out) / 'preview.png', config.cartesian)}")
    return 0


def _classify_audio(args: argparse.Namespace) -> int:
    """Terrain of every clip of a WAV, per channel, as CSV (docs/formats.md section 6)."""
    from keepoff_dagster.audio.dataset import classify_samples
    from keepoff_dagster.audio.model import from_artifact, load_artifact, shortest_clip_s
    from keepoff_dagster.formats import read_wav
    from keepoff_dagster.formats.files import atomic_path
    from keepoff_dagster.resources.lake import DataLake

    wav, out = Path(args.wav), Path(args.out)
    model_path = Path(args.model) if args.model else DataLake().asset_file("audio_terrain_classifier", extension=".pt")
    _refuse_overwriting(_file_ids([wav, model_path]), [out])
    if not model_path.exists():
        raise RefusedError(f"{model_path}: no classifier (materialise audio_terrain_classifier or pass --model)")
    model, config = from_artifact(load_artifact(model_path))
    learnt, clip = float(config["clip_s"]), args.clip or float(config["clip_s"])
    shortest = shortest_clip_s(config)
    if clip < shortest:
        raise RefusedError(
            f"--clip {clip:g}: shorter than the {shortest:.3f} s the classifier {model_path} can take "
            f"(its {config['cnn']['blocks']} pooling blocks each halve the feature frames)"
        )
    if clip != learnt:
        say = f"keepoff classify-audio: warning: {model_path} learnt from {learnt:g} s clips; {clip:g} s is untried"
        print(say, file=sys.stderr)
    config = {**config, "clip_s": clip}
    rate = int(config["features"]["sample_rate"])
    samples, rate = read_wav(wav, sample_rate=rate, min_rate=rate)
    if samples.shape[0] < round(clip * rate):
        raise BadDataError(wav, f"{samples.shape[0] / rate:.3f} s of audio, shorter than one {clip:g} s clip")
    start_us = int(wav.stem) if wav.stem.isdigit() else 0  # the times: the file name's, as the recorder names its WAVs
    if not wav.stem.isdigit():
        say = f"keepoff classify-audio: {wav.name} is not named by its start time (microseconds): times count from 0"
        print(say, file=sys.stderr)
    predictions = classify_samples(model, config, samples, rate, start_us)
    with atomic_path(out) as tmp:
        predictions.to_csv(tmp, index=False, float_format="%.5f")
    counts = predictions["terrain"].value_counts().to_dict()
    clips, channels = predictions["t_start_us"].nunique(), predictions["channel"].nunique()
    print(f"{wav}: {clips} clips of {clip:g} s on {channels} channels ({counts}) -> {out}")
    return 0


def _registered_model(command: str) -> Path:
    """The model file of the registry's champion in the lake's MLflow store; else, said on stderr, the lake's stage-2 model."""
    from keepoff_dagster.resources.lake import DataLake
    from keepoff_dagster.resources.mlflow import ALIAS, MODEL_NAME, MlflowTracking, download_champion

    lake = DataLake()
    tracking = MlflowTracking(lake=lake)
    if tracking.has_store():
        champion = download_champion(tracking.resolved_tracking_uri())
        if champion is not None:
            print(f"keepoff {command}: model {MODEL_NAME}@{ALIAS} (version {champion[1]})", file=sys.stderr)
            return champion[0]
    fallback = lake.asset_file("stage2_route_model", extension=".pt")
    print(f"keepoff {command}: no registered model in {lake.root}; using the lake's stage-2 model {fallback}", file=sys.stderr)
    return fallback


def _scans_to_segment(source: Path) -> tuple[list[Path], Callable[[Path], RadarScan], float | None, str | None]:
    """The scan files of PNG_OR_DIR, a reader that checks each against its sequence.json, and the range resolution and
    range mode there.

    Inside a sequence (its folder, its radar/ folder or one of its scans) every scan must have
    the azimuths and range bins sequence.json gives, and the sequence's radar.timestamps must
    agree with radar/; a loose folder of PNGs is read as it is.
    """
    from keepoff_dagster.formats import Sequence

    if not source.exists():
        raise BadDataError(source, "no such scan or folder")
    root = next((f for f in (source, source.parent, source.parent.parent) if (f / "sequence.json").is_file()), None)
    if root is None:
        folder = source / "radar" if source.is_dir() and (source / "radar").is_dir() else source
        scans = sorted(folder.glob("*.png")) if folder.is_dir() else [source]
        return scans, read_scan, None, None
    sequence = Sequence(root)
    radar = sequence.config.radar
    scans = [sequence.scan_path(t) for t in sequence.scan_timestamps] if source.is_dir() else [source]
    read = functools.partial(read_scan, num_azimuths=radar.num_azimuths, num_bins=radar.num_bins)
    return scans, read, radar.range_resolution_m, radar.range_mode


def _check_output_name(path: Path, timestamp_us: int, written: dict[int, Path]) -> None:
    """A scan's outputs are named by its embedded timestamp (the first azimuth's, which Oxford's file names are):
    BadDataError for a file named by another timestamp, or holding the timestamp of a scan already segmented (its
    masks would replace that scan's); else `path` is recorded in `written`."""
    if path.stem.isdigit() and int(path.stem) != timestamp_us:
        raise BadDataError(path, f"named {path.stem}, but the scan's embedded timestamp is {timestamp_us}")
    if timestamp_us in written:
        raise BadDataError(
            path, f"holds timestamp {timestamp_us}, as {written[timestamp_us].name} does; its mask would replace that scan's"
        )
    written[timestamp_us] = path


def _segment(args: argparse.Namespace) -> int:
    """A route mask and an overlay PNG a scan, named by the scan's timestamp (docs/formats.md sections 5 and 6).

    A bad scan among good ones is named at the end (exit 1); the good ones are still segmented.
    """
    import numpy as np

    from keepoff_dagster.formats.files import owned_folder, write_bytes_atomic
    from keepoff_dagster.formats.masks import ROUTE, UNKNOWN, write_mask
    from keepoff_dagster.formats.png import encode_image
    from keepoff_dagster.segmentation.decision import mode_cut
    from keepoff_dagster.segmentation.inference import segment
    from keepoff_dagster.segmentation.runtime import for_scans
    from keepoff_dagster.segmentation.unet import from_artifact, load_artifact
    from keepoff_dagster.viz import overlay

    source, out = Path(args.scans), Path(args.out)
    scans, read, sequence_resolution, sequence_mode = _scans_to_segment(source)
    if not scans:
        raise BadDataError(source, "no scan PNGs in the folder")
    if out.resolve() in {p.parent.resolve() for p in scans}:
        raise RefusedError(f"{out}: the input scans' folder; masks would land among (and replace) them, choose another --out")
    if args.range_resolution and sequence_resolution and not math.isclose(args.range_resolution, sequence_resolution):
        raise RefusedError(
            f"--range-resolution {args.range_resolution:g}: the sequence's sequence.json says {sequence_resolution:g} m a "
            "bin; every scan would be drawn at the wrong range (leave the flag out)"
        )
    range_resolution = args.range_resolution or sequence_resolution
    if range_resolution is None:
        raise RefusedError(f"{source}: no sequence.json beside the scans; give --range-resolution")
    model_path = Path(args.model) if args.model else _registered_model("segment")
    if not model_path.exists():
        raise RefusedError(f"{model_path}: no model (materialise stage2_route_model or pass --model)")
    model, config = from_artifact(load_artifact(model_path))
    width, views = int(config["train_width"]), int(config.get("views", 1))
    model = for_scans(model, "cpu", width, width, pixels=len(scans) * width**2 * views)  # the scans segmented one by one
    cut = mode_cut(config.get("route_cuts"), args.range_mode or sequence_mode or RANGE_MODES[0])
    started = time.perf_counter()
    route_share, bad, written, renamed = [], [], {}, []
    with owned_folder(out, "segment") as staging:  # new, empty or an earlier segment's: replaced whole at the end
        for path in scans:
            try:
                scan = read(path)
                _check_output_name(path, scan.timestamp_us, written)
            except BadDataError as error:
                bad.append(error)
                continue
            if path.stem != str(scan.timestamp_us):
                renamed.append(f"{path.name} -> {scan.timestamp_us}.png")
            mask, image = segment(
                model, width, scan, range_resolution, args.cart_width, args.cart_resolution, views=views, cut=cut
            )
            write_mask(staging / f"{scan.timestamp_us}.png", mask)
            overlay_png = encode_image(overlay(image, mask)[:, :, ::-1], "the overlay")  # RGB -> BGR
            write_bytes_atomic(staging / f"{scan.timestamp_us}_overlay.png", overlay_png)
            known = mask != UNKNOWN
            route_share.append(float((mask[known] == ROUTE).mean()) if known.any() else 0.0)
    seconds = time.perf_counter() - started
    share = f"route share {np.mean(route_share):.3f}" if route_share else "none written"
    print(f"{len(route_share)} of {len(scans)} scans segmented in {seconds:.1f} s ({share}) -> {out}")
    if renamed:
        print(
            f"keepoff segment: {len(renamed)} scans are not named by their timestamp; a mask is named by the scan's "
            f"embedded timestamp ({', '.join(renamed[:3])}{', ...' if len(renamed) > 3 else ''})",
            file=sys.stderr,
        )
    for error in bad:
        print(f"keepoff segment: {error}", file=sys.stderr)
    if bad and len(scans) > 1:
        print(f"keepoff segment: {len(bad)} of {len(scans)} scans could not be read, or were refused (above)", file=sys.stderr)
    return 1 if bad else 0


def _per_range_mode(value: float | None, defaults: dict[str, float]) -> dict[str, float]:
    """A flag's one value for every range mode, or the per-mode defaults when it is not given."""
    return {mode: value for mode in defaults} if value else defaults


def _route_map(args: argparse.Namespace) -> int:
    """A drive's route map in the ROS map_server layout: its GPS and VO fused, every scan segmented and fused.

    Where the sequence carries the simulator's world truth the map is scored too (evaluation.json).
    """
    import dataclasses
    import json

    from keepoff_dagster.formats import Sequence
    from keepoff_dagster.formats.cartesian import CartesianConfig
    from keepoff_dagster.formats.files import owned_folder, write_text_atomic
    from keepoff_dagster.mapping.drive import map_drive, save_drive_map
    from keepoff_dagster.segmentation.unet import from_artifact, load_artifact
    from keepoff_dagster.trajectory.fusion import fuse_recording
    from keepoff_dagster.trajectory.geodesy import LocalFrame

    source, out = Path(args.sequence), Path(args.out)
    if not (source / "sequence.json").is_file():
        raise BadDataError(source, "not a sequence folder (no sequence.json)")
    if out.resolve() == source.resolve() or source.resolve() in out.resolve().parents:
        raise RefusedError(f"{out}: inside the sequence {source}; the map goes beside the recording, choose another --out")
    sequence = Sequence(source)
    model_path = Path(args.model) if args.model else _registered_model("route-map")
    if not model_path.exists():
        raise RefusedError(f"{model_path}: no model (materialise stage2_route_model or pass --model)")
    model, config = from_artifact(load_artifact(model_path))
    origin = sequence.config.origin
    fused, _ = fuse_recording(sequence.gps(), sequence.vo(), LocalFrame(origin.latitude, origin.longitude, origin.altitude))
    defaults, geometry = RouteMapConfig(), presets.STORED
    route_config = dataclasses.replace(
        defaults, resolution_m=_per_range_mode(args.resolution, defaults.resolution_m), extent_m=args.extent, clamp=args.clamp
    )
    cartesian = CartesianConfig(args.cart_width, _per_range_mode(args.cart_resolution, geometry.resolution_m))
    started = time.perf_counter()
    drive = map_drive(
        sequence,
        fused,
        model,
        int(config["train_width"]),
        cartesian,
        route_config,
        views=int(config.get("views", 1)),
        route_cuts=config.get("route_cuts"),
    )
    with owned_folder(out, "route-map") as staging:  # new, empty or an earlier route-map's: replaced whole at the end
        save_drive_map(staging, drive, origin, route_config.route_threshold)
        if drive.scores is not None:
            scores = {k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in drive.scores.items()}
            write_text_atomic(staging / "evaluation.json", json.dumps(scores, indent=2, allow_nan=False) + "\n")
    yaml_path = out / "route_map.yaml"
    route_map = drive.route_map
    print(
        f"{drive.sequence_id}: {len(drive.track)} scans fused in {time.perf_counter() - started:.1f} s into "
        f"{route_map.shape[1]} x {route_map.shape[0]} cells of {route_map.resolution:g} m "
        f"({route_map.observed.mean():.0%} observed) -> {yaml_path}"
    )
    if drive.scores is not None:
        print(
            f"  against the world truth: route IoU fused {drive.scores['fused_route_iou']:.3f}, single scans "
            f"{drive.scores['single_scan_route_iou']:.3f}; shadow false routes {scores['shadow_false_routes_fused']} fused, "
            f"{scores['shadow_false_routes_single']} single -> {out / 'evaluation.json'}"
        )
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    """Pixel accuracy, route IoU, precision and recall of predicted masks against true ones, matched by file name.

    Known pixels a prediction leaves unknown (255) count as wrong, and are reported; ratios with
    no pixels are null; predictions with no true mask are listed, not silently dropped. The same
    figures per band of distance from the radar (the masks' centre) follow, at `--resolution` (null for masks
    that are not square, which no Cartesian scan gives).
    """
    import json

    from keepoff_dagster.formats.masks import read_mask
    from keepoff_dagster.segmentation.metrics import RANGE_BANDS_M, band_name, band_regions, confusion, scores

    predicted_dir, truth_dir = Path(args.pred_dir), Path(args.gt_dir)
    for folder in (predicted_dir, truth_dir):
        if not folder.is_dir():
            raise BadDataError(folder, "not a folder of mask PNGs")
    if predicted_dir.resolve() == truth_dir.resolve():  # directly, through a symlink or `..`: every score would be 1
        raise RefusedError(f"{predicted_dir} and {truth_dir}: one folder as both prediction and truth; nothing is measured")
    if any(truth_dir.glob("*_overlay.png")):
        raise RefusedError(f"{truth_dir}: holds keepoff segment overlays (predictions); the order is PRED_DIR GT_DIR")
    truths = sorted(truth_dir.glob("*.png"))
    if not truths:
        raise BadDataError(truth_dir, "no mask PNGs to evaluate against")
    predictions = {p.name for p in predicted_dir.glob("*.png") if not p.stem.endswith("_overlay")}
    unmatched = sorted(predictions - {p.name for p in truths})
    resolution = args.resolution or presets.STORED.resolution(args.range_mode)
    bands = RANGE_BANDS_M[args.range_mode]
    total: dict[str, int] = {}
    by_band: dict[str, dict[str, int]] | None = {band_name(band): {} for band in bands}
    for truth_path in truths:
        predicted_path = predicted_dir / truth_path.name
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
            total[key] = total.get(key, 0) + value
        if truth.shape[0] != truth.shape[1]:  # not a Cartesian scan's mask: no radar at its centre, no bands
            by_band = None
        for name, region in band_regions(truth.shape[0], resolution, bands).items() if by_band is not None else ():
            for key, value in confusion(predicted, truth, region).items():
                by_band[name][key] = by_band[name].get(key, 0) + value

    def finite(figures: dict[str, float]) -> dict[str, float | None]:
        return {k: (v if math.isfinite(v) else None) for k, v in figures.items()}  # JSON has no NaN

    unknown = total["unknown_route"] + total["unknown_not_route"]
    result = {
        **finite(scores(total)),
        "masks": len(truths),
        **total,
        "unknown_predictions": unknown,
        "unmatched_predictions": unmatched,
        "range_mode": args.range_mode,
        "resolution_m": resolution,
        "bands": None if by_band is None else [{"band": name, **finite(scores(c)), **c} for name, c in by_band.items()],
    }
    print(json.dumps(result, indent=2, allow_nan=False))
    if unmatched:
        print(f"keepoff evaluate: {len(unmatched)} predictions have no true mask in {truth_dir} (see the JSON)", file=sys.stderr)
    if not sum(total.values()):  # every count is of known true pixels
        say = f"keepoff evaluate: warning: {truth_dir}: no known pixel in its {len(truths)} true masks; nothing to score"
        print(f"{say} (every score is null)", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="keepoff", description="Permissible driving routes from radar, with weak audio supervision."
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    simulate = commands.add_parser("simulate", help="write a simulated park dataset (terrain_audio/, train/, test/)")
    simulate.add_argument("--preset", choices=presets.NAMES, default="demo")
    simulate.add_argument("--out", required=True, help="raw area to write (a new or empty folder), e.g. data_lake/raw")
    simulate.add_argument("--force", action="store_true", help="replace a previous simulation in --out, whole and atomically")
    simulate.add_argument("--seed", type=_seed, default=0)
    simulate.add_argument("--preview", action="store_true", help="also write preview.png beside the data")
    simulate.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override a preset field, e.g. radar.gravel_db=-3 (repeatable)",
    )
    simulate.add_argument("--workers", type=_workers, default=min(2, os.cpu_count() or 1), help="parallel processes")
    simulate.set_defaults(handler=_simulate)

    classify = commands.add_parser("classify-audio", help="terrain of each clip of a wheel-microphone WAV, per channel")
    classify.add_argument("wav")
    classify.add_argument("--out", required=True, help="CSV: t_start_us,t_end_us,channel,terrain,p_grass,p_gravel,p_asphalt")
    classify.add_argument("--clip", type=_clip_s, help="clip length in seconds (default: the classifier's own)")
    classify.add_argument("--model", help="classifier file (default: the data lake's latest)")
    classify.set_defaults(handler=_classify_audio)

    segment = commands.add_parser("segment", help="route mask and overlay PNGs of radar scans")
    segment.add_argument("scans", metavar="PNG_OR_DIR")
    segment.add_argument("--out", required=True)
    segment.add_argument("--model", help="model file (default: the registered champion, else the lake's stage-2 model)")
    segment.add_argument(
        "--cart-width", type=_cart_width, default=presets.STORED.width, help="Cartesian width in pixels (docs/formats.md, 5)"
    )
    segment.add_argument(
        "--cart-resolution", type=_metres_a_pixel, default=presets.STORED.resolution("short"), help="metres a Cartesian pixel"
    )
    segment.add_argument("--range-resolution", type=_metres_a_bin, help="metres a bin (default: from sequence.json)")
    segment.add_argument(
        "--range-mode",
        choices=RANGE_MODES,
        help="whose stored route cut decides (default: from sequence.json, else short, as --cart-resolution's default)",
    )
    segment.set_defaults(handler=_segment)

    route_map = commands.add_parser("route-map", help="a drive's route map (ROS map_server PGM + YAML) from its scans")
    route_map.add_argument("sequence", metavar="SEQUENCE_DIR")
    route_map.add_argument("--out", required=True, help="folder for route_map.yaml/.pgm, the probability and look counts")
    route_map.add_argument("--model", help="model file (default: the registered champion, else the lake's stage-2 model)")
    cells = RouteMapConfig()  # the route map's defaults, written once there
    short_cell, long_cell = (cells.resolution(mode) for mode in ("short", "long"))
    route_map.add_argument(
        "--resolution", type=_metres_a_pixel, help=f"metres a cell (default {short_cell} short range, {long_cell} long)"
    )
    route_map.add_argument(
        "--extent", type=_map_extent, help="side in metres of a square map on the origin (default: what the scans reach)"
    )
    route_map.add_argument("--clamp", type=_log_odds_bound, default=cells.clamp, help="bound on each cell's |log-odds|")
    route_map.add_argument(
        "--cart-width", type=_cart_width, default=presets.STORED.width, help="Cartesian width the model's scans had"
    )
    short, long = (presets.STORED.resolution(mode) for mode in ("short", "long"))
    route_map.add_argument(
        "--cart-resolution", type=_metres_a_pixel, help=f"metres a Cartesian pixel (default {short} short range, {long} long)"
    )
    route_map.set_defaults(handler=_route_map)

    evaluate = commands.add_parser("evaluate", help="pixel accuracy, route IoU, precision and recall as JSON")
    evaluate.add_argument("pred_dir")
    evaluate.add_argument("gt_dir")
    evaluate.add_argument(
        "--range-mode", choices=("short", "long"), default="short", help="which range bands to report (default short)"
    )
    evaluate.add_argument(
        "--resolution", type=_metres_a_pixel, help="metres a mask pixel (default the stored geometry's, for the range mode)"
    )
    evaluate.set_defaults(handler=_evaluate)
    return parser


@contextmanager
def _warnings_as_lines(command: str) -> Iterator[None]:
    """Every warning as one line on stderr, worded as the errors are: a reader's DataWarning (a gap, a truncated file)
    as it is, a library's (NumPy's overflow, say) with its kind, never with the library's source line."""
    with warnings.catch_warnings():
        warnings.simplefilter("always", DataWarning)

        def show(message, category, *rest, **kwargs) -> None:
            kind = "" if issubclass(category, DataWarning) else f"{category.__name__}: "
            print(f"keepoff {command}: warning: {kind}{' '.join(str(message).split())}", file=sys.stderr)

        warnings.showwarning = show
        yield


@contextmanager
def _sigterm_unwinds() -> Iterator[None]:
    """SIGTERM unwinds like Ctrl-C (exit 143): a simulation's workers stop, every staging folder and lock is removed."""
    if threading.current_thread() is not threading.main_thread():  # only the main thread may set a handler
        yield
        return
    previous = signal.signal(signal.SIGTERM, lambda number, frame: sys.exit(128 + number))
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; what a user can get wrong gives one line on stderr and a non-zero exit, never a traceback.

    Bad data exits 1, a refused request 2 (as argparse's usage errors), an operating-system error
    (an unwritable --out, a full disk) 1, naming the path. Anything else is a fault of keepoff's: one line too,
    asking for a report (KEEPOFF_TRACEBACK=1 shows the traceback).
    """
    args = build_parser().parse_args(argv)
    try:
        with _sigterm_unwinds(), _warnings_as_lines(args.command):
            return args.handler(args)
    except BadDataError as error:
        print(f"keepoff {args.command}: {error}", file=sys.stderr)
        return 1
    except (RefusedError, ForeignFolderError, FolderBusyError, TooLargeError) as error:
        print(f"keepoff {args.command}: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        where = " -> ".join(str(f) for f in (error.filename, error.filename2) if f is not None)
        print(f"keepoff {args.command}: {where or 'error'}: {error.strerror or error}", file=sys.stderr)
        return 1
    except Exception as error:
        if os.environ.get("KEEPOFF_TRACEBACK"):
            raise
        print(
            f"keepoff {args.command}: {INTERNAL_ERROR} ({type(error).__name__}: {error}); "
            "please report it, with KEEPOFF_TRACEBACK=1 for the traceback",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
