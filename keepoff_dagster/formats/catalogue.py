"""The catalogue of a raw area: per-terrain audio sessions and recording sequences found on disk."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

from keepoff_dagster.formats.audio import wav_info
from keepoff_dagster.formats.errors import BadDataError
from keepoff_dagster.formats.files import source
from keepoff_dagster.formats.sequence import TERRAINS, Sequence

if TYPE_CHECKING:  # pandas is imported where a table is read or written: with pyarrow, 80 MiB and 0.4 s a process
    import pandas as pd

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


SKIPPED_COLUMNS = {"path": "string", "problem": "string"}


def discover_recordings(raw_root: str | os.PathLike[str]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """One row per terrain session (`terrain_audio/<terrain>/*.wav`) and sequence (`<split>/<id>/`); and what was skipped.

    Reads headers and configs only, never the bulk data, so it is cheap on a large raw area.
    A recording that cannot be used (an unreadable header or sequence.json, a sequence folder
    without its sequence.json, which is written last and so marks it complete, two folders
    with one sequence_id) is left out and listed with its problem in the second frame, so one
    bad folder never hides the good ones.
    """
    import pandas as pd  # lazily: see the module's imports

    root = source(raw_root)  # a local folder or a lake on an object store (the paths recorded are its URLs)
    rows: list[dict[str, object]] = []
    skipped: list[dict[str, str]] = []
    for terrain in TERRAINS:
        for wav in sorted((root / "terrain_audio" / terrain).glob("*.wav")):
            try:
                info = wav_info(wav)
            except BadDataError as error:
                skipped.append({"path": str(wav), "problem": error.problem})
                continue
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
    sequences: list[dict[str, object]] = []
    for split in SPLITS:
        for folder in sorted(p for p in (root / split).glob("*") if p.is_dir() and not p.name.startswith(".")):
            try:
                sequences.append(_sequence_row(folder, split))
            except BadDataError as error:
                skipped.append({"path": str(folder), "problem": str(error)})
    folders: dict[object, list[str]] = {}
    for row in sequences:
        folders.setdefault(row["recording_id"], []).append(str(row["path"]))
    for row in sequences:
        twins = folders[row["recording_id"]]
        if len(twins) > 1:
            others = ", ".join(p for p in twins if p != row["path"])
            skipped.append({"path": str(row["path"]), "problem": f"sequence_id {row['recording_id']!r} is also that of {others}"})
        else:
            rows.append(row)
    frame = pd.DataFrame(rows, columns=list(CATALOGUE_COLUMNS)).astype(CATALOGUE_COLUMNS)
    return frame, pd.DataFrame(skipped, columns=list(SKIPPED_COLUMNS)).astype(SKIPPED_COLUMNS)


def catalogued_sessions(catalogue: pd.DataFrame) -> list[tuple[str, Path]]:
    """(terrain, WAV) of every terrain session of a catalogue, in its order: terrain by terrain, by file name."""
    sessions = catalogue[catalogue["kind"] == "terrain_session"]
    return [(str(terrain), source(path)) for terrain, path in zip(sessions["terrain"], sessions["path"], strict=True)]


def _sequence_row(folder: Path, split: str) -> dict[str, object]:
    """A sequence's catalogue row; BadDataError when it is incomplete or unreadable."""
    if not (folder / "sequence.json").is_file():
        raise BadDataError(folder, "incomplete sequence: no sequence.json (it is written last)")
    sequence = Sequence(folder)
    audio = [wav_info(p) for p in sequence.audio_paths]
    return {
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
