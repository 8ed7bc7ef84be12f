"""The worker pools (`keepoff_dagster.workers`): they start wherever the temporary folder lies."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

POOL_OF_TWO = """
import operator
from keepoff_dagster.workers import run_jobs
print(run_jobs([(operator.neg, (k,)) for k in range(4)], 2, preload=["operator"]))
"""


def test_a_pool_starts_under_a_temporary_folder_too_deep_for_a_unix_socket(tmp_path: Path) -> None:
    """A test's or CI runner's TMPDIR can pass the 107 bytes a Unix socket's path may hold, where multiprocessing puts
    the forkserver's socket: the pool still starts (the socket under /tmp), in a fresh process whose forkserver is new."""
    deep = tmp_path / ("d" * 40) / ("e" * 40)
    deep.mkdir(parents=True)
    assert len(str(deep)) + 32 > 107
    env = {**os.environ, "TMPDIR": str(deep), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", POOL_OF_TWO], env=env, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "[0, -1, -2, -3]"
