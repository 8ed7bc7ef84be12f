"""The benchmarks' timing rules: items a second, the median over repeated timed passes after warm-up passes; and a
command's wall time and peak memory, in a process of its own."""

from __future__ import annotations

import os
import statistics
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path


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
    """(wall seconds, peak resident MiB) of `command` run to its end in a process of its own; a failure names `what`
    and its exit status.

    The peak is the larger of ru_maxrss from wait4 (the largest process of those waited for) and the largest sum,
    sampled five times a second, of the proportional set sizes of the command's whole process tree: a pool's workers
    forked by a forkserver are waited for by the forkserver, not by the command, so wait4 alone misses them."""
    started = time.perf_counter()
    child = subprocess.Popen(command, **popen)
    tree_peak = [0.0]
    done = threading.Event()

    def sample() -> None:
        while not done.wait(0.2):
            tree_peak[0] = max(tree_peak[0], sum(_proportional_mib(pid) for pid in _tree(child.pid)))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    _, status, usage = os.wait4(child.pid, 0)
    done.set()
    sampler.join()
    wall = time.perf_counter() - started
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{what} failed (exit {os.waitstatus_to_exitcode(status)})")
    return wall, max(usage.ru_maxrss / 1024, tree_peak[0])


def _tree(root: int) -> list[int]:
    """`root` and every process descended from it (Linux /proc; a process that ends meanwhile is skipped)."""
    parents: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found, todo = [], [root]
    while todo:
        pid = todo.pop()
        found.append(pid)
        todo += parents.get(pid, [])
    return found


def _proportional_mib(pid: int) -> float:
    """A process's proportional set size (its private pages and its share of those it shares), MiB; 0 once it ended."""
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0
