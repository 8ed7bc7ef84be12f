"""Route U-Net training steps a second on this CPU, in the weights' layout the product trains in (channels-last) and in
torch's default, on 1 and 2 threads, in one run.

Each row trains the demo preset's U-Net through the product's `train_stage` for a stretch of a stage (stage 1: 64-pixel
crops, batch 32, elastic deformation; stage 2: whole 256-pixel scans, batch 4) on random scans and labels, in a
subprocess of its own (its own thread pool), after a warm-up stretch; the default-layout rows run the same code with
`memory_format` answering torch's default. The layout changes the order of the sums, not the step: the last column is
the largest difference of the weights after one step from the default layout's (float rounding; over hundreds of steps
AdamW's normalised updates carry such differences into other weights, so the demo's figures are compared, not its bits).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("stage1", "stage2")
LAYOUTS = ("default", "channels_last")
THREADS = (1, 2)
STEPS, WARMUP = 40, 5
SCANS = 16


def run_one(stage: str, layout: str, threads: int) -> dict:
    """In a subprocess: steps a second of `stage` in `layout` on `threads`, and the weights after one step."""
    from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE
    from keepoff_dagster.presets import curriculum
    from keepoff_dagster.segmentation import training
    from keepoff_dagster.segmentation.training import new_model, train_stage

    torch.set_num_threads(threads)
    if layout == "default":  # the code as it was before the layout: torch's default everywhere
        training.memory_format = lambda device: torch.contiguous_format
    config = curriculum("demo")
    rng = np.random.default_rng(0)
    width = config.train_width
    images = rng.standard_normal((SCANS, width, width)).astype(np.float32)
    labels = rng.choice(np.array([ROUTE, NOT_ROUTE, 255], np.uint8), (SCANS, width, width), p=[0.01, 0.01, 0.98])
    stage_config = getattr(config, stage)
    seconds, weights = {}, []
    for steps in (1, WARMUP, WARMUP + STEPS):  # the last two's difference: the steps alone, not the set-up
        model = new_model(config.unet, 0)
        short = dataclasses.replace(stage_config, iterations=steps, log_every=steps, ema_share=0.0)
        started = time.perf_counter()
        train_stage(model, images, labels, short, seed=0)
        seconds[steps] = time.perf_counter() - started
        if steps == 1:
            weights = torch.cat([v.flatten().float() for v in model.state_dict().values()]).tolist()
    return {"steps_per_s": STEPS / (seconds[WARMUP + STEPS] - seconds[WARMUP]), "weights": weights}


def main() -> None:
    if len(sys.argv) == 4:
        print(json.dumps(run_one(sys.argv[1], sys.argv[2], int(sys.argv[3]))))
        return
    rows = []
    for stage in STAGES:
        for threads in THREADS:
            found = {}
            for layout in LAYOUTS:
                done = subprocess.run(
                    [sys.executable, __file__, stage, layout, str(threads)], capture_output=True, text=True, check=True
                )
                found[layout] = json.loads(done.stdout.strip().splitlines()[-1])
            base = found["default"]
            for layout in LAYOUTS:
                difference = float(np.max(np.abs(np.subtract(found[layout]["weights"], base["weights"]))))
                rate = found[layout]["steps_per_s"]
                rows.append(
                    {
                        "stage": stage,
                        "threads": threads,
                        "layout": layout,
                        "steps_per_s": round(rate, 2),
                        "x_default": round(rate / base["steps_per_s"], 2),
                        "one_step_weight_difference": difference,
                    }
                )
    print(f"route U-Net training (demo preset, {STEPS} steps after {WARMUP}; random scans): steps a second")
    print(f"{'stage':8} {'threads':>7} {'layout':14} {'steps/s':>8} {'x default':>9} {'1-step |dw|':>11}")
    for row in rows:
        print(
            f"{row['stage']:8} {row['threads']:>7} {row['layout']:14} {row['steps_per_s']:>8.2f} {row['x_default']:>9.2f}"
            f" {row['one_step_weight_difference']:>11.1e}"
        )
    (ROOT / "bench" / "results" / "training.json").write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
