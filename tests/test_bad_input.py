"""Bad input and faults at the command line: nothing lost, nothing silently wrong, one line and never a traceback.

Each test is a row of the "Bad input and faults" table in docs/command_line.md.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import soundfile as sf
import torch
from conftest import keepoff, synthetic_scan, write_small_sequence
from dagster import DagsterInstance, build_input_context, materialize
from upath import UPath

from keepoff_dagster import presets
from keepoff_dagster.cli import main
from keepoff_dagster.definitions import build_definitions
from keepoff_dagster.formats import (
    BadDataError,
    Sequence,
    encode_scan,
    limits,
    read_wav,
    write_mask,
    write_scan,
    write_wav,
)
from keepoff_dagster.formats.cartesian import pixel_coordinates
from keepoff_dagster.formats.errors import recorded_warnings
from keepoff_dagster.resources.lake import TorchModelIOManager
from keepoff_dagster.segmentation.unet import UNet, UNetConfig, to_artifact
from keepoff_dagster.sim.config import parse_override

KEEPOFF = Path(sys.executable).parent / "keepoff"


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """`keepoff ARGV` in process (`conftest.keepoff`): (exit status, stdout, stderr)."""
    done = keepoff(capsys, *argv)
    return done.returncode, done.stdout, done.stderr


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()
    }


# --- data loss -------------------------------------------------------------------------------


def test_segment_refuses_an_out_that_is_the_scans_folder(capsys, small_sequence: Path, route_model: Path) -> None:
    before = digest(small_sequence)
    for out in (small_sequence / "radar", small_sequence / "radar" / "." / ""):
        code, _, err = run(capsys, "segment", str(small_sequence), "--out", str(out), "--model", str(route_model))
        assert code == 2 and "would land among (and replace) them" in one_line(err)
    assert digest(small_sequence) == before


def test_classify_audio_refuses_to_write_over_its_wav(capsys, wav: Path, terrain_model: Path, tmp_path: Path) -> None:
    before = wav.read_bytes()
    (tmp_path / "link.csv").symlink_to(wav)
    for out in (wav, tmp_path / "." / wav.name, tmp_path / "link.csv"):
        code, _, err = run(capsys, "classify-audio", str(wav), "--out", str(out), "--model", str(terrain_model))
        assert code == 2 and "would overwrite an input" in one_line(err)
    assert wav.read_bytes() == before


def test_simulate_refuses_a_folder_it_did_not_write(capsys, tmp_path: Path) -> None:
    kept = tmp_path / "mine" / "train" / "train-00-short"
    kept.mkdir(parents=True)
    (kept / "notes.txt").write_text("my field notes")
    code, _, err = run(capsys, "simulate", "--preset", "tiny", "--out", str(tmp_path / "mine"))
    assert code == 2 and "not empty and not a keepoff simulation" in one_line(err)
    code, _, err = run(capsys, "simulate", "--preset", "tiny", "--out", str(tmp_path / "mine"), "--force")
    assert code == 2 and (kept / "notes.txt").read_text() == "my field notes"


def test_simulate_replaces_a_previous_simulation_whole_only_with_force(capsys, tmp_path: Path) -> None:
    out = tmp_path / "raw"
    two = ["--set", 'sequences=[{"split": "train", "duration_s": 6}, {"split": "test", "duration_s": 6}]']
    small = ["--set", "audio.session_s=1", "--set", "audio.sessions_per_terrain=1", "--workers", "1"]
    assert run(capsys, "simulate", "--preset", "tiny", "--out", str(out), *two, *small)[0] == 0
    code, _, err = run(capsys, "simulate", "--preset", "tiny", "--out", str(out), "--seed", "1", *small)
    assert code == 2 and "holds a simulation (preset tiny, seed 0); pass --force" in one_line(err)
    one = ["--set", 'sequences=[{"split": "test", "duration_s": 6}]']
    assert run(capsys, "simulate", "--preset", "tiny", "--out", str(out), "--seed", "1", "--force", *one, *small)[0] == 0
    assert sorted(p.name for p in out.glob("*/*-*")) == ["test-00-short"]  # no stale sequence of the other run
    assert json.loads((out / "simulation.json").read_text())["seed"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw"]  # no staging or replaced folder left beside it


def test_a_sequence_without_its_sequence_json_is_incomplete(small_sequence: Path) -> None:
    from keepoff_dagster.formats import BadDataError, Sequence

    (small_sequence / "sequence.json").unlink()
    with pytest.raises(BadDataError, match="sequence.json is missing"):
        Sequence(small_sequence)


# --- confident wrong answers -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("bins", "azimuths", "problem"), [(5, 40, "expected 75 \\(64 bins\\)"), (64, 37, "height 37 azimuths, expected 40")]
)
def test_segment_checks_each_scan_against_sequence_json(
    capsys, small_sequence: Path, route_model: Path, tmp_path: Path, bins: int, azimuths: int, problem: str
) -> None:
    stamp = int((small_sequence / "radar.timestamps").read_text().split()[0])
    write_scan(small_sequence / "radar" / f"{stamp}.png", synthetic_scan(stamp, num_azimuths=azimuths, num_bins=bins))
    code, out, err = run(capsys, "segment", str(small_sequence), "--out", str(tmp_path / "out"), "--model", str(route_model))
    assert code == 1 and "2 of 3 scans segmented" in out
    lines = err.strip().splitlines()
    assert len(lines) == 2 and f"{stamp}.png" in lines[0] and __import__("re").search(problem, lines[0])
    assert "1 of 3 scans could not be read" in lines[1]
    assert len(list((tmp_path / "out").glob("*_overlay.png"))) == 2  # the good scans after the bad one were segmented


def test_segment_reads_the_geometry_from_sequence_json_and_never_guesses(
    capsys, small_sequence: Path, route_model: Path, tmp_path: Path
) -> None:
    path = small_sequence / "sequence.json"
    raw = json.loads(path.read_text())
    del raw["radar"]["range_resolution_m"]
    path.write_text(json.dumps(raw))
    code, _, err = run(capsys, "segment", str(small_sequence), "--out", str(tmp_path / "out"), "--model", str(route_model))
    assert code == 1 and "radar.range_resolution_m: Field required" in one_line(err)


def test_segment_names_a_listing_that_disagrees_with_radar(
    capsys, small_sequence: Path, route_model: Path, tmp_path: Path
) -> None:
    listing = small_sequence / "radar.timestamps"
    listing.write_text(listing.read_text().splitlines()[0] + "\n")
    code, _, err = run(capsys, "segment", str(small_sequence), "--out", str(tmp_path / "out"), "--model", str(route_model))
    assert code == 1 and "radar.timestamps: lists 1 scans, radar/ holds 3 PNGs" in one_line(err)


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_classify_audio_rejects_non_finite_samples(capsys, tmp_path: Path, terrain_model: Path, value: float) -> None:
    samples = np.zeros((44_100, 2), np.float32)
    samples[1000, 0] = value
    sf.write(tmp_path / "bad.wav", samples, 44_100, subtype="FLOAT")
    code, _, err = run(
        capsys, "classify-audio", str(tmp_path / "bad.wav"), "--out", str(tmp_path / "p.csv"), "--model", str(terrain_model)
    )
    assert code == 1 and "sample 1000 of channel 0" in one_line(err) and not (tmp_path / "p.csv").exists()


def test_classify_audio_refuses_a_rate_the_features_cannot_use(capsys, tmp_path: Path, terrain_model: Path) -> None:
    sf.write(tmp_path / "phone.wav", np.zeros((8_000, 2), np.float32), 8_000)
    code, _, err = run(
        capsys, "classify-audio", str(tmp_path / "phone.wav"), "--out", str(tmp_path / "p.csv"), "--model", str(terrain_model)
    )
    assert code == 1 and "recorded at 8000 Hz, below the 44100 Hz the features need" in one_line(err)


def test_classify_audio_names_a_recording_shorter_than_a_clip(capsys, tmp_path: Path, terrain_model: Path) -> None:
    write_wav(tmp_path / "blip.wav", np.zeros((4_410, 2), np.float32), 44_100)
    code, _, err = run(
        capsys, "classify-audio", str(tmp_path / "blip.wav"), "--out", str(tmp_path / "p.csv"), "--model", str(terrain_model)
    )
    assert code == 1 and "0.100 s of audio, shorter than one 0.5 s clip" in one_line(err)


def test_classify_audio_writes_its_csv(capsys, wav: Path, terrain_model: Path, tmp_path: Path) -> None:
    code, out, _ = run(capsys, "classify-audio", str(wav), "--out", str(tmp_path / "p.csv"), "--model", str(terrain_model))
    assert code == 0 and "2 clips of 0.5 s" in out
    assert (tmp_path / "p.csv").read_text().splitlines()[0] == "t_start_us,t_end_us,channel,terrain,p_grass,p_gravel,p_asphalt"


def test_evaluate_gives_valid_json_scores_unknown_predictions_and_lists_extras(capsys, tmp_path: Path) -> None:
    truth, predicted = tmp_path / "gt", tmp_path / "pred"
    write_mask(truth / "1.png", np.array([[1, 0, 0, 255]], np.uint8))
    write_mask(predicted / "1.png", np.array([[255, 255, 0, 1]], np.uint8))
    write_mask(predicted / "2.png", np.zeros((1, 4), np.uint8))
    code, out, err = run(capsys, "evaluate", str(predicted), str(truth))
    result = json.loads(out)
    assert code == 0 and result["unknown_predictions"] == 2 and result["unmatched_predictions"] == ["2.png"]
    assert result["pixel_accuracy"] == pytest.approx(1 / 3)  # two of the three known pixels were left unknown: wrong
    assert result["recall"] == 0.0 and result["precision"] is None and "1 predictions have no true mask" in one_line(err)
    write_mask(truth / "1.png", np.full((1, 4), 255, np.uint8))
    code, out, _ = run(capsys, "evaluate", str(predicted), str(truth))
    assert code == 0 and json.loads(out)["route_iou"] is None and "NaN" not in out


def test_evaluate_notices_swapped_arguments(capsys, tmp_path: Path) -> None:
    truth, predicted = tmp_path / "gt", tmp_path / "pred"
    write_mask(truth / "1.png", np.array([[1, 0]], np.uint8))
    write_mask(predicted / "1.png", np.array([[1, 0]], np.uint8))
    (predicted / "1_overlay.png").write_bytes((predicted / "1.png").read_bytes())
    code, _, err = run(capsys, "evaluate", str(truth), str(predicted))
    assert code == 2 and "the order is PRED_DIR GT_DIR" in one_line(err)


def test_simulate_rejects_non_finite_configuration(capsys, tmp_path: Path) -> None:
    for value in ("NaN", "Infinity", "-Infinity"):
        code, _, err = run(
            capsys, "simulate", "--preset", "tiny", "--out", str(tmp_path / "x"), "--set", f"radar.gravel_db={value}"
        )
        assert code == 2 and "radar.gravel_db" in one_line(err) and "finite number" in err
    assert not (tmp_path / "x").exists()


# --- one line, never a traceback -------------------------------------------------------------


@pytest.mark.parametrize(
    "argv",
    [
        ["segment", "SCANS", "--out", "OUT", "--cart-width", "0"],
        ["segment", "SCANS", "--out", "OUT", "--cart-resolution", "0"],
        ["segment", "SCANS", "--out", "OUT", "--range-resolution", "nan"],
        ["classify-audio", "a.wav", "--out", "a.csv", "--clip", "-1"],
        ["simulate", "--out", "OUT", "--workers", "two"],
    ],
    ids=["cart-width 0", "cart-resolution 0", "range-resolution nan", "clip -1", "workers two"],
)
def test_numeric_flags_are_checked_by_argparse(capsys, argv: list[str]) -> None:
    code, _, err = run(capsys, *argv)
    assert code == 2 and "Traceback" not in err and "error: argument" in err.strip().splitlines()[-1]


def _png_header(width: int, height: int) -> bytes:
    """A PNG whose header claims width x height 8-bit greyscale pixels (and one empty data chunk)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(b""))
        + chunk(b"IEND", b"")
    )


