"""The benchmarks' one timing rule: items a second, the median over repeated timed passes after warm-up passes."""

from __future__ import annotations

import statistics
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
