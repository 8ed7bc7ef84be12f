"""sequence.json and the sequence folder, and the raw-area catalogue."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from keepoff_dagster.formats import BadDataError, Sequence, discover_recordings, read_sequence_config


def test_config_round_trip(small_sequence: Path) -> None:
    config = read_sequence_config(small_sequence / "sequence.json")
    assert config.sequence_id == "seq-a" and config.radar.num_bins == 64
    assert [m.mount.y for m in config.microphones] == [-0.28, 0.28]


@pytest.mark.parametrize(
    ("drop", "field"),
    [(("radar", "range_resolution_m"), "radar.range_resolution_m"), (("origin",), "origin"), (("microphones",), "microphones")],
)
def test_config_without_geometry_origin_or_microphones_is_an_error_not_a_default(
    small_sequence: Path, drop: tuple[str, ...], field: str
) -> None:
    path = small_sequence / "sequence.json"
    raw = json.loads(path.read_text())
    *parents, last = drop
    holder = raw
    for key in parents:
        holder = holder[key]
    del holder[last]
    path.write_text(json.dumps(raw))
    with pytest.raises(BadDataError, match=rf"sequence\.json: invalid sequence config: {field}: Field required"):
        read_sequence_config(path)


def test_config_rejects_non_finite_numbers(small_sequence: Path) -> None:
    path = small_sequence / "sequence.json"
    path.write_text(path.read_text().replace('"range_resolution_m": 0.5', '"range_resolution_m": NaN'))
    with pytest.raises(BadDataError, match="radar.range_resolution_m: Input should be a finite number"):
        read_sequence_config(path)


def test_config_errors_name_the_field(tmp_path: Path) -> None:
    path = tmp_path / "sequence.json"
    path.write_text(json.dumps({"sequence_id": "x", "radar": {"num_azimuths": 40, "num_bins": -3}}))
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
    catalogue, skipped = discover_recordings(raw_area)
    assert skipped.empty
    sessions = catalogue[catalogue["kind"] == "terrain_session"]
    sequences = catalogue[catalogue["kind"] == "sequence"]
    assert sorted(sessions["terrain"]) == ["asphalt", "grass", "gravel"]
    assert sessions["duration_s"].tolist() == [0.5, 0.5, 0.5]
    assert sequences.set_index("recording_id")["num_scans"].to_dict() == {"seq-train": 3, "seq-test": 2}
    assert sequences.set_index("recording_id")["split"].to_dict() == {"seq-train": "train", "seq-test": "test"}
    assert len(discover_recordings(raw_area / "nothing-here")[0]) == 0


def test_the_catalogue_keeps_the_good_sequences_and_names_the_bad(raw_area: Path) -> None:
    (raw_area / "test" / "seq-test" / "sequence.json").write_text("{corrupt")
    twin = raw_area / "test" / "seq-twin"
    shutil.copytree(raw_area / "train" / "seq-train", twin)
    unfinished = raw_area / "train" / "seq-unfinished"
    shutil.copytree(raw_area / "train" / "seq-train", unfinished)
    (unfinished / "sequence.json").unlink()
    catalogue, skipped = discover_recordings(raw_area)
    assert catalogue.loc[catalogue["kind"] == "sequence", "recording_id"].tolist() == []  # seq-train has a twin
    problems = dict(zip(skipped["path"].map(lambda p: Path(p).name), skipped["problem"], strict=True))
    assert "not valid JSON" in problems["seq-test"]
    assert "incomplete sequence: no sequence.json" in problems["seq-unfinished"]
    assert problems["seq-train"] == f"sequence_id 'seq-train' is also that of {twin}"
    assert str(raw_area / "train" / "seq-train") in problems["seq-twin"]
    assert len(catalogue[catalogue["kind"] == "terrain_session"]) == 3


def test_a_listing_that_disagrees_with_the_scans_is_named(small_sequence: Path) -> None:
    listing = small_sequence / "radar.timestamps"
    first = listing.read_text().splitlines()[0]
    listing.write_text(first + "\n")
    with pytest.raises(BadDataError, match=r"radar\.timestamps: lists 1 scans, radar/ holds 3 PNGs: 2 PNGs of radar/ are not"):
        _ = Sequence(small_sequence).scan_timestamps
    listing.write_text(first + "\n" + "1999999999999999 1\n")
    with pytest.raises(BadDataError, match="1 listed scans have no PNG"):
        _ = Sequence(small_sequence).scan_timestamps
