"""The benchmarks' timing rules: items a second, the median over repeated timed passes after warm-up passes; and a
command's wall time and peak memory, in a process of its own."""

from __future__ import annotations

import os
import statistics
import subprocess
import time
from collections.abc import Callable


def rate(work: Callable[[], object], items: int, repeats: int = 7, warmup: int = 1) -> float:
    """Median of `items` / seconds over `repeats` timed calls of `work`, after `warmup` untimed ones (caches, JIT)."""
    for _ in range(warmup):
        work()
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        work()
        seconds.append(time.perf_counter() - start)
    return items / statistics.median(seconds)


def measured(command: list[str], what: str, **popen: object) -> tuple[float, float]:
    """(wall seconds, peak resident MiB) of `command` run to its end in a process of its own (ru_maxrss from wait4:
    the largest of it and the children it waited for); a failure names `what` and its exit status."""
    started = time.perf_counter()
    child = subprocess.Popen(command, **popen)
    _, status, usage = os.wait4(child.pid, 0)
    wall = time.perf_counter() - started
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{what} failed (exit {os.waitstatus_to_exitcode(status)})")
    return wall, usage.ru_maxrss / 1024