def test_a_folder_with_bad_scans_segments_the_good_and_names_the_bad(capsys, tmp_path: Path, route_model: Path) -> None:
    scans = tmp_path / "scans"
    for k in range(3):
        write_scan(scans / f"{1000 + k}.png", synthetic_scan(1000 + k, num_bins=64))
    (scans / "0999.png").write_bytes(_png_header(200_000, 200_000))
    (scans / "1001.png").write_text("not a png")
    code, out, err = run(
        capsys, "segment", str(scans), "--out", str(tmp_path / "out"), "--model", str(route_model), "--range-resolution", "0.5"
    )
    assert code == 1 and "2 of 4 scans segmented" in out
    lines = err.strip().splitlines()
    assert "0999.png: PNG header says 200000 x 200000 pixels" in lines[0] and "1001.png: not a PNG file" in lines[1]
    assert "2 of 4 scans could not be read" in lines[2] and "Traceback" not in err


def test_a_text_file_as_model_is_one_line(capsys, tmp_path: Path, small_sequence: Path, wav: Path, route_model: Path) -> None:
    (tmp_path / "model.pt").write_text("not a model")
    code, _, err = run(
        capsys, "segment", str(small_sequence), "--out", str(tmp_path / "out"), "--model", str(tmp_path / "model.pt")
    )
    assert code == 1 and "model.pt: not a torch model file" in one_line(err)
    code, _, err = run(capsys, "classify-audio", str(wav), "--out", str(tmp_path / "p.csv"), "--model", str(route_model))
    assert code == 1 and "route.pt: a torch file, but not a keepoff terrain classifier" in one_line(err)


