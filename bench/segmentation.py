"""Route segmenter inference on this CPU, every runtime side by side in one run: scans a second at batch 1 and 8, peak
memory, and the decisions' agreement with plain PyTorch.

Runtimes: plain PyTorch (eval, inference_mode), channels-last memory format, a frozen TorchScript trace
(torch.jit.freeze + optimize_for_inference, which folds batch norm into the convolutions), ONNX Runtime (the model
exported by torch.onnx; the `bench` extra, which `make bench` installs), OpenVINO, compiled as the product compiles it
(`segmentation/runtime.py`, where a batch of scans pays for it), and OpenVINO quantised to int8 after training by NNCF
(the `bench` extra; calibrated on training scans), which the product does not use. Each runtime and width runs in its
own subprocess, so that its peak resident memory (ru_maxrss, Python and the runtime included) is its own and no
runtime's thread pool slows another's. The model is the data lake's stage-2 model when there is one (the agreement then
is on its test scans at its training width, and their route IoU is shown), else a freshly initialised demo-sized U-Net
on random scans (speed and agreement only).
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from timing import rate

from keepoff_dagster.resources.lake import DataLake

ROOT = Path(__file__).resolve().parents[1]
LAKE = DataLake()  # $KEEPOFF_DATA_LAKE, else ./data_lake (make exports it)
MODEL = LAKE.asset_file("stage2_route_model", extension=".pt")
RUNTIMES = ("pytorch", "channels_last", "torchscript_frozen", "onnxruntime", "openvino", "openvino_int8")
CALIBRATION_SCANS = 300  # int8's calibration: training scans (never the test scans it is compared on), or random ones
THREADS = 2
BATCHES = (1, 8)
AGREEMENT_SCANS = 16  # random scans, when no trained model's test scans are there to agree on


def load_model() -> tuple[torch.nn.Module, dict, bool]:
    from keepoff_dagster.presets import curriculum
    from keepoff_dagster.segmentation.unet import UNet, from_artifact, load_artifact

    if MODEL.is_file():
        model, config = from_artifact(load_artifact(MODEL))
        return model, config, True
    torch.manual_seed(0)
    return UNet(curriculum("demo").unet).eval(), {"train_width": 256}, False


def prepare(model: torch.nn.Module, runtime: str, width: int) -> tuple[Callable[[np.ndarray], np.ndarray], float]:
    """The runtime's forward pass, float32 scans [n, 1, W, W] to route logits, and the seconds it took to make."""
    started = time.perf_counter()
    example = torch.zeros(1, 1, width, width)
    if runtime == "onnxruntime":
        import onnxruntime

        with warnings.catch_warnings(), tempfile.TemporaryDirectory() as folder:
            warnings.simplefilter("ignore")
            batch = torch.export.Dim("batch", min=1, max=64)
            path = Path(folder) / "unet.onnx"
            torch.onnx.export(model, (example,), path, input_names=["scan"], dynamic_shapes={"x": {0: batch}}, verbose=False)
            options = onnxruntime.SessionOptions()
            options.intra_op_num_threads, options.inter_op_num_threads = THREADS, 1
            session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        return (lambda x: session.run(None, {"scan": x})[0]), time.perf_counter() - started
    if runtime == "openvino":  # the product's runtime (segmentation/runtime.py), as it compiles the model
        from keepoff_dagster.segmentation.runtime import compile_unet

        compiled = compile_unet(model, width, width)
        return (lambda x: compiled(torch.from_numpy(x)).numpy()), time.perf_counter() - started
    if runtime == "openvino_int8":  # post-training int8 by NNCF (the bench extra), calibrated on training scans
        import nncf
        import openvino

        from keepoff_dagster.segmentation.runtime import _converted
        from keepoff_dagster.segmentation.unet import weights_digest

        calibration = nncf.Dataset(list(calibration_scans(width)))
        converted = _converted(model, weights_digest(model.state_dict()), width, width)
        quantised = nncf.quantize(converted, calibration, subset_size=CALIBRATION_SCANS)
        settings = {"INFERENCE_NUM_THREADS": THREADS, "PERFORMANCE_HINT": "LATENCY"}
        compiled = openvino.Core().compile_model(quantised, "CPU", settings)
        return (lambda x: compiled(x)[0]), time.perf_counter() - started
    if runtime == "channels_last":
        fast = model.to(memory_format=torch.channels_last)
        return (lambda x: fast(torch.from_numpy(x).contiguous(memory_format=torch.channels_last)).numpy()), 0.0
    if runtime == "torchscript_frozen":
        with torch.inference_mode():
            traced = torch.jit.trace(model, example)
        frozen = torch.jit.optimize_for_inference(torch.jit.freeze(traced.eval()))
        return (lambda x: frozen(torch.from_numpy(x)).numpy()), time.perf_counter() - started
    return (lambda x: model(torch.from_numpy(x)).numpy()), 0.0


