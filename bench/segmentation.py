"""Route segmenter inference on this CPU: scans a second at batch 1, peak memory, and IoU, per runtime, in one run.

Runtimes: plain PyTorch (eval, inference_mode), channels-last memory format, and a frozen
TorchScript trace (torch.jit.freeze + optimize_for_inference, which folds batch norm into the
convolutions). Each runtime runs in its own subprocess so that its peak resident memory
(ru_maxrss, which includes Python and torch themselves) is its own. The model is the data
lake's stage-2 model when there is one (then the IoU on its test scans is measured too),
else a freshly initialised demo-sized U-Net (speed only).
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
from timing import rate

from keepoff_dagster.resources.lake import DataLake

ROOT = Path(__file__).resolve().parents[1]
LAKE = DataLake()  # $KEEPOFF_DATA_LAKE, else ./data_lake (make exports it)
MODEL = LAKE.asset_file("stage2_route_model", extension=".pt")
RUNTIMES = ("pytorch", "channels_last", "torchscript_frozen")
THREADS = 2


def load_model() -> tuple[torch.nn.Module, dict, bool]:
    from keepoff_dagster.presets import curriculum
    from keepoff_dagster.segmentation.unet import UNet, from_artifact, load_artifact

    if MODEL.is_file():
        model, config = from_artifact(load_artifact(MODEL))
        return model, config, True
    torch.manual_seed(0)
    return UNet(curriculum("demo").unet).eval(), {"train_width": 256}, False


def prepare(model: torch.nn.Module, runtime: str, width: int) -> torch.nn.Module:
    example = torch.zeros(1, 1, width, width)
    if runtime == "channels_last":
        return model.to(memory_format=torch.channels_last)
    if runtime == "torchscript_frozen":
        with torch.inference_mode():
            traced = torch.jit.trace(model, example)
        return torch.jit.optimize_for_inference(torch.jit.freeze(traced.eval()))
    return model


def run_one(runtime: str, width: int) -> dict:
    """In a subprocess: speed at `width`, and the test IoU at the model's training width."""
    torch.set_num_threads(THREADS)
    model, config, trained = load_model()
    fast = prepare(model, runtime, width)
    x = torch.randn(1, 1, width, width)
    if runtime == "channels_last":
        x = x.contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        scans_per_s = rate(lambda: [fast(x) for _ in range(10)], 10, repeats=7, warmup=1)
    result = {
        "runtime": runtime,
        "width": width,
        "scans_per_s": scans_per_s,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    if trained and width == int(config["train_width"]):
        result["test_route_iou"] = test_iou(prepare(model, runtime, width), int(config["train_width"]), runtime)
    return result


def test_iou(model: torch.nn.Module, width: int, runtime: str) -> float:
    from keepoff_dagster.segmentation.data import load_scans, normalise
    from keepoff_dagster.segmentation.metrics import evaluate

    folders = LAKE.shard_folders("test")  # the split the shards record
    scans = load_scans(folders, width)
    predictions = []
    with torch.inference_mode():
        for image in normalise(scans.images):
            x = torch.from_numpy(image)[None, None]
            if runtime == "channels_last":
                x = x.contiguous(memory_format=torch.channels_last)
            predictions.append((model(x)[0, 0] > 0).numpy().astype(np.uint8))
    return evaluate(np.stack(predictions), scans.hand_labels)["route_iou"]


def main() -> None:
    if len(sys.argv) == 3:
        print(json.dumps(run_one(sys.argv[1], int(sys.argv[2]))))
        return
    results = []
    for width in (256, 512):
        for runtime in RUNTIMES:
            done = subprocess.run([sys.executable, __file__, runtime, str(width)], capture_output=True, text=True, check=True)
            results.append(json.loads(done.stdout.strip().splitlines()[-1]))
    baseline = {r["width"]: r["scans_per_s"] for r in results if r["runtime"] == "pytorch"}
    trained = MODEL.is_file()
    model_name = f"stage-2 model {MODEL}" if trained else "untrained demo-size U-Net"
    print(f"route U-Net inference, batch 1, {THREADS} threads ({model_name})")
    print(f"{'runtime':<20} {'width':>5} {'scans/s':>8} {'x pytorch':>9} {'peak RSS MB':>11} {'test IoU':>8}")
    for r in results:
        iou = f"{r['test_route_iou']:.4f}" if "test_route_iou" in r else "-"
        print(
            f"{r['runtime']:<20} {r['width']:>5} {r['scans_per_s']:>8.1f} {r['scans_per_s'] / baseline[r['width']]:>9.2f} "
            f"{r['peak_rss_mb']:>11.0f} {iou:>8}"
        )
    out = ROOT / "bench" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "segmentation.json").write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