def test_an_out_that_cannot_be_a_folder_is_one_line(capsys, tmp_path: Path, small_sequence: Path, route_model: Path) -> None:
    (tmp_path / "taken").write_text("a file")
    code, _, err = run(capsys, "segment", str(small_sequence), "--out", str(tmp_path / "taken"), "--model", str(route_model))
    assert code == 1 and "taken" in one_line(err)
    code, _, err = run(capsys, "simulate", "--preset", "tiny", "--out", str(tmp_path / "taken"))
    assert code == 2 and "taken: a file, not a folder" in one_line(err)


def test_segment_writes_masks_named_by_timestamp(capsys, tmp_path: Path, route_model: Path) -> None:
    sequence = write_small_sequence(tmp_path / "seq")
    code, out, err = run(capsys, "segment", str(sequence), "--out", str(tmp_path / "out"), "--model", str(route_model))
    assert code == 0 and "3 of 3 scans segmented" in out and "Traceback" not in err
    assert len(list((tmp_path / "out").glob("*_overlay.png"))) == 3


# --- faults ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_simulation_digest(tiny_simulation: Path) -> dict[str, str]:
    """The digest of an uninterrupted one-worker `keepoff simulate --preset tiny` (seed 0): conftest's session one."""
    return digest(tiny_simulation)