def agreement_scans(config: dict, trained: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Normalised scans [n, 1, W, W] at the training width to compare the runtimes' decisions on, and their hand labels."""
    from keepoff_dagster.segmentation.data import load_scans, normalise

    width = int(config["train_width"])
    if trained:
        scans = load_scans(LAKE.shard_folders("test"), width)  # the split the shards record
        return normalise(scans.images)[:, None], scans.hand_labels
    rng = np.random.default_rng(0)
    return normalise(rng.integers(0, 256, (AGREEMENT_SCANS, width, width)).astype(np.uint8))[:, None], None


def calibration_scans(width: int) -> np.ndarray:
    """Normalised scans [n, 1, 1, W, W] to calibrate int8 on: the lake's training scans, else random ones."""
    from keepoff_dagster.segmentation.data import load_scans, normalise

    if MODEL.is_file():
        images = load_scans(LAKE.shard_folders("train"), width).images[:CALIBRATION_SCANS]
    else:
        images = np.random.default_rng(2).integers(0, 256, (CALIBRATION_SCANS // 10, width, width)).astype(np.uint8)
    return normalise(images)[:, None, None]


def run_one(runtime: str, width: int) -> dict:
    """In a subprocess: scans a second at `width` for each batch size, peak memory, and (at the training width) the
    logits of the agreement scans, written beside the bench's results for the parent to compare."""
    torch.set_num_threads(THREADS)
    model, config, trained = load_model()
    with torch.inference_mode():
        forward, prepare_s = prepare(model, runtime, width)
        result: dict = {"runtime": runtime, "width": width, "prepare_s": prepare_s}
        rng = np.random.default_rng(1)
        for batch in BATCHES:
            x = rng.standard_normal((batch, 1, width, width)).astype(np.float32)
            result[f"batch_{batch}"] = rate(lambda x=x: [forward(x) for _ in range(4)], 4 * batch, repeats=5, warmup=1)
        if width == int(config["train_width"]):
            scans, hand = agreement_scans(config, trained)
            logits = np.concatenate([forward(np.ascontiguousarray(scans[k : k + 1])) for k in range(len(scans))])[:, 0]
            np.save(_logits_file(runtime), logits)
            result["agreement_scans"] = len(scans)
            if hand is not None:
                from keepoff_dagster.segmentation.metrics import evaluate

                result["test_route_iou"] = evaluate((logits > 0).astype(np.uint8), hand)["route_iou"]
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return result


def _logits_file(runtime: str) -> Path:
    return ROOT / "bench" / "results" / f"segmentation-logits-{runtime}.npy"


def main() -> None:
    if len(sys.argv) == 3:
        print(json.dumps(run_one(sys.argv[1], int(sys.argv[2]))))
        return
    (ROOT / "bench" / "results").mkdir(parents=True, exist_ok=True)
    results = []
    for width in (256, 512):
        for runtime in RUNTIMES:
            done = subprocess.run([sys.executable, __file__, runtime, str(width)], capture_output=True, text=True)
            if done.returncode != 0:
                print(f"{runtime} at {width}: failed: {done.stderr.strip().splitlines()[-1:]}")
                continue
            results.append(json.loads(done.stdout.strip().splitlines()[-1]))
    base = {(r["width"], b): r[f"batch_{b}"] for r in results if r["runtime"] == "pytorch" for b in BATCHES}
    reference = np.load(_logits_file("pytorch"))
    model_name = f"stage-2 model {MODEL}" if MODEL.is_file() else "untrained demo-size U-Net, random scans"
    print(f"route U-Net inference, {THREADS} threads ({model_name}); agreement: share of pixels decided as PyTorch does")
    print(
        f"{'runtime':<19} {'width':>5} {'b1 /s':>7} {'x pt':>5} {'b8 /s':>7} {'x pt':>5} {'make s':>6} "
        f"{'peak MB':>7} {'agree':>8} {'max |dlogit|':>12} {'IoU':>6}"
    )
    for r in results:
        agree, gap = "", ""
        if "agreement_scans" in r:
            logits = np.load(_logits_file(r["runtime"]))
            r["agreement"] = float(np.mean((logits > 0) == (reference > 0)))
            r["max_logit_difference"] = float(np.max(np.abs(logits - reference)))
            agree, gap = f"{r['agreement']:.5f}", f"{r['max_logit_difference']:.1e}"
        iou = f"{r['test_route_iou']:.4f}" if "test_route_iou" in r else "-"
        print(
            f"{r['runtime']:<19} {r['width']:>5} {r['batch_1']:>7.1f} {r['batch_1'] / base[r['width'], 1]:>5.2f} "
            f"{r['batch_8']:>7.1f} {r['batch_8'] / base[r['width'], 8]:>5.2f} {r['prepare_s']:>6.1f} "
            f"{r['peak_rss_mb']:>7.0f} {agree:>8} {gap:>12} {iou:>6}"
        )
    (ROOT / "bench" / "results" / "segmentation.json").write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
