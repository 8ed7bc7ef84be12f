"""The terrain classifier on the drives it labels: each feature, with and without augmentation, over simulated seeds.

For each simulated seed, the demo preset's terrain sessions are simulated, and each demo drive's
traversal audio with the true terrain under each wheel at the GPS epochs (the drives' radar is
not needed, so it is not simulated). A CNN is trained on the sessions as the pipeline trains it
(training seed 0, the demo's settings) for every feature, with the training-time augmentation
and without it. Each is scored on the held-out session clips, and on every drive: traversal
accuracy at the GPS epochs (as `traversal_terrain` scores it), its worst drive, and the expected
calibration error of the traversal predictions (10 equal-width confidence bins). The gammatone
models are also scored with a speed prior: a forward-backward pass over each wheel's clips
whose chance of a terrain change grows with the metres driven in a clip (the true speed here,
an upper bound on what the fused trajectory's speed could give).

    .venv/bin/python research/audio_drives.py [--seeds 0 1 2] [--features stft mel gammatone]

Simulations are cached under research/results/audio_drives/; the table is written to
research/results/audio_drives.md and .json. About 40 minutes for three seeds on two cores; an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from audio_labelling import WHEELS, drive_truth

from keepoff_dagster.audio import comparison
from keepoff_dagster.audio import features as feat
from keepoff_dagster.audio.augment import AugmentConfig
from keepoff_dagster.audio.calibration import expected_calibration_error
from keepoff_dagster.audio.dataset import classify_samples, clip_set, session_clips, traversal_matches
from keepoff_dagster.audio.labelling import along_track
from keepoff_dagster.audio.training import TrainConfig
from keepoff_dagster.formats import TERRAINS, discover_recordings
from keepoff_dagster.formats.catalogue import catalogued_sessions
from keepoff_dagster.presets import simulation
from keepoff_dagster.sim.dataset import build_tile, sequence_plans, traversal_audio, wheel_terrain_at, write_session
from keepoff_dagster.sim.navigation import nominal_gps_times

ROOT = Path(__file__).resolve().parents[1]
CACHE = ROOT / "research" / "results" / "audio_drives"
CLIP_S = 0.5
SWITCH_M = 5.0  # the speed prior: a wheel changes terrain about once in this many metres
TO_PIPELINE = np.array([TERRAINS.index(name) for name in TERRAINS])  # simulator codes -> classifier labels


def _drive(job: tuple[int, int]) -> str:
    """One demo drive's audio, wheel terrain at the GPS epochs and speed, cached as .npz."""
    seed, index = job
    config = simulation("demo")
    plan = sequence_plans(config)[index]
    out = CACHE / f"seed{seed}" / f"{plan.sequence_id}.npz"
    if out.exists():
        return str(out)
    world, trajectory = build_tile(config, plan, seed)
    samples = traversal_audio(config, plan, world, trajectory, seed)
    t_gps = nominal_gps_times(config.gps, plan.spec.duration_s)
    truth = wheel_terrain_at(config, world, trajectory, t_gps)
    clip_speed = np.interp(
        (np.arange(len(samples) // round(CLIP_S * config.audio.sample_rate)) + 0.5) * CLIP_S, trajectory.t, trajectory.speed
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out.with_suffix(".tmp.npz"), samples=samples, t_gps=t_gps, truth=TO_PIPELINE[truth], clip_speed=clip_speed)
    out.with_suffix(".tmp.npz").rename(out)
    return str(out)


def _session(job: tuple[int, str, int]) -> None:
    seed, terrain, index = job
    raw = CACHE / f"seed{seed}"
    if not (raw / "terrain_audio" / terrain / f"{terrain}-{index:02d}.wav").exists():
        write_session(simulation("demo"), terrain, index, seed, raw)


def simulate(seeds: list[int]) -> None:
    sessions = simulation("demo").audio.sessions_per_terrain
    jobs = [(s, t, k) for s in seeds for t in TERRAINS for k in range(sessions)]
    with get_context("spawn").Pool(2) as pool:
        pool.map(_session, jobs)
        pool.map(_drive, [(s, i) for s in seeds for i in range(len(sequence_plans(simulation("demo"))))])


def speed_prior(probabilities: np.ndarray, metres: np.ndarray) -> np.ndarray:
    """Forward-backward over one wheel's clips [n, classes]: staying on a terrain has probability exp(-metres / SWITCH_M)."""
    return along_track(probabilities, -np.expm1(-metres[1:] / SWITCH_M))


def score_drives(model, feature: str, seed: int, prior: bool) -> dict:
    """Traversal accuracy per drive at the GPS epochs, the worst drive, and the ECE of all the drives' predictions.

    The clips are classified and matched to the GPS epochs by the functions `traversal_terrain` uses.
    """
    features = feat.FeatureConfig()
    model_config = {"feature": feature, "clip_s": CLIP_S, "features": asdict(features)}
    columns = [f"p_{t}" for t in TERRAINS]
    matches, per_drive = [], {}
    for path in sorted((CACHE / f"seed{seed}").glob("*.npz")):
        drive = np.load(path)
        predictions = classify_samples(model, model_config, drive["samples"], features.sample_rate, 0)
        if prior:
            predictions[columns] = predictions[columns].astype(np.float64)
            for rows in predictions.groupby("channel").groups.values():  # each wheel in time order
                metres = drive["clip_speed"][: len(rows)] * CLIP_S
                predictions.loc[rows, columns] = speed_prior(predictions.loc[rows, columns].to_numpy(np.float64), metres)
            predictions["terrain"] = np.asarray(TERRAINS)[predictions[columns].to_numpy().argmax(1)]
        truth = drive_truth(drive["t_gps"], drive["truth"])
        found = traversal_matches(predictions, truth, WHEELS)
        per_drive[path.stem] = float((found["true"] == found["predicted"]).mean())
        matches.append(found)
    found = pd.concat(matches, ignore_index=True)
    hit = (found["true"] == found["predicted"]).to_numpy()
    return {
        "traversal_accuracy": float(hit.mean()),
        "worst_drive": min(per_drive.values()),
        "worst_drive_id": min(per_drive, key=per_drive.get),
        "ece": expected_calibration_error(found["confidence"].to_numpy(), hit),
        **{f"drive_{k}": v for k, v in per_drive.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--features", nargs="+", default=list(feat.FEATURES))
    args = parser.parse_args()
    torch.set_num_threads(2)
    simulate(args.seeds)
    done = CACHE / "rows.jsonl"  # one line a scored model: an interrupted run resumes where it stopped
    rows = [json.loads(line) for line in done.read_text().splitlines()] if done.exists() else []
    for seed in args.seeds:
        sessions = catalogued_sessions(discover_recordings(CACHE / f"seed{seed}")[0])
        clips = session_clips(sessions, CLIP_S, block_s=10.0, seed=0)
        for feature in args.features:
            data = clip_set(clips, feature, feat.FeatureConfig())
            for augmented in (True, False) if feature == "gammatone" else (True,):  # augmentation's effect: on gammatone
                if any(r["seed"] == seed and r["feature"] == feature and r["augmented"] == augmented for r in rows):
                    continue
                started = time.time()
                config = TrainConfig(augment=AugmentConfig(probability=0.5 if augmented else 0.0))
                model, result, _, _ = comparison.evaluate_on(data, config, seed=0)
                for prior in (False, True) if feature == "gammatone" else (False,):
                    row = {"seed": seed, "feature": feature, "augmented": augmented, "speed_prior": prior}
                    row |= {"clip_accuracy": result["accuracy"], **score_drives(model, feature, seed, prior)}
                    row["seconds"] = round(time.time() - started, 1)
                    rows.append(row)
                    with done.open("a") as out:
                        out.write(json.dumps(row) + "\n")
                    print(json.dumps(row), flush=True)
    table = pd.DataFrame(rows)
    CACHE.parent.mkdir(parents=True, exist_ok=True)
    (CACHE.parent / "audio_drives.json").write_text(table.to_json(orient="records", indent=1))
    (CACHE.parent / "audio_drives.md").write_text(markdown(table))
    print(markdown(table))


def markdown(table: pd.DataFrame) -> str:
    """Mean and spread over seeds per variant, beside the paper's figures."""
    keys = ["feature", "augmented", "speed_prior"]
    metrics = ["clip_accuracy", "traversal_accuracy", "worst_drive", "ece"]
    grouped = table.groupby(keys, sort=False)[metrics]
    mean, std = grouped.mean(), grouped.std(ddof=0)
    lines = [
        "| feature | augmented | speed prior | clip accuracy | traversal accuracy | worst drive | ECE | seeds |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for key in mean.index:
        cells = [f"{mean.loc[key, m]:.4f} +- {std.loc[key, m]:.4f}" for m in metrics]
        lines.append(
            f"| {key[0]} | {'yes' if key[1] else 'no'} | {'yes' if key[2] else 'no'} | "
            + " | ".join(cells)
            + f" | {table.seed.nunique()} |"
        )
    base = table[(table.augmented) & (~table.speed_prior)].pivot(index="seed", columns="feature", values="traversal_accuracy")
    if "gammatone" in base:
        lines += ["", "Traversal accuracy of gammatone minus each other feature (augmented), per seed: mean +- std"]
        for other in (f for f in base.columns if f != "gammatone"):
            diff = base["gammatone"] - base[other]
            lines.append(
                f"- gammatone - {other}: {diff.mean():+.4f} +- {diff.std(ddof=0):.4f} ({', '.join(f'{d:+.4f}' for d in diff)})"
            )
    lines += [
        "",
        "Paper (Williams et al. 2020), on clips: STFT 98.5 %, mel 98.8 %, gammatone 99.4 %; gammatone on a drive: 98.4 %.",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