@pytest.mark.parametrize("signal_number", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_a_killed_simulate_leaves_no_process_and_a_rerun_is_byte_identical(
    tmp_path: Path, signal_number: int, tiny_simulation_digest: dict[str, str]
) -> None:
    out = tmp_path / "raw"
    command = [str(KEEPOFF), "simulate", "--preset", "tiny", "--out", str(out), "--workers", "2"]
    victim = subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".raw.staging-*/train/*/radar/*.png")):  # mid-run: scans are being written
        assert victim.poll() is None and time.monotonic() < deadline, "simulate ended before it could be killed"
        time.sleep(0.05)
    os.kill(victim.pid, signal_number)
    victim.wait(timeout=30)
    deadline = time.monotonic() + 10
    while _group_alive(victim.pid):  # the workers notice within a fraction of a second; 10 s is the bound
        assert time.monotonic() < deadline, "processes of the killed simulate survived"
        time.sleep(0.1)
    assert not out.exists()  # nothing half-written where the dataset goes
    assert main(command[1:]) == 0  # the rerun, in this process (its workers spawned as the command's are)
    assert digest(out) == tiny_simulation_digest
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw"]  # the killed run's staging is gone too


def _group_alive(group: int) -> bool:
    try:
        os.killpg(group, 0)
    except ProcessLookupError:
        return False
    return True


# --- models that load but are not usable (one rule: validated on load, by the CLI and the graph's IO manager alike) --


def _route_artifact(**changes) -> dict:
    torch.manual_seed(0)
    artifact = to_artifact(UNet(UNetConfig(depth=2, width=4)).eval(), {"train_width": 64})
    for where, value in changes.items():
        if where == "weights":
            artifact["state_dict"] = value(artifact["state_dict"])
        elif value is None:
            del artifact["config"][where]
        else:
            artifact["config"][where] = value
    return artifact


def _nan(state: dict) -> dict:
    state = dict(state)
    state["head.weight"] = torch.full_like(state["head.weight"], float("nan"))
    return state


ROUTE_FAULTS = {
    "weights that do not fit the config": (
        {"unet": {"depth": 2, "width": 8}},
        "state_dict down.0.0.weight is (4, 1, 3, 3), but its config's network needs (8, 1, 3, 3)",
    ),
    "no train_width": ({"train_width": None}, "config field train_width is missing"),
    "train_width 0": ({"train_width": 0}, "config field train_width is 0: expected pixels, a positive multiple of 4"),
    "odd train_width": ({"train_width": 63}, "config field train_width is 63"),
    "train_width a string": ({"train_width": "64"}, "config field train_width is '64'"),
    "a depth of 0": ({"unet": {"depth": 0, "width": 4}}, "config field unet.depth is 0"),
    "an unknown U-Net field": (
        {"unet": {"depth": 2, "width": 4, "heads": 3}},
        "config field unet.heads is 3: not a unet setting (depth, width)",
    ),
    "views 3": ({"views": 3}, "config field views is 3: expected one of (1, 2, 4, 8)"),
    "a cut of 1": ({"route_cuts": {"short": 1.0}}, "config field route_cuts.short is 1.0: expected a probability"),
    "a NaN cut": ({"route_cuts": {"long": float("nan")}}, "config field route_cuts.long is nan: expected a probability"),
    "a cut for no range mode": (
        {"route_cuts": {"medium": 0.3}},
        "config field route_cuts.medium is 0.3: not a route_cuts setting (long, short)",
    ),
    "cuts not a table": ({"route_cuts": 0.3}, "config field route_cuts is 0.3: expected a cut a range mode"),
    "NaN weights": ({"weights": _nan}, "state_dict head.weight holds 4 non-finite weights (NaN or inf)"),
}


