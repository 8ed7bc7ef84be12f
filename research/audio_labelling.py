"""Labelling rules over the drives' kept clip predictions (research/audio_overlap.py): each feature's CNN alone, the
features' CNNs together (their probabilities averaged), and either smoothed along each wheel's track (forward-backward
with a terrain change's probability a clip), over training seeds and simulated parks.

A drive keeps one character a terrain, so one CNN's confident mistake on a character lasts as long as the wheel is on
it; CNNs on other features hear the character otherwise. Scored as `traversal_terrain` scores a drive: traversal
accuracy at the GPS epochs, the worst drive, and the largest ECE of a drive; mean +- standard deviation over the
training seeds.

    .venv/bin/python research/audio_labelling.py research/results/audio_overlap/<settings> [--switch 0 0.02] [--tilt-db 3]

Writes <settings>/labelling_e<epochs>_tilt<tilt>.md and prints it. Mistakes a clip or two long (a patch of another
terrain beneath the wheel) the smoothing can undo; a character misheard for tens of seconds it cannot.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np
import pandas as pd

from keepoff_dagster.audio.dataset import traversal_accuracy
from keepoff_dagster.formats import TERRAINS

WHEELS = ("terrain_left", "terrain_right")  # the ground-truth columns, channel 0 then 1
FEATURES = ("stft", "mel", "gammatone")


COLUMNS = [f"p_{t}" for t in TERRAINS]


def combined(frames: list[pd.DataFrame], switch: float = 0.0) -> pd.DataFrame:
    """The clips' probabilities averaged over CNNs (the same clips in the same order), smoothed along each wheel's
    track when `switch` (a terrain change's probability a clip) is set, the terrain their argmax."""
    out = frames[0].drop(columns=[*COLUMNS, "terrain"]).copy()
    mean = np.mean([f[COLUMNS].to_numpy() for f in frames], axis=0)
    if switch:
        for channel in np.unique(out["channel"]):
            rows = np.flatnonzero(out["channel"].to_numpy() == channel)
            rows = rows[np.argsort(out["t_start_us"].to_numpy()[rows])]
            mean[rows] = along_track(mean[rows], switch)
    out["terrain"] = np.asarray(TERRAINS)[mean.argmax(1)]
    out[COLUMNS] = mean
    return out


def along_track(probabilities: np.ndarray, switch: float | np.ndarray) -> np.ndarray:
    """Forward-backward over one wheel's clips [n, terrains] in time order: the terrain moves from clip to clip to
    another at random with probability `switch` (one, or one a step [n - 1]), else stays; the CNN's probabilities as
    the clips' evidence."""
    n, k = probabilities.shape
    stay = 1 - np.broadcast_to(np.asarray(switch, np.float64), (max(n - 1, 0),))
    forward = np.empty_like(probabilities)
    forward[0] = probabilities[0] / probabilities[0].sum()
    for i in range(1, n):
        forward[i] = (stay[i - 1] * forward[i - 1] + (1 - stay[i - 1]) * (1 - forward[i - 1]) / (k - 1)) * probabilities[i]
        forward[i] /= forward[i].sum()
    backward = np.ones_like(probabilities)
    for i in range(n - 2, -1, -1):
        message = probabilities[i + 1] * backward[i + 1]
        backward[i] = stay[i] * message + (1 - stay[i]) * (message.sum() - message) / (k - 1)
        backward[i] /= backward[i].sum()
    posterior = forward * backward
    return posterior / posterior.sum(axis=1, keepdims=True)


def drive_truth(t_gps: np.ndarray, codes: np.ndarray) -> pd.DataFrame:
    """The true terrain under each wheel at a drive's GPS epochs (s from its start; codes [epochs, 2] into TERRAINS),
    as `traversal_accuracy` takes it."""
    return pd.DataFrame(
        {"timestamp": np.round(t_gps * 1e6).astype(np.int64)}
        | {column: np.asarray(TERRAINS)[codes[:, k]] for k, column in enumerate(WHEELS)}
    )


def scores(park: Path, members: tuple[str, ...], seed: int, tilt_db: float, epochs: int, switch: float) -> dict | None:
    """Every drive of `park` labelled by `members` (features) of training seed `seed`: accuracy, worst drive, ECE."""
    drives = {}
    for path in sorted((park / "drives").glob("*.npz")):
        kept = [park / "predictions" / f"{f}_tilt{tilt_db:g}_e{epochs}_seed{seed}" / f"{path.stem}.csv" for f in members]
        if not all(p.exists() for p in kept):
            return None
        drive = np.load(path)
        truth = drive_truth(drive["t_gps"], drive["truth"])
        drives[path.stem] = traversal_accuracy(combined([pd.read_csv(p) for p in kept], switch), truth, WHEELS)
    worst = min(drives, key=lambda name: drives[name]["accuracy"])
    return {
        "traversal_accuracy": float(np.mean([d["accuracy"] for d in drives.values()])),
        "worst_drive": drives[worst]["accuracy"],
        "worst_name": worst,
        "worst_ece": max(d["ece"] for d in drives.values()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("settings", type=Path)
    parser.add_argument("--tilt-db", type=float, default=3.0)
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--train-seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--switch", type=float, nargs="+", default=[0.0], help="terrain changes a clip (0: no smoothing)")
    parser.add_argument("--features", nargs="+", default=list(FEATURES), help="the CNNs alone, and in every combination")
    args = parser.parse_args()
    rules = [c for size in range(1, len(args.features) + 1) for c in itertools.combinations(args.features, size)]
    head = "| park | CNNs | switch a clip | traversal accuracy | worst drive | largest ECE of a drive | worst drives |"
    lines = [head, "|" + " --- |" * 7]
    for park in sorted(args.settings.glob("seed*")):
        for members, switch in itertools.product(rules, args.switch):
            rows = [r for s in args.train_seeds if (r := scores(park, members, s, args.tilt_db, args.epochs, switch))]
            if not rows:
                continue
            frame = pd.DataFrame(rows)
            cells = [f"{frame[m].mean():.4f} +- {frame[m].std(ddof=0):.4f}" for m in ("traversal_accuracy", "worst_drive")]
            lines.append(
                f"| {park.name} | {' + '.join(members)} | {switch:g} | {' | '.join(cells)} | {frame['worst_ece'].mean():.3f} | "
                f"{', '.join(frame['worst_name'])} ({len(rows)} seeds) |"
            )
    text = "\n".join(lines) + "\n"
    (args.settings / f"labelling_e{args.epochs}_tilt{args.tilt_db:g}.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
