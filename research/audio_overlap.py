"""Can the audio comparison rank? The three features over training seeds, the clip-length study and the drives, with
the simulator's overlapping terrain sounds set as given.

For each simulated seed, the demo preset's terrain sessions and its drives' traversal audio are simulated with the
audio settings given (`--set audio.terrain_variation=0.6`; the demo preset's own by default), cached by those settings
and the sounds' code.
Each feature's CNN is trained as the pipeline trains it (`--epochs` at most, the demo's settings otherwise) with every
training seed, and scored on the held-out session blocks (clip accuracy) and on every drive (traversal accuracy at the
GPS epochs, its worst drive, the ECE, as `traversal_terrain` scores them). The gammatonegram is also cut at 0.25 and
1 s. Two trainings run side by side, one thread each.

    .venv/bin/python research/audio_overlap.py [--sim-seeds 0 1] [--train-seeds 0 1 2] [--set audio.x=v ...]

Writes research/results/audio_overlap/<settings>/rows.jsonl (an interrupted run resumes) and prints the tables; each
drive's clip predictions are kept under <settings>/seed<s>/predictions/ for labelling rules studied afterwards, for
each `--clip-phase` (the drives' clips cut from that time: 0.25 s centres them on the simulator's GPS fixes).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import time
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import pandas as pd
from audio_labelling import WHEELS, drive_truth

from keepoff_dagster.formats import TERRAINS, discover_recordings
from keepoff_dagster.formats.catalogue import catalogued_sessions
from keepoff_dagster.presets import simulation
from keepoff_dagster.sim.config import parse_override
from keepoff_dagster.sim.dataset import build_tile, sequence_plans, traversal_audio, wheel_terrain_at, write_session
from keepoff_dagster.sim.navigation import nominal_gps_times

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "research" / "results" / "audio_overlap"
PAPER = {"stft": 0.985, "mel": 0.988, "gammatone": 0.994}


def _session(job: tuple) -> None:
    overrides, folder, seed, terrain, index = job
    if not (folder / "terrain_audio" / terrain / f"{terrain}-{index:02d}.wav").exists():
        write_session(simulation("demo", overrides), terrain, index, seed, folder)


def _drive(job: tuple) -> None:
    """One drive's audio and the true terrain under each wheel at the GPS epochs, as .npz (its radar is not needed)."""
    overrides, folder, seed, index = job
    config = simulation("demo", overrides)
    plan = sequence_plans(config)[index]
    out = folder / "drives" / f"{plan.sequence_id}.npz"
    if out.exists():
        return
    world, trajectory = build_tile(config, plan, seed)
    samples = traversal_audio(config, plan, world, trajectory, seed)
    t_gps = nominal_gps_times(config.gps, plan.spec.duration_s)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out.with_suffix(".tmp.npz"), samples=samples, t_gps=t_gps, truth=wheel_terrain_at(config, world, trajectory, t_gps))
    out.with_suffix(".tmp.npz").rename(out)


def _train(job: tuple) -> dict:
    """One CNN (feature, clip length, training seed) on one simulated seed's sessions, scored on clips and drives."""
    import torch

    from keepoff_dagster.audio import comparison
    from keepoff_dagster.audio import features as feat
    from keepoff_dagster.audio.augment import AugmentConfig
    from keepoff_dagster.audio.dataset import classify_samples, clip_set, session_clips, traversal_accuracy
    from keepoff_dagster.audio.training import TrainConfig, artifact

    folder, sim_seed, feature, clip_s, train_seed, epochs, tilt_db, phases_s = job
    torch.set_num_threads(1)
    started = time.time()
    sessions = catalogued_sessions(discover_recordings(folder)[0])
    data = clip_set(session_clips(sessions, clip_s, block_s=10.0, seed=0), feature, feat.FeatureConfig())
    config = TrainConfig(epochs=epochs, augment=AugmentConfig(tilt_db=tilt_db))
    model, result, _, _ = comparison.evaluate_on(data, config, train_seed)
    model_config = artifact(model, feature, clip_s, feat.FeatureConfig(), config)["config"]  # as the classifier stores it
    row = {"sim_seed": sim_seed, "feature": feature, "clip_s": clip_s, "train_seed": train_seed, **result}
    if clip_s == 0.5:  # the drives are labelled at 2 Hz: only the 0.5 s models label them
        drives = {}
        for path in sorted((folder / "drives").glob("*.npz")):
            drive = np.load(path)
            for phase in phases_s:  # the drive's clips start this late (--clip-phase): the first is scored here
                first = round(phase * 44_100)
                predictions = classify_samples(model, model_config, drive["samples"][first:], 44_100, round(phase * 1e6))
                name = f"{feature}_tilt{tilt_db:g}_e{epochs}_seed{train_seed}{f'_phase{phase:g}' if phase else ''}"
                kept = folder / "predictions" / name / f"{path.stem}.csv"
                kept.parent.mkdir(parents=True, exist_ok=True)
                predictions.to_csv(kept, index=False)  # for labelling rules studied afterwards (ensembles, smoothing)
                if phase == phases_s[0]:
                    drives[path.stem] = traversal_accuracy(predictions, drive_truth(drive["t_gps"], drive["truth"]), WHEELS)
        row["traversal_accuracy"] = float(np.mean([d["accuracy"] for d in drives.values()]))
        row["worst_drive"] = min(d["accuracy"] for d in drives.values())
        row["worst_ece"] = max(d["ece"] for d in drives.values())
    row["seconds"] = round(time.time() - started, 1)
    return row


