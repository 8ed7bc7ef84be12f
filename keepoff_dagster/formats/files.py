"""Atomic file writing: every output goes to a temporary sibling and is renamed into place.

The project's one atomic writer: the sensor writers, the figures, the lake's IO managers and the
training checkpoints all write through it, so a crash leaves the old file (or none), never half a file.
Folders (Parquet shards, a simulated dataset) are written whole beside their target and swapped in.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from keepoff_dagster.formats.errors import BadDataError

LOCAL_PROTOCOLS = ("", "file", "local")


def is_remote(path: object) -> bool:
    """Whether `path` lies on an fsspec store other than the local disk (s3://, memory://): a UPath or a URL string."""
    protocol = getattr(path, "protocol", None)
    if protocol is None:
        protocol = str(path).split("://", 1)[0] if "://" in str(path) else ""
    return protocol not in LOCAL_PROTOCOLS


def source(path: str | os.PathLike[str] | Any) -> Path | Any:
    """What a reader opens: a UPath for a file on an fsspec store (a UPath, or a URL such as the catalogue records for a
    lake on s3://), read through fsspec a file at a time; a local Path otherwise. Both have open, read_bytes, glob."""
    if not is_remote(path):
        return Path(getattr(path, "path", path))
    from upath import UPath

    return path if isinstance(path, UPath) else UPath(str(path))


READ_BLOCK = 1 << 20  # a remote file is fetched in blocks of this many bytes as it is read (a header: one block)


def open_source(path: str | os.PathLike[str] | Any) -> Any:
    """A binary file object for reading `path` (see `source`): remote files stream, a block at a time."""
    file = source(path)
    return file.open("rb") if isinstance(file, Path) else file.open("rb", block_size=READ_BLOCK)


@contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` only if the block succeeds.

    A crash or an exception leaves the old file (or none) in place, never half a file.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp" + target.suffix, dir=target.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes files private; outputs get the usual permissions
        os.replace(tmp, target)
    except OSError as error:  # a full disk says "No space left on device" with no path: the error names the output
        if error.filename is None:
            raise OSError(error.errno, error.strerror or str(error), str(target)) from error
        raise
    finally:
        if tmp.exists():
            tmp.unlink()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_bytes_atomic(path: str | os.PathLike[str] | Any, data: bytes) -> None:
    """Write `data` to `path` through a temporary file and a rename.

    `path` may be a `UPath` of a remote store (memory://, s3://): there the temporary sibling is
    written whole and then moved, which the store makes as atomic as it can.
    """
    if not is_remote(path):
        with atomic_path(getattr(path, "path", path)) as tmp:
            tmp.write_bytes(data)
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    tmp.rename(path)


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write `text` (UTF-8) to `path` through a temporary file and a rename."""
    write_bytes_atomic(path, text.encode("utf-8"))


def replace_folder(staging: str | os.PathLike[str], target: str | os.PathLike[str]) -> Path:
    """Move the finished folder `staging` onto `target`; a previous `target` is moved aside first and removed after,
    so a reader finds the old folder or the new one, never a mix (a rename where they share a filesystem)."""
    staging, target = Path(staging), Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_dead_runs_leftovers(target)  # a swap killed half-way left its `.incoming-`/`.replaced-` folders
    if staging.parent != target.parent:  # first beside the target, so that the swap is a rename
        beside = _beside(target, "incoming")
        shutil.rmtree(beside, ignore_errors=True)
        shutil.move(staging, beside)
        staging = beside
    if not target.exists():
        staging.rename(target)
        return target
    old = _beside(target, "replaced")
    shutil.rmtree(old, ignore_errors=True)
    target.rename(old)
    staging.rename(target)
    shutil.rmtree(old)
    return target


RUN_LEFTOVERS = ("staging", "incoming", "replaced")  # what a run writes beside a folder: `.<name>.<kind>-<pid>`


def _beside(target: Path, kind: str, pid: int | None = None) -> Path:
    """This run's (or `pid`'s) `kind` folder beside `target`; a killed run leaves it there for the next to remove."""
    return target.with_name(f".{target.name}.{kind}-{os.getpid() if pid is None else pid}")


def process_alive(pid: int) -> bool:
    """Whether a process `pid` exists (one of another user's counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_dead_runs_leftovers(target: Path) -> list[Path]:
    """Remove what runs into `target` that are gone (SIGKILL, a power cut) left beside it; the removed paths."""
    removed = []
    for kind in RUN_LEFTOVERS:
        for folder in target.parent.glob(f".{target.name}.{kind}-*"):
            pid = folder.name.rsplit("-", 1)[-1]
            if pid.isdigit() and int(pid) != os.getpid() and not process_alive(int(pid)):
                shutil.rmtree(folder, ignore_errors=True)
                removed.append(folder)
    return removed


class FolderBusyError(ValueError):
    """Another live process holds the writer lock of an output folder: refused, nothing written."""


@contextmanager
def writer_lock(target: str | os.PathLike[str], command: str) -> Iterator[None]:
    """Hold the advisory writer lock of the folder `target` (`.<name>.lock` beside it), else FolderBusyError naming
    the holder. The lock is the kernel's (flock): it is released when its process ends, however it ends, so a killed
    writer's lock file is stale, and taken over, by itself. The file is removed on release."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    path = target.with_name(f".{target.name}.lock")
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 4096).decode("utf-8", "replace").strip() or "another process"
            os.close(fd)
            raise FolderBusyError(f"{target}: {holder} is writing it; wait for it to finish, or stop it") from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:  # the holder before us removed the file as we opened it: take the new one
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"keepoff {command} (pid {os.getpid()})".encode())
        yield
    finally:
        path.unlink(missing_ok=True)  # while still held: a writer waiting on this file sees it gone and opens afresh
        os.close(fd)


@contextmanager
def writing_folder(target: str | os.PathLike[str], command: str) -> Iterator[Path]:
    """The one way a command writes a folder: the writer lock of `target` held throughout, dead runs' leftovers beside
    it removed, and a staging folder of this run yielded (empty), removed on any exit, a SIGTERM's included (the CLI
    turns SIGTERM into SystemExit). The caller checks `target` (under the lock) and swaps the staging folder in."""
    final = Path(target)
    with writer_lock(final, command):
        remove_dead_runs_leftovers(final)
        staging = _beside(final, "staging")
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        try:
            yield staging
        finally:
            shutil.rmtree(staging, ignore_errors=True)


OUTPUT_MANIFEST = ".keepoff-output.json"  # in a folder a command wrote: the command and the files it wrote


class ForeignFolderError(ValueError):
    """An output folder that holds files the command did not write: refused before anything is written."""


def _owned_files(target: Path, owner: str) -> None:
    """Refuse `target` unless it is absent, empty, or holds only what a previous run of `owner` wrote (its manifest)."""
    if target.exists() and not target.is_dir():
        raise BadDataError(target, "a file, not a folder: give --out a new or empty folder")
    entries = sorted(p.name for p in target.iterdir()) if target.is_dir() else []
    if not entries:
        return
    try:
        manifest = json.loads((target / OUTPUT_MANIFEST).read_text())
        written = set(manifest["files"]) if manifest.get("written_by") == owner else set()
    except (OSError, ValueError, KeyError, TypeError):
        written = set()
    foreign = [name for name in entries if name != OUTPUT_MANIFEST and name not in written]
    if foreign:
        raise ForeignFolderError(
            f"{target}: holds files that keepoff {owner} did not write (such as {foreign[0]}); "
            f"choose a new or empty folder, or one an earlier keepoff {owner} wrote"
        )


@contextmanager
def owned_folder(target: str | os.PathLike[str], owner: str) -> Iterator[Path]:
    """Yield a staging folder for the output folder `target` of the command `owner`.

    `target` must be new, empty, or hold only a previous run of `owner` (its manifest), else ForeignFolderError (or,
    for a file, BadDataError) before anything is written, under `writing_folder`'s lock. A symlink is followed: the
    folder it points to is the output and the link stays. On success the staging folder, with its manifest, replaces
    `target` whole, so a reader (or an interrupted rerun) finds the old set or the new, never a mix; on failure it is
    removed and `target` is untouched.
    """
    final = Path(target).resolve()
    with writing_folder(final, owner) as staging:
        _owned_files(final, owner)
        yield staging
        files = sorted(p.name for p in staging.iterdir())
        (staging / OUTPUT_MANIFEST).write_text(json.dumps({"written_by": owner, "files": files}, indent=1) + "\n")
        replace_folder(staging, final)
