"""sequence.json and the sequence folder, and the raw-area catalogue."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from keepoff_dagster.formats import BadDataError, Sequence, SequenceConfig, discover_recordings, read_sequence_config


def test_config_round_trip_and_defaults(small_sequence: Path) -> None:
    config = read_sequence_config(small_sequence / "sequence.json")
    assert config.sequence_id == "seq-a" and config.radar.num_bins == 64
    assert [m.mount.y for m in config.microphones] == [-0.28, 0.28]
    assert SequenceConfig(sequence_id="x").radar.range_resolution_m == 0.0438


def test_config_errors_name_the_field(tmp_path: Path) -> None:
    path = tmp_path / "sequence.json"
    path.write_text(json.dumps({"sequence_id": "x", "radar": {"num_bins": -3}}))
    with pytest.raises(BadDataError, match=r"sequence\.json: invalid sequence config: radar\.num_bins"):
        read_sequence_config(path)
    path.write_text("{not json")
    with pytest.raises(BadDataError, match="not valid JSON"):
        read_sequence_config(path)
    with pytest.raises(BadDataError, match="missing"):
        read_sequence_config(tmp_path / "nope.json")


def test_sequence_lists_scans_lazily_and_reads_them(small_sequence: Path) -> None:
    sequence = Sequence(small_sequence)
    stamps = sequence.scan_timestamps
    assert len(stamps) == 3
    scans = list(sequence.iter_scans())
    assert [s.timestamp_us for s in scans] == stamps.tolist()
    assert len(sequence.gps()) == 5 and len(sequence.vo()) == 19
    samples, rate = sequence.read_audio(sequence.audio_paths[0])
    assert samples.shape == (44_100, 2) and rate == 44_100
    assert not sequence.has_ground_truth


def test_sequence_checks_scan_names_and_sizes(small_sequence: Path) -> None:
    sequence = Sequence(small_sequence)
    first, second = (sequence.scan_path(int(t)) for t in sequence.scan_timestamps[:2])
    second.write_bytes(first.read_bytes())  # a file whose row 0 is another scan's
    with pytest.raises(BadDataError, match="row 0.*differs from the file name"):
        sequence.read_scan(int(sequence.scan_timestamps[1]))
    (small_sequence / "radar.timestamps").unlink()
    assert len(Sequence(small_sequence).scan_timestamps) == 3  # falls back to the PNG names


def test_catalogue_of_a_raw_area(raw_area: Path) -> None:
    catalogue = discover_recordings(raw_area)
    sessions = catalogue[catalogue["kind"] == "terrain_session"]
    sequences = catalogue[catalogue["kind"] == "sequence"]
    assert sorted(sessions["terrain"]) == ["asphalt", "grass", "gravel"]
    assert sessions["duration_s"].tolist() == [0.5, 0.5, 0.5]
    assert sequences.set_index("recording_id")["num_scans"].to_dict() == {"seq-train": 3, "seq-test": 2}
    assert sequences.set_index("recording_id")["split"].to_dict() == {"seq-train": "train", "seq-test": "test"}
    assert len(discover_recordings(raw_area / "nothing-here")) == 0
