"""What C libraries print on their own (libpng's "libpng error: ...", libmpg123's "Note: ..."), caught so that the
one line a user reads is ours, naming the file, with theirs folded into it."""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def native_output() -> Iterator[list[str]]:
    """The lines C code writes to the process's stderr during the block (file-descriptor level, where Python's
    redirections do not reach), captured instead of shown; filled in when the block ends."""
    sys.stderr.flush()
    saved = os.dup(2)
    lines: list[str] = []
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            lines += [line.strip() for line in sink.read().decode("utf-8", "replace").splitlines() if line.strip()]


def folded(lines: list[str], limit: int = 3) -> str:
    """Captured library lines as one clause: `libpng error: IDAT: CRC error; ...` (the first `limit`)."""
    return "; ".join(lines[:limit]) + ("; ..." if len(lines) > limit else "")
