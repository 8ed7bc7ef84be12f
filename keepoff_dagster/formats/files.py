"""Atomic file writing: every output goes to a temporary sibling and is renamed into place.

The project's one atomic writer: the sensor writers, the figures, the lake's IO managers and the
training checkpoints all write through it, so a crash leaves the old file (or none), never half a file.
Folders (Parquet shards, a simulated dataset) are written whole beside their target and swapped in.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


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
    protocol = getattr(path, "protocol", "")
    if protocol in ("", "file", "local"):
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
