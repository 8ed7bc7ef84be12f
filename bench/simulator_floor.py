"""What of the simulator's time the same bytes fix: its random draws, the float64 sines, the PNG encoding and the IIR
filters, timed inside one serial simulation of the preset on one thread (each call wrapped; the rest is all else).

The draws must stay in their order and the sines, encodings and filters give their bits only as the libraries compute
them, so no rewrite that keeps the dataset byte-identical takes them below this (issue 42).
Writes bench/results/simulator_floor.json.

Usage: python bench/simulator_floor.py [--preset demo] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

import keepoff_dagster.formats.png as png
import keepoff_dagster.sim.audio as sim_audio
import keepoff_dagster.sim.dataset as dataset
from keepoff_dagster import presets

RESULTS = Path(__file__).resolve().parent.parent / "bench" / "results"
spent: dict[str, float] = defaultdict(float)


def timed(name: str, function: Callable) -> Callable:
    """`function`, its calls' seconds added to spent[name]."""

    def call(*args, **kwargs):
        start = time.perf_counter()
        try:
            return function(*args, **kwargs)
        finally:
            spent[name] += time.perf_counter() - start

    return call


class TimedGenerator:
    """A numpy Generator whose every draw is timed (under "draws"); what it spawns is timed too."""

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng

    def spawn(self, n: int) -> list[TimedGenerator]:
        return [TimedGenerator(child) for child in self._rng.spawn(n)]

    def __getattr__(self, name: str) -> Callable:
        return timed("draws", getattr(self._rng, name))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="demo")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    cv2.setNumThreads(1)  # as a simulator worker runs: the figures are one core's seconds
    default_rng = np.random.default_rng
    dataset.np.random.default_rng = lambda *a, **k: TimedGenerator(default_rng(*a, **k))  # every draw starts there
    np.sin = timed("float64 sines (libm)", np.sin)
    sim_audio.sosfilt = timed("IIR filters (sosfilt)", sim_audio.sosfilt)
    png.cv2 = type("TimedCv2", (), {"__getattr__": lambda _, name: getattr(cv2, name)})()
    png.cv2.imencode = timed("PNG encoding", cv2.imencode)

    config = presets.simulation(args.preset)
    out = Path(tempfile.mkdtemp(prefix="keepoff-floor-")) / "raw"
    start = time.perf_counter()
    dataset.simulate(config, out, seed=args.seed, workers=1)  # in this process: every job's calls are timed here
    total = time.perf_counter() - start
    shutil.rmtree(out.parent)

    fixed = sum(spent.values())
    report = {"preset": args.preset, "seed": args.seed, "total_s": round(total, 1), "fixed_s": round(fixed, 1)}
    report["parts_s"] = {name: round(seconds, 2) for name, seconds in sorted(spent.items(), key=lambda kv: -kv[1])}
    for name, seconds in report["parts_s"].items():
        print(f"{name}: {seconds:.1f} s")
    print(f"fixed by the bytes: {fixed:.1f} of {total:.1f} s ({fixed / total:.0%}); the rest {total - fixed:.1f} s")
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "simulator_floor.json").write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
