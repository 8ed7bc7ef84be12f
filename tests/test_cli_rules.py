"""The command line's rules, round three: each class of fault fixed by one rule, and each rule held here.

Each test is a row of the "Bad input and faults" table in docs/command_line.md.
"""

from __future__ import annotations

import argparse
import os
import signal
import string
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from conftest import keepoff, synthetic_scan, write_small_sequence
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from keepoff_dagster import presets
from keepoff_dagster.cli import INTERNAL_ERROR, build_parser
from keepoff_dagster.formats import write_mask, write_scan
from keepoff_dagster.formats.files import FolderBusyError, writer_lock
from keepoff_dagster.sim.dataset import worker_processes


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    done = keepoff(capsys, *argv)
    return done.returncode, done.stdout, done.stderr


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def dead_pid() -> int:
    """The pid of a process that has ended (a killed run's)."""
    done = subprocess.Popen(["true"])
    done.wait()
    return done.pid


# --- 1. a killed run's leftovers are the next run's to clean ------------------------------------


def _leftovers(out: Path) -> list[str]:
    return sorted(p.name for p in out.parent.glob(f".{out.name}.*"))


@pytest.mark.parametrize("command", ["segment", "route-map"])
def test_a_dead_runs_staging_is_removed_on_start_and_a_sigterm_removes_its_own(
    capsys, monkeypatch, tmp_path: Path, small_sequence: Path, route_model: Path, command: str
) -> None:
    out = tmp_path / "out"
    dead, alive = dead_pid(), os.getppid()
    for kind in ("staging", "incoming", "replaced"):
        (tmp_path / f".out.{kind}-{dead}").mkdir()
    (tmp_path / f".out.staging-{alive}").mkdir()  # a live run's: not ours to remove
    code, _, err = run(capsys, command, str(small_sequence), "--out", str(out), "--model", str(route_model))
    assert code == 0 and "Traceback" not in err
    assert _leftovers(out) == [f".out.staging-{alive}"]

    # SIGTERM mid-run: the command unwinds (exit 143), its staging and lock go, the previous output stays whole
    before = sorted(p.name for p in out.iterdir())
    module, name = {  # a step inside the staging, once the lock is held
        "segment": ("keepoff_dagster.segmentation.inference", "segment"),
        "route-map": ("keepoff_dagster.mapping.drive", "save_drive_map"),
    }[command]
    original = getattr(__import__(module, fromlist=[name]), name)

    def terminated(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)  # handled at the next bytecode: SystemExit(143) from here
        return original(*args, **kwargs)

    monkeypatch.setattr(f"{module}.{name}", terminated)
    code, _, _ = run(capsys, command, str(small_sequence), "--out", str(out), "--model", str(route_model))
    assert code == 128 + signal.SIGTERM
    assert _leftovers(out) == [f".out.staging-{alive}"] and sorted(p.name for p in out.iterdir()) == before


# --- 2. an output never silently replaces another output of the same run -------------------------


def test_an_output_never_silently_replaces_another_of_the_same_run(capsys, tmp_path: Path, route_model: Path) -> None:
    scans = tmp_path / "scans"
    for k in range(3):
        write_scan(scans / f"{1000 + k}.png", synthetic_scan(1000 + k, num_bins=64, seed=k))
    (scans / "copy.png").write_bytes((scans / "1000.png").read_bytes())  # one embedded timestamp, two files
    (scans / "1999.png").write_bytes((scans / "1001.png").read_bytes())  # a name that says another time
    write_scan(scans / "scan.png", synthetic_scan(5000, num_bins=64))  # a loose scan not named by its time
    out = tmp_path / "out"
    code, stdout, err = run(
        capsys, "segment", str(scans), "--out", str(out), "--model", str(route_model), "--range-resolution", "0.5"
    )
    assert code == 1 and "4 of 6 scans segmented" in stdout and "Traceback" not in err
    assert sorted(p.name for p in out.glob("*[0-9].png")) == ["1000.png", "1001.png", "1002.png", "5000.png"]
    lines = err.strip().splitlines()
    assert "1 scans are not named by their timestamp" in lines[0] and "scan.png -> 5000.png" in lines[0]
    assert "1999.png: named 1999, but the scan's embedded timestamp is 1001" in lines[1]
    assert "copy.png: holds timestamp 1000, as 1000.png does; its mask would replace that scan's" in lines[2]
    assert "2 of 6 scans could not be read, or were refused" in lines[3]