@pytest.mark.parametrize("case", ROUTE_FAULTS)
def test_a_route_model_that_loads_but_is_not_usable_is_refused_naming_the_field(
    capsys, case: str, tmp_path: Path, small_sequence: Path
) -> None:
    changes, message = ROUTE_FAULTS[case]
    path = tmp_path / "route.pt"
    torch.save(_route_artifact(**changes), path)
    code, _, err = run(capsys, "segment", str(small_sequence), "--out", str(tmp_path / "out"), "--model", str(path))
    assert code == 1 and one_line(err).startswith(f"keepoff segment: {path}: {message}")
    assert not (tmp_path / "out").exists()
    with pytest.raises(BadDataError, match=re.escape(message)):  # the graph's model IO manager: the same rule
        TorchModelIOManager(base_path=UPath(tmp_path)).load_from_path(build_input_context(), UPath(path))


TERRAIN_FAULTS = {
    "sample rate 0": (("features", "sample_rate"), 0, "config field features.sample_rate is 0"),
    "a clip of -1 s": (("clip_s",), -1.0, "config field clip_s is -1.0"),
    "an unknown feature": (("feature",), "mfcc", "config field feature is 'mfcc': expected one of"),
    "dropout 1": (("cnn", "dropout"), 1.0, "config field cnn.dropout is 1.0"),
}


@pytest.mark.parametrize("case", TERRAIN_FAULTS)
def test_a_terrain_model_that_loads_but_is_not_usable_is_refused_naming_the_field(
    capsys, case: str, tmp_path: Path, terrain_model: Path, wav: Path
) -> None:
    where, value, message = TERRAIN_FAULTS[case]
    artifact = torch.load(terrain_model, weights_only=True)
    section = artifact["config"]
    for key in where[:-1]:
        section = section[key]
    section[where[-1]] = value
    torch.save(artifact, terrain_model)
    code, _, err = run(capsys, "classify-audio", str(wav), "--out", str(tmp_path / "p.csv"), "--model", str(terrain_model))
    assert code == 1 and one_line(err).startswith(f"keepoff classify-audio: {terrain_model}: {message}")
    assert not (tmp_path / "p.csv").exists()


# --- outputs that own their folder (one rule for segment and route-map: new, empty or its own, replaced whole) ------


def _map_args(sequence: Path, out: Path, model: Path) -> list[str]:
    return ["route-map", str(sequence), "--out", str(out), "--model", str(model), "--cart-width", "64"]


@pytest.mark.parametrize("command", ["segment", "route-map"])
def test_an_output_folder_holding_files_the_command_did_not_write_is_refused(
    capsys, command: str, tmp_path: Path, small_sequence: Path, route_model: Path
) -> None:
    masks = small_sequence / "ground_truth" / "masks"  # a user's files where the output would go
    write_mask(masks / "1700000000000000.png", np.zeros((8, 8), np.uint8))
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / ("1700000000000000.png" if command == "segment" else "route_map.yaml")).write_text("a user's file")
    for out in (masks, mine):
        before = digest(out)
        argv = (
            ["segment", str(small_sequence), "--out", str(out), "--model", str(route_model)]
            if command == "segment"
            else _map_args(small_sequence, out, route_model)
        )
        code, _, err = run(capsys, *argv)
        if command == "route-map" and out == masks:  # inside the sequence: refused by its own rule first
            assert code == 2 and "inside the sequence" in one_line(err)
        else:
            assert code == 2 and f"did not write (such as {sorted(p.name for p in out.iterdir())[0]})" in one_line(err)
        assert digest(out) == before and not list(out.parent.glob(f".{out.name}.staging-*"))


