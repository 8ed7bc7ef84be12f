"""Atomic file writing: every output goes to a temporary sibling and is renamed into place.

The project's one atomic writer: the sensor writers, the figures, the lake's IO managers and the
training checkpoints all write through it, so a crash leaves the old file (or none), never half a file.
Folders (Parquet shards, a simulated dataset) are written whole beside their target and swapped in.
"""

from __future__ import annotations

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
    if staging.parent != target.parent:  # first beside the target, so that the swap is a rename
        beside = target.with_name(f".{target.name}.incoming-{os.getpid()}")
        shutil.rmtree(beside, ignore_errors=True)
        shutil.move(staging, beside)
        staging = beside
    if not target.exists():
        staging.rename(target)
        return target
    old = target.with_name(f".{target.name}.replaced-{os.getpid()}")
    shutil.rmtree(old, ignore_errors=True)
    target.rename(old)
    staging.rename(target)
    shutil.rmtree(old)
    return target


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
    for a file, BadDataError) before anything is written. A symlink is followed: the folder it points to is the output
    and the link stays. On success the staging folder, with its manifest, replaces `target` whole, so a reader (or an
    interrupted rerun) finds the old set or the new, never a mix; on failure it is removed and `target` is untouched.
    """
    final = Path(target).resolve()
    _owned_files(final, owner)
    staging = final.with_name(f".{final.name}.staging-{os.getpid()}")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    try:
        yield staging
        files = sorted(p.name for p in staging.iterdir())
        (staging / OUTPUT_MANIFEST).write_text(json.dumps({"written_by": owner, "files": files}, indent=1) + "\n")
        replace_folder(staging, final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