# --- 3. concurrent writers refuse ----------------------------------------------------------------


def test_a_second_writer_into_one_folder_is_refused_naming_the_first(
    capsys, tmp_path: Path, small_sequence: Path, route_model: Path
) -> None:
    out = tmp_path / "out"
    holder = subprocess.Popen(  # a process about the lock (held by another process, stale when it dies): a subprocess
        [sys.executable, "-c", "import sys\nfrom keepoff_dagster.formats.files import writer_lock\n"
         f"with writer_lock({str(out)!r}, 'simulate'):\n    print('held', flush=True)\n    sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        said = f"{out.resolve()}: keepoff simulate (pid {holder.pid}) is writing it; wait for it to finish, or stop it"
        code, _, err = run(capsys, "simulate", "--preset", "tiny", "--out", str(out), "--workers", "1")
        assert code == 2 and one_line(err) == f"keepoff simulate: {said}" and not out.exists()
        code, _, err = run(capsys, "segment", str(small_sequence), "--out", str(out), "--model", str(route_model))
        assert code == 2 and one_line(err) == f"keepoff segment: {said}" and not out.exists()
    finally:
        holder.kill()  # SIGKILL: no clean-up of its own; the kernel releases the lock with the process
        holder.wait()
    code, _, err = run(capsys, "segment", str(small_sequence), "--out", str(out), "--model", str(route_model))
    assert code == 0 and "Traceback" not in err and not _leftovers(out)  # the stale lock file taken over, then removed


def test_the_writer_lock_refuses_a_second_holder_in_one_process_too(tmp_path: Path) -> None:
    busy = pytest.raises(FolderBusyError, match=rf"keepoff segment \(pid {os.getpid()}\) is writing it")
    with writer_lock(tmp_path / "out", "segment"), busy, writer_lock(tmp_path / "out", "route-map"):
        pass
    with writer_lock(tmp_path / "out", "route-map"):  # released: free again
        pass
    assert not list(tmp_path.iterdir())


# --- 4. inputs that parse but cannot mean anything --------------------------------------------------


def test_inputs_that_parse_but_cannot_mean_anything_are_said(
    capsys, tmp_path: Path, small_sequence: Path, route_model: Path, terrain_model: Path, wav: Path
) -> None:
    masks = tmp_path / "masks"
    write_mask(masks / "1.png", np.array([[1, 0, 0, 255]], np.uint8))
    (tmp_path / "link").symlink_to(masks)
    for pair in ((masks, masks), (masks, tmp_path / "link"), (tmp_path / "link", masks / ".." / "masks")):
        code, stdout, err = run(capsys, "evaluate", *map(str, pair))
        assert code == 2 and "one folder as both prediction and truth" in one_line(err) and not stdout
    truth = tmp_path / "truth"
    write_mask(truth / "1.png", np.full((1, 4), 255, np.uint8))
    code, _, err = run(capsys, "evaluate", str(masks), str(truth))
    assert code == 0 and f"{truth}: no known pixel in its 1 true masks; nothing to score" in one_line(err)

    code, _, err = run(
        capsys, "segment", str(small_sequence), "--out", str(tmp_path / "o"), "--model", str(route_model),
        "--range-resolution", "0.2",
    )  # fmt: skip
    assert code == 2 and "the sequence's sequence.json says 0.5 m a bin" in one_line(err)

    renamed = tmp_path / "left wheel.wav"
    renamed.write_bytes(wav.read_bytes())
    code, _, err = run(capsys, "classify-audio", str(renamed), "--out", str(tmp_path / "a.csv"), "--model", str(terrain_model))
    assert code == 0 and "left wheel.wav is not named by its start time (microseconds): times count from 0" in one_line(err)
    code, _, err = run(
        capsys, "classify-audio", str(wav), "--out", str(tmp_path / "b.csv"), "--model", str(terrain_model), "--clip", "0.25"
    )
    assert code == 0 and "terrain.pt learnt from 0.5 s clips; 0.25 s is untried" in one_line(err)


# --- 5. no traceback, ever ------------------------------------------------------------------------

NAMES = st.text(string.ascii_letters + string.digits + " _-.", min_size=1, max_size=24).filter(lambda n: n not in {".", ".."})


FILE_ARGUMENTS = {  # each command's file arguments: where the bytes go ({name}: a drawn name), and the argv reading it
    "classify-audio WAV": ("audio/{name}.wav", ["classify-audio", "FILE", "--model", "TERRAIN"]),
    "classify-audio --model": ("m/{name}", ["classify-audio", "WAV", "--model", "FILE"]),
    "segment PNG": ("loose/{name}.png", ["segment", "FILE", "--model", "ROUTE", "--range-resolution", "0.5"]),
    "segment --model": ("m/{name}", ["segment", "SEQUENCE", "--model", "FILE"]),
    "route-map --model": ("m/{name}", ["route-map", "SEQUENCE", "--model", "FILE"]),
    "route-map sequence.json": ("seq/{name}/sequence.json", ["route-map", "FOLDER", "--model", "ROUTE"]),
    "evaluate mask": ("pred/1.png", ["evaluate", "FOLDER", "TRUTH"]),
}


@pytest.mark.parametrize("case", list(FILE_ARGUMENTS))
def test_any_bytes_as_a_file_argument_give_one_line_and_exit_1_or_2(
    capsys, tmp_path: Path, route_model: Path, terrain_model: Path, wav: Path, case: str
) -> None:
    where, template = FILE_ARGUMENTS[case]
    truth = tmp_path / "truth"
    write_mask(truth / "1.png", np.array([[1, 0]], np.uint8))
    given_paths = {"TERRAIN": terrain_model, "ROUTE": route_model, "WAV": wav, "TRUTH": truth}
    given_paths["SEQUENCE"] = write_small_sequence(tmp_path / "sequence")
    out = [] if template[0] == "evaluate" else ["--out", str(tmp_path / "out")]

    @settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture], database=None)
    @given(data=st.binary(max_size=600), name=NAMES)
    def check(data: bytes, name: str) -> None:
        path = tmp_path / where.format(name=name)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        paths = {**given_paths, "FILE": path, "FOLDER": path.parent}
        code, _, err = run(capsys, *[str(paths.get(arg, arg)) for arg in template], *out)
        line = one_line(err)
        assert code in (1, 2) and INTERNAL_ERROR not in line and str(path.parent) in line, line

    check()