def test_a_rerun_replaces_its_own_output_whole_and_an_interrupted_one_leaves_the_old(
    capsys, monkeypatch, tmp_path: Path, route_model: Path
) -> None:
    out = tmp_path / "masks"
    three = write_small_sequence(tmp_path / "three", num_scans=3)
    two = write_small_sequence(tmp_path / "two", "seq-b", num_scans=2)
    assert run(capsys, "segment", str(three), "--out", str(out), "--model", str(route_model))[0] == 0
    assert len(list(out.glob("*_overlay.png"))) == 3
    assert run(capsys, "segment", str(two), "--out", str(out), "--model", str(route_model))[0] == 0
    assert len(list(out.glob("*_overlay.png"))) == 2  # the new set whole: none of the first run's left
    before = digest(out)
    (out / "notes.txt").write_text("mine")  # now the folder holds a file segment did not write
    assert run(capsys, "segment", str(three), "--out", str(out), "--model", str(route_model))[0] == 2
    (out / "notes.txt").unlink()

    calls = []

    def fail_on_the_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise OSError(28, "No space left on device", str(out / "x.png"))
        return real(*args, **kwargs)

    from keepoff_dagster.segmentation import inference

    real = inference.segment
    monkeypatch.setattr(inference, "segment", fail_on_the_second)
    assert run(capsys, "segment", str(three), "--out", str(out), "--model", str(route_model))[0] == 1
    assert digest(out) == before and not list(tmp_path.glob(".masks.staging-*"))  # the old set, whole


def test_an_out_that_is_a_symlink_is_followed_and_stays_a_link(capsys, tmp_path: Path, small_sequence: Path, route_model) -> None:
    """simulate --force and segment alike: the folder the link points to is written (replaced whole), the link kept."""
    real, link = tmp_path / "real", tmp_path / "link"
    small = ["--set", "audio.session_s=1", "--set", "audio.sessions_per_terrain=1", "--workers", "1"]
    one = ["--set", 'sequences=[{"split": "test", "duration_s": 6}]']
    assert run(capsys, "simulate", "--preset", "tiny", "--out", str(real), *one, *small)[0] == 0
    link.symlink_to(real)
    code, _, err = run(capsys, "simulate", "--preset", "tiny", "--out", str(link), "--seed", "1", "--force", *one, *small)
    assert code == 0, err
    assert link.is_symlink() and link.resolve() == real.resolve()
    assert json.loads((real / "simulation.json").read_text())["seed"] == 1
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]  # nothing replaced or staged left beside
    masks, masks_link = tmp_path / "masks", tmp_path / "masks-link"
    masks.mkdir()
    masks_link.symlink_to(masks)
    assert run(capsys, "segment", str(small_sequence), "--out", str(masks_link), "--model", str(route_model))[0] == 0
    assert masks_link.is_symlink() and len(list(masks.glob("*_overlay.png"))) == 3


# --- valid numbers, impossible work (one rule: sensible bounds, and a memory estimate, checked before work) ---------


@pytest.mark.parametrize(
    ("argv", "said"),
    [
        (["simulate", "--preset", "tiny", "--out", "{tmp}/raw", "--seed", "-1"], "from 0 to 2**32 - 1"),
        (["segment", "{seq}", "--out", "{tmp}/o", "--cart-width", "100000"], "from 1 to 8192"),
        (["route-map", "{seq}", "--out", "{tmp}/o", "--resolution", "0.0001"], "metres from 0.001 to 100"),
        (["route-map", "{seq}", "--out", "{tmp}/o", "--extent", "1e7"], "at most 20000"),
    ],
)
def test_a_flag_beyond_what_is_sensible_is_a_usage_error(capsys, argv, said, tmp_path: Path, small_sequence: Path) -> None:
    argv = [a.format(tmp=tmp_path, seq=small_sequence) for a in argv]
    code, _, err = run(capsys, *argv)
    assert code == 2 and said in err and "Traceback" not in err
    assert not (tmp_path / "raw").exists() and not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("setting", "said"),
    [
        ("audio.session_s=0", "audio.session_s"),
        ('sequences=[{"split": "train", "duration_s": 1e9}]', "less than or equal to 3600"),
        ("gps.outlier_probability=2", "a probability or share must be within [0, 1]"),
        ("world.benches=-1", "a count must be 0 or more"),
        ("vo.rate_hz=0", "a duration, rate or speed must be above 0"),
    ],
)
def test_a_simulator_setting_that_is_impossible_work_is_refused_before_work(capsys, setting, said, tmp_path: Path) -> None:
    code, _, err = run(capsys, "simulate", "--preset", "tiny", "--out", str(tmp_path / "raw"), "--set", setting)
    assert code == 2 and said in one_line(err) and not (tmp_path / "raw").exists()
    with pytest.raises(ValueError, match=re.escape(said)):  # the graph's simulated_recordings reads the same rule
        presets.simulation("tiny", dict([parse_override(setting)]))


