"""The catalogue of a raw area: per-terrain audio sessions and recording sequences found on disk."""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd

from keepoff_dagster.formats.audio import wav_info
from keepoff_dagster.formats.sequence import TERRAINS, Sequence

SPLITS = ("train", "test")
CATALOGUE_COLUMNS = {
    "kind": "string",  # terrain_session | sequence
    "split": "string",  # train | test for sequences; empty for sessions
    "recording_id": "string",
    "terrain": "string",  # a session's terrain; empty for sequences
    "path": "string",
    "duration_s": "float64",
    "sample_rate": "Int64",
    "channels": "Int64",
    "num_scans": "Int64",
    "range_mode": "string",
    "range_resolution_m": "float64",
    "has_ground_truth": "boolean",
}


def discover_recordings(raw_root: str | os.PathLike[str]) -> pd.DataFrame:
    """One row per terrain session (`terrain_audio/<terrain>/*.wav`) and sequence (`<split>/<id>/`).

    Reads headers and configs only, never the bulk data, so it is cheap on a large raw area.
    A malformed file raises BadDataError naming it.
    """
    root = Path(raw_root)
    rows: list[dict[str, object]] = []
    for terrain in TERRAINS:
        for wav in sorted((root / "terrain_audio" / terrain).glob("*.wav")):
            info = wav_info(wav)
            rows.append(
                {
                    "kind": "terrain_session",
                    "split": "",
                    "recording_id": wav.stem,
                    "terrain": terrain,
                    "path": str(wav),
                    "duration_s": info.duration_s,
                    "sample_rate": info.sample_rate,
                    "channels": info.channels,
                }
            )
    for split in SPLITS:
        for folder in sorted(p.parent for p in (root / split).glob("*/sequence.json")):
            sequence = Sequence(folder)
            audio = [wav_info(p) for p in sequence.audio_paths]
            rows.append(
                {
                    "kind": "sequence",
                    "split": split,
                    "recording_id": sequence.sequence_id,
                    "terrain": "",
                    "path": str(folder),
                    "duration_s": sum(a.duration_s for a in audio),
                    "sample_rate": audio[0].sample_rate if audio else None,
                    "channels": audio[0].channels if audio else None,
                    "num_scans": len(sequence.scan_timestamps),
                    "range_mode": sequence.config.radar.range_mode,
                    "range_resolution_m": sequence.config.radar.range_resolution_m,
                    "has_ground_truth": sequence.has_ground_truth,
                }
            )
    frame = pd.DataFrame(rows, columns=list(CATALOGUE_COLUMNS))
    return frame.astype(CATALOGUE_COLUMNS)