def test_the_examples_of_a_reader_or_writer_fault_are_one_line(capsys, monkeypatch, tmp_path: Path, terrain_model, wav) -> None:
    for text in ("not a model", "(", "}", "0", "a\nb"):  # the unpickler raises IndexError, KeyError, ... by the text
        (tmp_path / "text.pt").write_text(text)
        code, _, err = run(
            capsys, "classify-audio", str(wav), "--out", str(tmp_path / "a.csv"), "--model", str(tmp_path / "text.pt")
        )
        assert code == 1 and "text.pt: not a torch model file" in one_line(err)
    code, _, err = run(
        capsys, "classify-audio", str(wav), "--out", str(tmp_path / "a.csv"), "--model", str(terrain_model), "--clip", "0.001"
    )
    assert code == 2 and "--clip 0.001: shorter than the 0.015 s the classifier" in one_line(err)

    def full(*args, **kwargs):
        raise sf.LibsndfileError(2, "Error writing: ")  # as libsndfile words a full disk: no path

    monkeypatch.setattr(sf, "write", full)
    out = tmp_path / "raw"
    code, _, err = run(capsys, "simulate", "--preset", "tiny", "--out", str(out), "--workers", "1")
    line = one_line(err)
    assert code == 1 and line.startswith("keepoff simulate: ") and ".wav: could not write the WAV (" in line
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".raw.")]