def test_a_request_far_beyond_the_machine_names_its_memory_estimate(capsys, monkeypatch, tmp_path, small_sequence, route_model):
    """Within the flags' bounds yet beyond this machine (here, a machine of 1 GB): refused naming the estimate, for the
    CLI and for the domain code the graph runs alike."""
    monkeypatch.setattr(limits, "machine_memory", lambda: 10**9)
    out = str(tmp_path / "o")
    code, _, err = run(capsys, "segment", str(small_sequence), "--out", out, "--model", str(route_model), "--cart-width", "8192")
    assert code == 2 and "a 8192 x 8192 Cartesian scan would need about 4.3 GB of memory, this machine has 1.0 GB" in one_line(
        err
    )
    huge = ["--resolution", "0.001", "--extent", "20000"]
    code, _, err = run(capsys, *_map_args(small_sequence, tmp_path / "o", route_model), *huge)
    assert code == 2 and "a 20000000 x 20000000 route map of 0.001 m cells would need about" in one_line(err)
    assert not (tmp_path / "o").exists()
    with pytest.raises(limits.TooLargeError, match="Cartesian scan"):
        pixel_coordinates(8192, 0.2)


# --- inputs that parse but make no sense (one rule: each reader states its expectations, refuses or warns) ---------


def _edit_csv(path: Path, column: str, row: int, value) -> None:
    frame = pd.read_csv(path)
    frame.loc[row, column] = value
    frame.to_csv(path, index=False)


def _vo_gap(sequence: Path) -> None:
    frame = pd.read_csv(sequence / "vo" / "vo.csv")
    frame.loc[10:, ["source_timestamp", "destination_timestamp"]] += 4_000_000  # 4 s without a pose
    frame.to_csv(sequence / "vo" / "vo.csv", index=False)


REFUSED_INPUTS = {
    "a GPS fix 111 km from the origin": (
        lambda seq: _edit_csv(seq / "gps" / "gps.csv", "latitude", 2, 52.7596),
        lambda seq: Sequence(seq).gps(),
        "km from sequence.json's origin",
    ),
    "a GPS sigma of 0": (
        lambda seq: _edit_csv(seq / "gps" / "gps.csv", "latitude_sigma", 1, 0.0),
        lambda seq: Sequence(seq).gps(),
        "(row 3, column latitude_sigma): value 0.0 is not a standard deviation (above 0 m)",
    ),
    "sequence.json without radar.num_bins": (
        lambda seq: (seq / "sequence.json").write_text((seq / "sequence.json").read_text().replace('"num_bins": 64,', "")),
        lambda seq: Sequence(seq).config,
        "radar.num_bins: Field required",
    ),
}


@pytest.mark.parametrize("case", REFUSED_INPUTS)
def test_an_input_that_parses_but_makes_no_sense_is_refused_naming_file_row_and_value(
    capsys, case: str, tmp_path: Path, small_sequence: Path, route_model: Path
) -> None:
    spoil, read, said = REFUSED_INPUTS[case]
    spoil(small_sequence)
    code, _, err = run(capsys, *_map_args(small_sequence, tmp_path / "map", route_model))
    assert code == 1 and said in one_line(err) and not (tmp_path / "map").exists()
    with pytest.raises(BadDataError, match=re.escape(said)):  # what the graph's assets read through: the same words
        read(small_sequence)


def test_a_scan_with_one_azimuth_is_refused_not_segmented(capsys, tmp_path: Path, small_sequence: Path, route_model) -> None:
    stamp = int(sorted((small_sequence / "radar").glob("*.png"))[0].stem)
    one = synthetic_scan(stamp, num_azimuths=40)
    one.encoder_counts[:] = 0  # every azimuth at one bearing: no sweep
    write_scan(small_sequence / "radar" / f"{stamp}.png", one)
    code, out, err = run(capsys, "segment", str(small_sequence), "--out", str(tmp_path / "o"), "--model", str(route_model))
    assert code == 1 and "2 of 3 scans segmented" in out
    assert f"{stamp}.png (row 39, column 8-9 (encoder)): 40 azimuth(s) leave 360 degrees of the turn unswept" in err
    loose = tmp_path / "loose"  # a scan of one azimuth, with no sequence.json to say how many it should have
    write_scan(loose / "1000.png", synthetic_scan(1000, num_azimuths=1))
    code, out, err = run(
        capsys, "segment", str(loose), "--out", str(tmp_path / "p"), "--model", str(route_model), "--range-resolution", "0.5"
    )
    assert code == 1 and "0 of 1 scans segmented" in out and "1 azimuth(s) leave 360 degrees of the turn unswept" in err


