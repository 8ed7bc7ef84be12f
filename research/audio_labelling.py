"""Labelling rules over the drives' kept clip predictions (research/audio_overlap.py): each feature's CNN alone, the
features' CNNs together (their probabilities averaged), and either smoothed along each wheel's track (forward-backward
with a terrain change's probability a clip), over training seeds and simulated parks; with `--prior 1`, the drive's own
terrain shares first (the CNNs learnt on balanced sessions; a park drive hears what its route crosses), with
`--quiet-db`, a wheel's clips that fall that far below the other wheel's level heard as nothing (the contact sound
under the motor), with `--floor`, what a clip classifier that heard every clip's majority terrain would score and each
rule against that majority, and with `--clip-phase`, the predictions of the drives' clips cut from that time on.

A drive keeps one character a terrain, so one CNN's confident mistake on a character lasts as long as the wheel is on
it; CNNs on other features hear the character otherwise. Scored as `traversal_terrain` scores a drive: traversal
accuracy at the GPS epochs, the worst drive, and the largest ECE of a drive; mean +- standard deviation over the
training seeds.

    .venv/bin/python research/audio_labelling.py research/results/audio_overlap/<settings> [--switch 0 0.02] [--tilt-db 3]
        [--prior 0 1] [--quiet-db 0 2] [--floor] [--clip-phase 0.25]

Writes <settings>/labelling_e<epochs>_tilt<tilt><--out>.md and prints it. Mistakes a clip or two long (a patch of another
terrain beneath the wheel) the smoothing can undo; a character misheard for tens of seconds it cannot.
"""

from __future__ import annotations

import argparse
import functools
import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from keepoff_dagster.audio.dataset import traversal_accuracy
from keepoff_dagster.audio.labelling import LabellingConfig, clip_levels, label_clips, quiet_clips
from keepoff_dagster.formats import TERRAINS

WHEELS = ("terrain_left", "terrain_right")  # the ground-truth columns, channel 0 then 1
FEATURES = ("stft", "mel", "gammatone")


RATE = 44_100  # the drives' audio (the demo preset's)
CLIP_S = 0.5  # the drives' clips (audio_overlap.py labels them with the 0.5 s models only)


def combined(
    frames: list[pd.DataFrame], switch: float = 0.0, prior: bool = False, quiet: np.ndarray | None = None
) -> pd.DataFrame:
    """The product's `label_clips` with one rule's settings: the CNNs' probabilities averaged, the drive prior where
    `prior`, uniform where `quiet` (a bool a row), smoothed along each wheel's track where `switch`."""
    return label_clips(frames, LabellingConfig(drive_prior=prior, switch=switch), quiet).drop(columns="quiet")


def drive_truth(t_gps: np.ndarray, codes: np.ndarray) -> pd.DataFrame:
    """The true terrain under each wheel at a drive's GPS epochs (s from its start; codes [epochs, 2] into TERRAINS),
    as `traversal_accuracy` takes it."""
    return pd.DataFrame(
        {"timestamp": np.round(t_gps * 1e6).astype(np.int64)}
        | {column: np.asarray(TERRAINS)[codes[:, k]] for k, column in enumerate(WHEELS)}
    )


@dataclass(frozen=True)
class Drive:
    """One simulated drive as the rules score it: the true terrain under each wheel at its GPS epochs (codes
    [epochs, 2] and as `traversal_accuracy` takes it) and the level of each clip it was cut into (`clip_levels`)."""

    codes: np.ndarray
    truth: pd.DataFrame
    t_gps: np.ndarray
    levels: np.ndarray


def park_drives(park: Path, phase_s: float) -> dict[str, Drive]:
    """Every drive of `park`, its clips of CLIP_S cut from `phase_s` on (as audio_overlap.py cut them): read once."""
    drives = {}
    for path in sorted((park / "drives").glob("*.npz")):
        drive = np.load(path)
        levels = clip_levels(drive["samples"][round(phase_s * RATE) :], RATE, CLIP_S)
        drives[path.stem] = Drive(drive["truth"], drive_truth(drive["t_gps"], drive["truth"]), drive["t_gps"], levels)
    return drives


@functools.cache
def kept_predictions(path: Path) -> pd.DataFrame:
    """A drive's kept clip predictions (read once; `combined` copies what it changes)."""
    return pd.read_csv(path)


def quiet_rows(frame: pd.DataFrame, levels: np.ndarray, phase_s: float, drop_db: float) -> np.ndarray:
    """`quiet_clips` for each row of a drive's clip predictions (any order), from its clips' levels (cut from
    `phase_s`)."""
    clip = np.round((frame["t_start_us"].to_numpy() * 1e-6 - phase_s) / CLIP_S).astype(np.intp)
    return quiet_clips(levels, drop_db)[clip, frame["channel"].to_numpy()]