# --- 6. numeric flags have bounds; no library warning reaches the user raw --------------------------


def _numeric_flags() -> list[tuple[str, argparse.Action]]:
    commands = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return [(name, action) for name, sub in commands.choices.items() for action in sub._actions if action.type is not None]


@pytest.mark.parametrize("flag", _numeric_flags(), ids=lambda f: f"{f[0]} {f[1].option_strings[0]}")
def test_every_numeric_flag_has_bounds_that_say_why(flag: tuple[str, argparse.Action]) -> None:
    _, action = flag
    assert getattr(action.type, "wanted", ""), "a numeric flag takes cli._number's bounds"
    for text in ("1e300", "-1e300", "nan"):
        with pytest.raises(argparse.ArgumentTypeError):
            action.type(text)


def test_a_huge_clamp_is_a_usage_error_and_a_library_warning_is_one_line(
    capsys, monkeypatch, tmp_path: Path, small_sequence: Path, route_model: Path
) -> None:
    code, _, err = run(capsys, "route-map", str(small_sequence), "--out", str(tmp_path / "m"), "--clamp", "1e300")
    assert code == 2 and "at most 50 (log-odds 50: p = 1 - 2e-22)" in err and "Traceback" not in err
    import keepoff_dagster.mapping.drive as drive

    original = drive.map_drive

    def noisy(*args, **kwargs):
        np.exp(np.float32(1e3))  # NumPy's "overflow encountered in exp", as a library would warn
        warnings.warn("a library's notice\n  spread over lines", UserWarning, stacklevel=1)
        return original(*args, **kwargs)

    monkeypatch.setattr(drive, "map_drive", noisy)
    with np.errstate(over="warn"):
        code, _, err = run(capsys, "route-map", str(small_sequence), "--out", str(tmp_path / "m"), "--model", str(route_model))
    assert code == 0 and err.strip().splitlines() == [
        "keepoff route-map: warning: RuntimeWarning: overflow encountered in exp",
        "keepoff route-map: warning: UserWarning: a library's notice spread over lines",
    ]


# --- 7. resources a flag asks for, bounded by the machine ----------------------------------------


def test_workers_are_capped_by_the_cores_and_the_jobs_and_the_cap_is_said(capsys, monkeypatch, tmp_path: Path) -> None:
    tiny = presets.simulation("tiny", {})
    jobs = 3 * tiny.audio.sessions_per_terrain + len(tiny.sequences)
    monkeypatch.setattr("keepoff_dagster.sim.dataset.machine_cores", lambda: 2)
    assert worker_processes(tiny, 16) == (min(2, jobs), f"16 asked: at most the 2 cores and the {jobs} jobs")
    assert worker_processes(tiny, 1) == (1, None)
    started = []

    def simulate(config, out, seed, workers, force):  # what the command asks for, nothing simulated
        started.append(workers)
        return []

    monkeypatch.setattr("keepoff_dagster.sim.dataset.simulate", simulate)
    code, _, err = run(capsys, "simulate", "--preset", "tiny", "--out", str(tmp_path / "raw"), "--workers", "16")
    assert code == 0 and started == [min(2, jobs)]
    assert (
        one_line(err) == f"keepoff simulate: {min(2, jobs)} worker processes (16 asked: at most the 2 cores and the {jobs} jobs)"
    )
