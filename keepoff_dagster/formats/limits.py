"""What one request may ask of this machine: sizes checked against its memory before any work starts.

A flag or setting can be a valid number and still ask for terabytes (a 100000-pixel Cartesian scan, a map of 1e7 m at
0.1 mm). Each such request estimates its largest allocation first and is refused, naming the estimate, when it is
more than half this machine's memory.
"""

from __future__ import annotations

import os


class TooLargeError(ValueError):
    """A request whose memory estimate is far beyond this machine: refused before anything is allocated or written."""


def machine_memory() -> int:
    """Bytes of physical memory on this machine."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def _gb(count: float) -> str:
    return f"{count / 1e9:.1f} GB"


def check_memory(what: str, needed: float, advice: str) -> None:
    """TooLargeError naming `what`, its estimate and the machine's memory when `needed` bytes exceed half of it."""
    memory = machine_memory()
    if needed > memory / 2:
        raise TooLargeError(f"{what} would need about {_gb(needed)} of memory, this machine has {_gb(memory)}: {advice}")
