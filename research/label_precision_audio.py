"""What the weak radar labels' precision owes to the audio (issue 44): each drive's labels painted from the lake's
traversal_terrain, and again from perfect audio (each clip the true terrain under its wheel at the GPS fix it holds,
with probability 1), on the same fused trajectory and scans. Where the two agree, the painting (trajectory, footprint,
range), not the audio, sets the figure.

    .venv/bin/python research/label_precision_audio.py data_lake /tmp/other --out research/results/label_precision_audio.md \
        --reliability docs/reliability_traversal_demo.png

With --reliability, also the reliability diagram of every drive's traversal predictions pooled over the lakes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd

from keepoff_dagster.audio.calibration import expected_calibration_error, reliability
from keepoff_dagster.audio.dataset import clips_holding, traversal_matches
from keepoff_dagster.formats import TERRAINS, Sequence
from keepoff_dagster.formats.cartesian import CartesianConfig
from keepoff_dagster.formats.catalogue import SPLITS
from keepoff_dagster.presets import PRESETS
from keepoff_dagster.radar.labels import LabelConfig, summarise_precision
from keepoff_dagster.radar.scans import label_scan
from keepoff_dagster.sim.dataset import MARKER
from keepoff_dagster.trajectory.terrain_track import label_track
from keepoff_dagster.viz import reliability_png


def perfect(predictions: pd.DataFrame, sequence: Sequence) -> pd.DataFrame:
    """`predictions` with each clip holding a GPS fix set to the true terrain there, certain; the others dropped."""
    truth = sequence.true_terrain()
    rows = []
    for channel, column in enumerate(("terrain_left", "terrain_right")):
        own = predictions[predictions["channel"] == channel].sort_values("t_start_us").reset_index(drop=True)
        index, inside = clips_holding(own, truth["timestamp"].to_numpy())
        clips = own.iloc[index[inside]].copy()
        clips["terrain"] = truth[column].to_numpy()[inside]
        for terrain in TERRAINS:
            clips[f"p_{terrain}"] = (clips["terrain"] == terrain).astype(float)
        rows.append(clips)
    return pd.concat(rows, ignore_index=True)


def counts(sequence: Sequence, fused: pd.DataFrame, predictions: pd.DataFrame, cartesian: CartesianConfig) -> pd.DataFrame:
    """Each scan's label-quality counts, the sequence's scans painted from `predictions` at `cartesian`."""
    track = label_track(predictions, fused, sequence.config.microphones)
    return pd.DataFrame(
        [label_scan(scan, sequence, fused, track, cartesian, LabelConfig()).quality for scan in sequence.iter_scans()]
    )


def row(lake: str, drive: str, accuracy: float, audio: pd.DataFrame, truth: pd.DataFrame) -> dict:
    """One table row: the pooled precisions of `audio`'s and `truth`'s counts."""
    audio, truth = summarise_precision(audio), summarise_precision(truth)
    return {
        "lake": lake,
        "drive": drive,
        "traversal accuracy": accuracy,
        "route, audio": audio["route_precision"],
        "route, perfect audio": truth["route_precision"],
        "not route, audio": audio["non_route_precision"],
        "not route, perfect audio": truth["non_route_precision"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("lakes", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, help="also write the table here (markdown)")
    parser.add_argument("--reliability", type=Path, help="also draw the pooled reliability diagram here (PNG)")
    args = parser.parse_args()
    rows, every_match = [], []
    for lake in args.lakes:
        pooled: dict[str, list[pd.DataFrame]] = {"audio": [], "truth": []}
        cartesian = PRESETS[json.loads((lake / "raw" / MARKER).read_text())["preset"]].geometry  # as the lake stored them
        for folder in sorted(p for split in SPLITS for p in (lake / "raw" / split).glob("*") if p.is_dir()):
            sequence = Sequence(folder)
            fused = pd.read_parquet(lake / "assets" / "fused_trajectory" / f"{folder.name}.parquet")
            predictions = pd.read_parquet(lake / "assets" / "traversal_terrain" / f"{folder.name}.parquet")
            audio = counts(sequence, fused, predictions, cartesian)
            truth = counts(sequence, fused, perfect(predictions, sequence), cartesian)
            pooled["audio"].append(audio)
            pooled["truth"].append(truth)
            matches = traversal_matches(predictions, sequence.true_terrain())
            every_match.append(matches)
            rows.append(row(lake.name, folder.name, float((matches["true"] == matches["predicted"]).mean()), audio, truth))
            print(rows[-1], flush=True)
        rows.append(row(lake.name, "all drives", np.nan, pd.concat(pooled["audio"]), pd.concat(pooled["truth"])))
    table = pd.DataFrame(rows).to_markdown(index=False, floatfmt=".4f")
    print(table)
    if args.out:
        args.out.write_text(f"`{' '.join(['research/label_precision_audio.py', *map(str, args.lakes)])}`\n\n{table}\n")
    if args.reliability:
        matches = pd.concat(every_match, ignore_index=True)
        correct = (matches["true"] == matches["predicted"]).to_numpy()
        confidence = matches["confidence"].to_numpy()
        title = f"traversal predictions, {len(rows) - len(args.lakes)} demo drives of {len(args.lakes)} parks"
        ece = expected_calibration_error(confidence, correct)
        reliability_png(reliability(confidence, correct), ece, args.reliability, title)


if __name__ == "__main__":
    main()
