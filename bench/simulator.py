"""The simulator against an earlier commit's, side by side: wall time, peak memory, and whether the bytes are the same.

Each run simulates the preset (seed 0 by default) in a fresh Python of its own, the baseline's code from a git
worktree of `--baseline`, alternating baseline and current `--repeat` times so that a machine's drift falls on both.
Every file of the two datasets is compared byte by byte. Writes bench/results/simulator.json.

Usage: python bench/simulator.py [--preset demo] [--baseline 4b5f92c] [--workers 2] [--repeat 1]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from timing import measured

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results"
BASELINE = "4b5f92c"  # the last commit before the simulator's speed-ups (issue 42)
RUN = """
import sys
import keepoff_dagster.sim.dataset as dataset
from keepoff_dagster import presets
assert dataset.__file__.startswith(sys.argv[1]), dataset.__file__
dataset.simulate(presets.simulation(sys.argv[2]), sys.argv[3], seed=int(sys.argv[4]), workers=int(sys.argv[5]))
"""


def simulate(tree: Path, preset: str, out: Path, seed: int, workers: int) -> tuple[float, float]:
    """(wall seconds, peak resident MiB of the run and its workers) of one simulation with the code in `tree`."""
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-c", RUN, str(tree), preset, str(out), str(seed), str(workers)]
    return measured(command, f"the simulation with {tree}", env=env, cwd=tree)


def digests(folder: Path) -> dict[str, str]:
    """SHA-256 of every file under `folder`, by its path inside it."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="demo")
    parser.add_argument("--baseline", default=BASELINE, help="the commit whose simulator is the baseline")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=1)
    args = parser.parse_args()

    scratch = Path(tempfile.mkdtemp(prefix="keepoff-simbench-"))
    baseline = scratch / "baseline"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(baseline), args.baseline], check=True)
    try:
        runs: dict[str, list[tuple[float, float]]] = {"baseline": [], "current": []}
        for _ in range(args.repeat):
            for name, tree in (("baseline", baseline), ("current", ROOT)):
                out = scratch / f"{name}-data"
                shutil.rmtree(out, ignore_errors=True)
                runs[name].append(simulate(tree, args.preset, out, args.seed, args.workers))
                print(f"{name}: {runs[name][-1][0]:.1f} s, peak {runs[name][-1][1]:.0f} MiB", flush=True)
        old, new = digests(scratch / "baseline-data"), digests(scratch / "current-data")
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(baseline)], check=False)
        shutil.rmtree(scratch, ignore_errors=True)

    differing = sorted(path for path in old.keys() | new.keys() if old.get(path) != new.get(path))
    best = {name: min(wall for wall, _ in timings) for name, timings in runs.items()}
    report = {
        "preset": args.preset,
        "seed": args.seed,
        "workers": args.workers,
        "baseline": args.baseline,
        "wall_s": {name: [round(wall, 1) for wall, _ in timings] for name, timings in runs.items()},
        "peak_rss_mib": {name: round(max(rss for _, rss in timings)) for name, timings in runs.items()},
        "speedup": round(best["baseline"] / best["current"], 2),
        "files": len(old),
        "differing_files": differing,
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "simulator.json").write_text(json.dumps(report, indent=2) + "\n")
    print(
        f"{args.preset} preset, {args.workers} workers: baseline {best['baseline']:.1f} s, current {best['current']:.1f} s, "
        f"x{report['speedup']:.2f}; {len(old)} files, {len(differing)} differing {differing[:5]}"
    )


if __name__ == "__main__":
    main()
