"""Pools of worker processes that die with the process that started them, for jobs whose results do not depend on
how many run at once (the simulator's files, the audio comparison's one-thread trainings)."""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from multiprocessing import get_context
from typing import Any

Job = tuple[Callable[..., Any], tuple]


def machine_cores() -> int:
    """The cores this process may run on (its affinity, as a container or `taskset` limits it)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def run_jobs(
    jobs: Sequence[Job],
    workers: int,
    preload: list[str],
    setup: Callable[[], None] | None = None,
    first: Sequence[int] | None = None,
) -> list[Any]:
    """Each job's result (`fn(*args)`) in the jobs' order: in process with one worker, else in a pool of `workers`.

    The workers are forked from a forkserver that imported `preload` (all a job runs) once, not from this process,
    which may hold threads (a Dagster step's); each runs `setup` first (a worker's own settings: in process, this
    process's are the caller's) and exits when that forkserver is gone, which ends with this process, even one killed
    with SIGKILL. `first`: the order to start the jobs in (the longest first).
    """
    if workers <= 1:
        return [fn(*args) for fn, args in jobs]
    context = get_context("forkserver")
    context.set_forkserver_preload(preload)  # read when this process first starts its forkserver
    with _socket_folder_that_fits():
        pool = context.Pool(workers, initializer=_start_worker, initargs=(setup,))
    try:
        pending = {k: pool.apply_async(jobs[k][0], jobs[k][1]) for k in (first if first is not None else range(len(jobs)))}
        results = [pending[k].get() for k in range(len(jobs))]
    except BaseException:
        pool.terminate()  # an error or a signal: no worker outlives the run
        pool.join()
        raise
    pool.close()  # done: the idle workers leave by themselves (terminating them can deadlock on the task queue's lock)
    pool.join()
    return results


SOCKET_PATH_BYTES = 107  # the longest path of a Unix socket (sun_path, less its terminating NUL)
SOCKET_NAME_BYTES = 32  # what multiprocessing adds to the temporary folder: /pymp-XXXXXXXX/listener-XXXXXXXX


@contextlib.contextmanager
def _socket_folder_that_fits() -> Iterator[None]:
    """The temporary folder set to /tmp while a pool starts where TMPDIR is too deep for the forkserver's socket (a
    test's or a CI runner's folder): multiprocessing puts the socket there and cannot start it past 107 bytes."""
    if len(tempfile.gettempdir()) + SOCKET_NAME_BYTES <= SOCKET_PATH_BYTES or not os.path.isdir("/tmp"):
        yield
        return
    before = tempfile.tempdir
    tempfile.tempdir = "/tmp"
    try:
        yield
    finally:
        tempfile.tempdir = before


def _start_worker(setup: Callable[[], None] | None) -> None:
    """Pool initializer: `setup`, then a watch that exits when the forkserver that forked this worker is gone."""
    if setup:
        setup()
    forkserver = os.getppid()

    def watch() -> None:
        while os.getppid() == forkserver:
            time.sleep(0.2)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="die-with-parent").start()