def scores(
    park: Path,
    drives: dict[str, Drive],
    members: tuple[str, ...],
    seed: int,
    args: argparse.Namespace,
    rule: tuple[bool, float, float],
    majority: dict[str, np.ndarray] | None = None,
) -> dict | None:
    """Every drive of `park` (`park_drives`) labelled by `members` (features) of training seed `seed` with `rule` (the
    drive prior, the quiet drop in dB, the switch): accuracy, worst drive, ECE, and the worst drive against `majority`
    (`clip_majority`) where given."""
    prior, drop_db, switch = rule
    name = f"_tilt{args.tilt_db:g}_e{args.epochs}_seed{seed}" + (f"_phase{args.clip_phase:g}" if args.clip_phase else "")
    scored = {}
    for stem, drive in drives.items():
        kept = [park / "predictions" / f"{f}{name}" / f"{stem}.csv" for f in members]
        if not all(p.exists() for p in kept):
            return None
        frames = [kept_predictions(p) for p in kept]
        quiet = quiet_rows(frames[0], drive.levels, args.clip_phase, drop_db) if drop_db else None
        labels = combined(frames, switch, prior, quiet)
        scored[stem] = traversal_accuracy(labels, drive.truth, WHEELS)
        if majority:
            heard = drive_truth(drive.t_gps, majority[stem])
            scored[stem]["against_majority"] = traversal_accuracy(labels, heard, WHEELS)["accuracy"]
    worst = min(scored, key=lambda stem: scored[stem]["accuracy"])
    return {
        "traversal_accuracy": float(np.mean([d["accuracy"] for d in scored.values()])),
        "worst_drive": scored[worst]["accuracy"],
        "worst_name": worst,
        "worst_ece": max(d["ece"] for d in scored.values()),
        "worst_against_majority": min(d.get("against_majority", np.nan) for d in scored.values()),
    }


def clip_majority(park: Path, phase_s: float = 0.0) -> dict[str, np.ndarray]:
    """Per drive of `park` (folder seed<s>: the demo preset's park with that seed), the terrain under each wheel for
    most of the clip holding each GPS epoch (at 10 ms; the clips of CLIP_S start at `phase_s`) [epochs, 2]: what a clip
    classifier at its best hears there. With the clips from 0 the epochs fall on the clips' edges, so a change just
    after an epoch is a mistake for any clip classifier. Cached in the park's folder."""
    from keepoff_dagster.presets import simulation
    from keepoff_dagster.sim.dataset import build_tile, sequence_plans, wheel_terrain_at

    cache = park / f"clip_majority_phase{phase_s:g}.npz"
    if cache.exists():
        return dict(np.load(cache))
    config, seed, out = simulation("demo"), int(park.name.removeprefix("seed")), {}
    for plan in sequence_plans(config):
        t_gps = np.load(park / "drives" / f"{plan.sequence_id}.npz")["t_gps"]
        world, trajectory = build_tile(config, plan, seed)
        starts = phase_s + np.floor((t_gps - phase_s) / CLIP_S + 1e-9) * CLIP_S
        steps = round(CLIP_S / 0.01)
        codes = wheel_terrain_at(config, world, trajectory, (starts[:, None] + np.arange(steps) * 0.01).ravel())
        votes = (codes.reshape(len(t_gps), steps, 2, 1) == np.arange(len(TERRAINS))).sum(axis=1)  # [epochs, 2, terrains]
        out[plan.sequence_id] = votes.argmax(axis=-1)
    np.savez(cache, **out)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("settings", type=Path)
    parser.add_argument("--tilt-db", type=float, default=3.0)
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--train-seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--switch", type=float, nargs="+", default=[0.0], help="terrain changes a clip (0: no smoothing)")
    parser.add_argument("--features", nargs="+", default=list(FEATURES), help="the CNNs alone, and in every combination")
    parser.add_argument("--prior", type=int, nargs="+", default=[0], help="1: each drive's terrain shares first (EM)")
    parser.add_argument("--quiet-db", type=float, nargs="+", default=[0.0], help="quiet_clips' drop (0: off)")
    parser.add_argument("--floor", action="store_true", help="also the clip-majority classifier's score on each park")
    parser.add_argument("--clip-phase", type=float, default=0.0, help="the predictions of clips from this time, s")
    parser.add_argument("--out", default="", help="a suffix for the table's file name")
    args = parser.parse_args()
    rules = [c for size in range(1, len(args.features) + 1) for c in itertools.combinations(args.features, size)]
    head = (
        "| park | CNNs | drive prior | quiet drop dB | switch a clip | traversal accuracy | worst drive | lowest worst drive"
        " | largest ECE of a drive | worst drive against each clip's majority terrain | worst drives |"
    )
    lines = [head, "|" + " --- |" * 11]
    for park in sorted(args.settings.glob("seed*")):
        drives = park_drives(park, args.clip_phase)
        majority = clip_majority(park, args.clip_phase) if args.floor else None
        if majority:
            floor = [(heard == drives[name].codes).mean() for name, heard in majority.items()]
            lines.append(
                f"| {park.name} | each clip's majority terrain | | | | {np.mean(floor):.4f} | {min(floor):.4f} | "
                f"{min(floor):.4f} | | 1 | |"
            )
        for members, prior, drop_db, switch in itertools.product(rules, args.prior, args.quiet_db, args.switch):
            rule = (bool(prior), drop_db, switch)
            rows = [r for s in args.train_seeds if (r := scores(park, drives, members, s, args, rule, majority))]
            if not rows:
                continue
            frame = pd.DataFrame(rows)
            cells = [f"{frame[m].mean():.4f} +- {frame[m].std(ddof=0):.4f}" for m in ("traversal_accuracy", "worst_drive")]
            against = f"{frame['worst_against_majority'].mean():.4f}" if majority else ""
            lines.append(
                f"| {park.name} | {' + '.join(members)} | {'yes' if prior else 'no'} | {drop_db:g} | {switch:g} | "
                f"{' | '.join(cells)} | {frame['worst_drive'].min():.4f} | {frame['worst_ece'].mean():.3f} | {against} | "
                f"{', '.join(frame['worst_name'])} ({len(rows)} seeds) |"
            )
    text = "\n".join(lines) + "\n"
    (args.settings / f"labelling_e{args.epochs}_tilt{args.tilt_db:g}{args.out}.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