def test_a_float_wav_far_outside_full_scale_is_refused_and_a_truncated_one_warned(capsys, tmp_path: Path, terrain_model) -> None:
    loud = tmp_path / "1700000000000000.wav"
    sf.write(loud, np.full((44_100, 2), 37.5, np.float32), 44_100, subtype="FLOAT")
    code, _, err = run(capsys, "classify-audio", str(loud), "--out", str(tmp_path / "p.csv"), "--model", str(terrain_model))
    assert code == 1 and "sample 0 of channel 0 is 37.5, far outside full scale [-1, 1]" in one_line(err)
    cut = tmp_path / "1700000000000001.wav"
    sf.write(cut, 0.1 * np.ones((44_100, 2), np.float32), 44_100, subtype="PCM_16")
    cut.write_bytes(cut.read_bytes()[: 44 + 4 * 30_000])  # the header still says 44100 frames
    code, _, err = run(capsys, "classify-audio", str(cut), "--out", str(tmp_path / "q.csv"), "--model", str(terrain_model))
    assert code == 0 and f"warning: {cut}: its header declares 44100 frames (1.000 s), the file holds 30000" in one_line(err)
    with recorded_warnings() as warned:  # the graph's readers record the same line in their output's metadata
        read_wav(cut)
    assert warned == [one_line(err).split("warning: ", 1)[1]]


def test_a_gap_in_the_odometry_is_warned_on_the_command_line_and_in_the_assets_metadata(
    capsys, tmp_path: Path, raw_area: Path, route_model: Path
) -> None:
    sequence = raw_area / "train" / "seq-train"
    _vo_gap(sequence)
    code, _, err = run(capsys, *_map_args(sequence, tmp_path / "map", route_model))
    line = next(line for line in err.splitlines() if "warning:" in line)
    assert code == 0 and "gap(s) over 1 s in the odometry, the first 4.1 s" in line
    defs = build_definitions(str(raw_area.parent))
    with DagsterInstance.ephemeral() as instance:
        instance.add_dynamic_partitions("sequence", ["seq-test", "seq-train"])
        by_name = {a.key.to_user_string(): a for a in defs.assets}
        chosen = [by_name["recording_catalogue"], by_name["fused_trajectory"]]
        run_ = materialize(chosen, partition_key="seq-train", resources=defs.resources, instance=instance, raise_on_error=False)
        metadata = run_.asset_materializations_for_node("fused_trajectory")[0].metadata
    assert metadata["input_warnings"].value == 1 and line.split("warning: ", 1)[1] in metadata["input_warning_lines"].value


# --- one clear line (one rule: a C library's own output is caught and folded into ours, which names the path) -----


def _corrupt_png(path: Path) -> None:
    data = bytearray(encode_scan(synthetic_scan(int(path.stem))))
    start = data.find(b"IDAT")
    data[start + 6 : start + 12] = b"\xff" * 6  # the compressed stream broken, signature, header and end intact
    path.write_bytes(bytes(data))


def test_libpng_and_libmpg123_lines_are_folded_into_ours(capfd, tmp_path: Path, small_sequence: Path, route_model, terrain_model):
    bad = sorted((small_sequence / "radar").glob("*.png"))[0]
    _corrupt_png(bad)
    code, _, err = run(capfd, "segment", str(small_sequence), "--out", str(tmp_path / "o"), "--model", str(route_model))
    assert code == 1 and all(line.startswith("keepoff segment: ") for line in err.strip().splitlines()), err
    assert f"{bad}: PNG could not be decoded (libpng error:" in err
    mpeg = tmp_path / "1700000000000000.wav"  # bytes that set off libsndfile's MPEG decoder
    mpeg.write_bytes(b"\xff\xfb\x90\x64" + bytes(range(256)) * 40)
    code, _, err = run(capfd, "classify-audio", str(mpeg), "--out", str(tmp_path / "p.csv"), "--model", str(terrain_model))
    line = one_line(err)  # no "Note: Illegal Audio-MPEG-Header" of its own, no "does not exist" for a file that does
    assert code == 1 and line.startswith(f"keepoff classify-audio: {mpeg}: not a readable audio file: its bytes are no audio")
    assert "(the decoder said: Note: Illegal Audio-MPEG-Header" in line and "does not exist" not in line


def test_a_full_disk_names_the_file_it_could_not_write(capsys, monkeypatch, tmp_path: Path, wav: Path, terrain_model) -> None:
    def full(self, path, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")  # as a write() on a full disk: no path

    monkeypatch.setattr(pd.DataFrame, "to_csv", full)
    out = tmp_path / "p.csv"
    code, _, err = run(capsys, "classify-audio", str(wav), "--out", str(out), "--model", str(terrain_model))
    assert code == 1 and one_line(err) == f"keepoff classify-audio: {out}: No space left on device"
    assert not out.exists() and not list(tmp_path.glob(".p.csv.*"))  # nothing half-written left