def tables(rows: pd.DataFrame) -> str:
    """The feature table and the clip-length table: mean +- std over training seeds, per simulated seed."""
    lines = []
    for sim_seed, part in rows.groupby("sim_seed"):
        main = part[part.clip_s == 0.5].groupby("feature")
        metrics = ["accuracy", "traversal_accuracy", "worst_drive", "worst_ece"]
        mean, std = main[metrics].mean(), main[metrics].std(ddof=0)
        lines += [f"simulated seed {sim_seed}", "", "| feature | " + " | ".join(metrics) + " | seeds | paper |"]
        lines.append("|" + " --- |" * (len(metrics) + 3))
        for feature in mean.index:
            cells = [f"{mean.loc[feature, m]:.4f} +- {std.loc[feature, m]:.4f}" for m in metrics]
            lines.append(f"| {feature} | " + " | ".join(cells) + f" | {main.size()[feature]} | {PAPER[feature]} |")
        ranked = mean["accuracy"].sort_values()
        lines.append(
            f"\nclips: best {ranked.index[-1]} - worst {ranked.index[0]} = {ranked.iloc[-1] - ranked.iloc[0]:+.4f}"
            f" against standard deviations up to {std['accuracy'].max():.4f}"
        )
        lengths = part[part.feature == "gammatone"].groupby("clip_s")["accuracy"]
        lines += ["", "| gammatone clip s | accuracy |", "| --- | --- |"]
        lines += [
            f"| {c} | {m:.4f} +- {s:.4f} |"
            for c, m, s in zip(lengths.mean().index, lengths.mean(), lengths.std(ddof=0), strict=True)
        ]
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sim-seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--train-seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--features", nargs="+", default=["stft", "mel", "gammatone"])
    parser.add_argument("--clip-lengths", type=float, nargs="+", default=[0.25, 0.5, 1.0])
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--tilt-db", type=float, default=3.0, help="augmented copies tilted by up to +- this, dB an octave")
    parser.add_argument(
        "--clip-phase",
        type=float,
        nargs="+",
        default=[0.0],
        help="the drives' clips start this late, s (0.25: centred on the GPS epochs); each kept, the first scored",
    )
    parser.add_argument("--set", dest="overrides", action="append", default=[], type=parse_override)
    args = parser.parse_args()
    overrides = dict(args.overrides)
    audio = simulation("demo", overrides).audio.model_dump()
    code = (ROOT / "keepoff_dagster" / "sim" / "audio.py").read_bytes()  # the sounds' code: a change simulates again
    tag = hashlib.sha256(json.dumps(audio, sort_keys=True).encode() + code).hexdigest()[:10]
    base = RESULTS / tag
    base.mkdir(parents=True, exist_ok=True)
    (base / "audio.json").write_text(json.dumps(audio, indent=1) + "\n")
    print(f"settings {tag}: {json.dumps(overrides)}", flush=True)
    os.environ["OMP_NUM_THREADS"] = "1"
    folders = {s: base / f"seed{s}" for s in args.sim_seeds}
    sessions = simulation("demo", overrides).audio.sessions_per_terrain
    drives = len(sequence_plans(simulation("demo")))
    with get_context("spawn").Pool(2) as pool:
        pool.map(_session, [(overrides, folders[s], s, t, k) for s in args.sim_seeds for t in TERRAINS for k in range(sessions)])
        pool.map(_drive, [(overrides, folders[s], s, i) for s in args.sim_seeds for i in range(drives)])
        lever = f"_tilt{args.tilt_db:g}" + (f"_phase{args.clip_phase[0]:g}" if args.clip_phase[0] else "")
        done = base / f"rows_e{args.epochs}{lever}.jsonl"
        rows = [json.loads(line) for line in done.read_text().splitlines()] if done.exists() else []
        have = {(r["sim_seed"], r["feature"], r["clip_s"], r["train_seed"]) for r in rows}
        jobs = [
            (folders[s], s, f, 0.5, t, args.epochs, args.tilt_db, args.clip_phase)
            for s in args.sim_seeds
            for f in args.features
            for t in args.train_seeds
        ]
        jobs += [
            (folders[s], s, "gammatone", c, t, args.epochs, args.tilt_db, args.clip_phase)
            for s in args.sim_seeds
            for c in args.clip_lengths
            if c != 0.5
            for t in args.train_seeds
        ]
        for row in pool.imap_unordered(_train, [j for j in jobs if (j[1], j[2], j[3], j[4]) not in have]):
            rows.append(row)
            with done.open("a") as out:
                out.write(json.dumps(row) + "\n")
            print(json.dumps({k: v for k, v in row.items() if not k.startswith(("precision", "recall"))}), flush=True)
    text = tables(pd.DataFrame(rows))
    (base / f"tables_e{args.epochs}{lever}.md").write_text(f"settings {tag}: {json.dumps(overrides)}\n\n{text}")
    print(text)


if __name__ == "__main__":
    main()
