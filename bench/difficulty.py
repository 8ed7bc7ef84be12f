"""How hard the simulated park is (docs/simulated_park.md): three figures on a demo dataset, with their bounds.

1. Best single-threshold route IoU on range-normalised, 5x5 box-smoothed Cartesian test scans (<= 0.25).
2. Logistic regression on per-clip RMS level and spectral centroid, held-out blocks (<= 0.90 accuracy).
3. ATE of GPS alone and of VO alone against the true poses, per sequence (>= 1.5 m each).

Usage: python bench/difficulty.py [--raw DIR] [--seed N]. Without --raw it simulates the demo
preset (seed N) into bench/results/ once and reuses it. Writes bench/results/difficulty.json.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from keepoff_dagster.audio.clips import block_split, cut_clips
from keepoff_dagster.formats import TERRAINS, Sequence, read_wav
from keepoff_dagster.presets import simulation
from keepoff_dagster.segmentation.threshold import best_threshold_iou, smoothed_normalised_cartesian
from keepoff_dagster.sim.dataset import simulate, simulation_info
from keepoff_dagster.trajectory.geodesy import LocalFrame
from keepoff_dagster.trajectory.odometry import absolute_trajectory_error, integrate_vo

RESULTS = Path(__file__).resolve().parent / "results"
CART = {"short": (512, 0.2), "long": (512, 0.78)}


def demo_raw(seed: int) -> Path:
    raw = RESULTS / f"demo-raw-seed{seed}"
    if simulation_info(raw) is None:  # absent, or an older bench folder without the simulator's marker
        print(f"simulating the demo preset (seed {seed}) into {raw} ...", flush=True)
        shutil.rmtree(raw, ignore_errors=True)
        simulate(simulation("demo"), raw, seed=seed, workers=2)
    return raw


def threshold_figure(raw: Path) -> dict[str, float]:
    images, masks, per_mode = [], [], {}
    for folder in sorted((raw / "test").glob("*/sequence.json")):
        sequence = Sequence(folder.parent)
        radar = sequence.config.radar
        width, res = CART[radar.range_mode]
        mode_images, mode_masks = [], []
        for stamp in sequence.scan_timestamps:
            scan = sequence.read_scan(int(stamp))
            mode_images.append(smoothed_normalised_cartesian(scan, radar.range_resolution_m, width, res))
            mode_masks.append(sequence.true_mask(int(stamp)))
        per_mode[radar.range_mode] = best_threshold_iou(mode_images, mode_masks)["iou"]
        images += mode_images
        masks += mode_masks
    result = best_threshold_iou(images, masks)
    return {
        "best_threshold_iou": result["iou"],
        "route_share": result["route_share"],
        "test_scans": len(images),
        **{f"best_threshold_iou_{k}": v for k, v in per_mode.items()},
    }


def clip_features(clips: np.ndarray, rate: int) -> np.ndarray:
    """[clips * channels, 2]: RMS level (dB) and spectral centroid (Hz) of each channel of each clip."""
    flat = clips.reshape(-1, clips.shape[-1]).astype(np.float64)
    rms = 10 * np.log10(np.mean(flat**2, axis=1) + 1e-12)
    spectrum = np.abs(np.fft.rfft(flat * np.hanning(flat.shape[1]), axis=1))
    freqs = np.fft.rfftfreq(flat.shape[1], 1 / rate)
    centroid = (spectrum * freqs).sum(axis=1) / (spectrum.sum(axis=1) + 1e-12)
    return np.stack([rms, centroid], axis=1)


def loudness_figure(raw: Path, seed: int) -> dict[str, float]:
    features, labels, sides = [], [], []
    for label, terrain in enumerate(TERRAINS):
        for wav in sorted((raw / "terrain_audio" / terrain).glob("*.wav")):
            samples, rate = read_wav(wav)
            clips = cut_clips(samples, rate, 0.5)
            split = block_split(len(clips), 0.5, seed=seed)
            features.append(clip_features(clips, rate))
            labels.append(np.full(clips.shape[0] * clips.shape[1], label))
            sides.append(np.repeat(split, clips.shape[1]))
    x, y, side = np.concatenate(features), np.concatenate(labels), np.concatenate(sides)
    model = make_pipeline(StandardScaler(), LogisticRegression(max_iter=2000))
    model.fit(x[side == "train"], y[side == "train"])
    test = side == "test"
    return {"loudness_centroid_accuracy": float(model.score(x[test], y[test])), "test_clips": int(test.sum())}


def ate_figures(raw: Path) -> dict[str, float]:
    rows = {}
    for folder in sorted(raw.glob("*/*/sequence.json")):
        sequence = Sequence(folder.parent)
        truth = sequence.true_poses()
        origin = sequence.config.origin
        gps = sequence.gps()
        east, north = LocalFrame(origin.latitude, origin.longitude).to_local(gps["latitude"], gps["longitude"])
        gps_ate = absolute_trajectory_error(gps["timestamp"].to_numpy(), east, north, truth)
        vo = sequence.vo()
        t0 = vo["destination_timestamp"].iloc[0]
        x0, y0 = np.interp(t0, truth["timestamp"], truth["x"]), np.interp(t0, truth["timestamp"], truth["y"])
        yaw0 = np.interp(t0, truth["timestamp"], np.unwrap(truth["yaw"]))
        dead = integrate_vo(vo, x0, y0, yaw0)
        vo_ate = absolute_trajectory_error(dead["timestamp"].to_numpy(), dead["x"], dead["y"], truth)
        rows[sequence.sequence_id] = {"gps_ate_m": gps_ate, "vo_ate_m": vo_ate}
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--raw", type=Path)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    raw = args.raw or demo_raw(args.seed)
    figures = {**threshold_figure(raw), **loudness_figure(raw, args.seed)}
    ate = ate_figures(raw)
    checks = [
        ("best single-threshold route IoU (test scans)", figures["best_threshold_iou"], "<=", 0.25),
        ("RMS + centroid logistic regression accuracy", figures["loudness_centroid_accuracy"], "<=", 0.90),
    ]
    for sequence_id, row in ate.items():
        checks.append((f"GPS-alone ATE, {sequence_id} (m)", row["gps_ate_m"], ">=", 1.5))
        checks.append((f"VO-alone ATE, {sequence_id} (m)", row["vo_ate_m"], ">=", 1.5))
    print(
        f"difficulty of {raw} ({figures['test_scans']} test scans, route share {figures['route_share']:.3f}, "
        f"{figures['test_clips']} held-out clip-channels)"
    )
    failed = 0
    for name, value, op, bound in checks:
        ok = value <= bound if op == "<=" else value >= bound
        failed += not ok
        print(f"  {name:52s} {value:7.3f}  (bound {op} {bound})  {'ok' if ok else 'OUT OF BOUNDS'}")
    for k, v in figures.items():
        if k.startswith("best_threshold_iou_"):
            print(f"  ({k.replace('best_threshold_iou_', 'best threshold IoU, ')} range only: {v:.3f})")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "difficulty.json").write_text(json.dumps({"raw": str(raw), **figures, "ate": ate}, indent=2) + "\n")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
