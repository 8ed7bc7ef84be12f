"""Peak memory of one process that runs several route U-Nets over scans, as the evaluation does: PyTorch against the
OpenVINO runtime (`segmentation/runtime.py`), each in a process of its own (ru_maxrss from wait4); OpenVINO twice, first
with an empty cache folder (each model traced by its PyTorch frontend), then with the models it cached.

Four freshly initialised demo-sized U-Nets (the memory of a forward pass does not depend on the weights), one after
another, each over 40 scans of 256 x 256 in 4 views at the product's batch of 8 (`training.predict`), 2 threads. Writes
bench/results/predict_memory.json.

Usage: python bench/predict_memory.py [--models 4] [--scans 40]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from timing import measured

ROOT = Path(__file__).resolve().parent.parent
RUN = """
import sys
import numpy as np
import torch
from keepoff_dagster import presets
from keepoff_dagster.segmentation import runtime
from keepoff_dagster.segmentation.training import predict
from keepoff_dagster.segmentation.unet import UNet

runtime.COMPILE_PAYS_PIXELS = 0 if sys.argv[1] == "openvino" else 10**18
images = np.random.default_rng(0).standard_normal((int(sys.argv[3]), 256, 256)).astype(np.float32)
for k in range(int(sys.argv[2])):
    torch.manual_seed(k)
    predict(UNet(presets.curriculum("demo").unet).eval(), images, views=4)
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", type=int, default=4)
    parser.add_argument("--scans", type=int, default=40)
    args = parser.parse_args()
    result = {"models": args.models, "scans": args.scans, "views": 4, "width": 256, "threads": 2, "peak_rss_mib": {}}
    with tempfile.TemporaryDirectory(prefix="keepoff-bench-memory-") as cache:
        env = {**os.environ, "OMP_NUM_THREADS": "2", "KEEPOFF_CACHE_DIR": cache}
        for run, runtime in (("pytorch", "pytorch"), ("openvino, converting", "openvino"), ("openvino, cached", "openvino")):
            command = [sys.executable, "-c", RUN, runtime, str(args.models), str(args.scans)]
            _, peak = measured(command, f"the {run} predictions", env=env)
            result["peak_rss_mib"][run] = round(peak)
            print(f"{run:>20}: {args.models} models over {args.scans} scans x 4 views, peak resident memory {peak:.0f} MiB")
    (ROOT / "bench" / "results").mkdir(exist_ok=True)
    (ROOT / "bench" / "results" / "predict_memory.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
