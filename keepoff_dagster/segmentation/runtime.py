"""The route U-Net on the CPU through OpenVINO, where a batch of scans pays for compiling it.

PyTorch trains the model and stays the runtime elsewhere: on another device, for work too small to pay for the compile
(`COMPILE_PAYS_PIXELS`), and where OpenVINO is not installed. bench/segmentation.py times both side by side (issue
42): OpenVINO ran the demo's stage-2 model 2.1 to 2.9 times as fast as plain PyTorch on this 2-core machine, deciding
every pixel of its test scans alike; ONNX Runtime, measured beside it, was slower, took more memory and took three
times as long to make. The model converted from PyTorch (OpenVINO's IR) is cached on disk by a digest of its weights,
so a later process reads it instead of tracing the module: the trace costs about 1.5 s and 130 MiB of peak memory
(OpenVINO's PyTorch frontend), which `keepoff segment` over a short drive would otherwise pay every run. A compiled
model lives as long as its caller holds it.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import os
import warnings
from pathlib import Path

import numpy as np
import torch

from keepoff_dagster.segmentation.unet import UNet, weights_digest

# Compiling takes about 3 s on this machine and saves about 0.25 us a scan pixel against PyTorch (bench/segmentation.py,
# 256 and 512 pixels): it pays from about 12 million pixels (x views, x rotations), some 180 scans of 256 x 256.
COMPILE_PAYS_PIXELS = 12_000_000
CACHE_ENV = "KEEPOFF_CACHE_DIR"  # where converted models are kept; by default $XDG_CACHE_HOME/keepoff or ~/.cache/keepoff
DIGEST_KEY = "keepoff_weights_digest"  # the converted model's record of the weights it was made from


class CompiledUNet:
    """A route U-Net compiled by OpenVINO for this CPU, called as the module is: [n, 1, H, W] float32 to logits.

    `eval`, `to` and `cpu` are there so that code written for the module runs it unchanged (it lives on the CPU)."""

    def __init__(self, compiled: object) -> None:
        self._compiled = compiled

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(np.asarray(self._compiled(x.contiguous().numpy())[0]))

    def eval(self) -> CompiledUNet:
        return self

    def to(self, device: torch.device | str) -> CompiledUNet:
        if torch.device(device).type != "cpu":
            raise ValueError(f"a model compiled for the CPU cannot run on {device}")
        return self

    def cpu(self) -> CompiledUNet:
        return self


@functools.cache  # looked up once a process: every prediction asks
def openvino_installed() -> bool:
    return importlib.util.find_spec("openvino") is not None


def cache_folder() -> Path:
    """Where converted models are kept: $KEEPOFF_CACHE_DIR, else the user's cache folder (XDG's rule)."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]) / "openvino"
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "keepoff" / "openvino"


def _cached(path: Path, digest: str) -> object | None:
    """OpenVINO's model at `path` if it is there and records `digest`, else None (with a warning if it is there)."""
    import openvino

    if not path.is_file():
        return None
    try:
        cached = openvino.Core().read_model(path)
        if cached.get_rt_info(DIGEST_KEY).astype(str) == digest:
            return cached
    except RuntimeError:  # unreadable, or made by a build that wrote no digest: made again
        pass
    warnings.warn(f"{path}: not a converted model of these weights; converting again", stacklevel=4)
    return None


def _converted(model: UNet, digest: str, height: int, width: int) -> object:
    """OpenVINO's model of `model` for inputs [any n, 1, height, width]: read from the cache where one made from these
    weights is there, else traced from the module and cached (where the folder cannot be written, not cached)."""
    import openvino

    path = cache_folder() / f"{digest}-{height}x{width}.xml"
    found = _cached(path, digest)
    if found is not None:
        return found
    model.eval().cpu()
    with torch.no_grad(), warnings.catch_warnings():  # OpenVINO traces with torch.jit, which torch calls deprecated
        warnings.filterwarnings("ignore", message=r"`torch\.jit\.trace", category=DeprecationWarning)
        converted = openvino.convert_model(model, example_input=torch.zeros(1, 1, height, width), input=[(-1, 1, height, width)])
    converted.set_rt_info(digest, DIGEST_KEY)
    partial = path.with_name(f"{path.stem}.{os.getpid()}.partial.xml")
    try:  # the weights (.bin) put in place before the graph (.xml) that names them: a reader finds both or neither
        path.parent.mkdir(parents=True, exist_ok=True)
        openvino.save_model(converted, partial, compress_to_fp16=False)
        os.replace(partial.with_suffix(".bin"), path.with_suffix(".bin"))
        os.replace(partial, path)
    except (OSError, RuntimeError):  # RuntimeError: OpenVINO's own, for a folder it cannot write
        for left in (partial, partial.with_suffix(".bin")):
            with contextlib.suppress(OSError):
                left.unlink(missing_ok=True)
    return converted


def compile_unet(model: UNet, height: int, width: int) -> CompiledUNet:
    """`model` (in eval mode) compiled by OpenVINO for inputs [any n, 1, height, width] on torch's thread count, float32
    throughout (the decisions as PyTorch's: bench/segmentation.py and tests/test_segmentation.py measure them).

    Not kept by this module: a compiled model holds the intermediate tensors of its last inputs (about 115 MB at 8 x 4
    views of 256 x 256), freed with it when its caller is done, as PyTorch frees a forward pass's activations (eight
    kept made four models' predictions in one process peak at 891 MiB against PyTorch's 481). Compiling again from the
    disk cache takes 0.2 s."""
    import openvino

    threads = torch.get_num_threads()
    converted = _converted(model, weights_digest(model.state_dict()), height, width)
    settings = {"INFERENCE_NUM_THREADS": threads, "INFERENCE_PRECISION_HINT": "f32", "PERFORMANCE_HINT": "LATENCY"}
    return CompiledUNet(openvino.Core().compile_model(converted, "CPU", settings))


def for_scans(
    model: UNet | CompiledUNet, device: torch.device | str, height: int, width: int, pixels: int
) -> UNet | CompiledUNet:
    """What to run `model` with over `pixels` input pixels of [height, width] inputs on `device`: the compiled model on
    the CPU where the work pays for compiling it and OpenVINO is installed, else the module itself (or a model already
    compiled: a caller that knew the whole work compiled it)."""
    if isinstance(model, CompiledUNet) or torch.device(device).type != "cpu":
        return model
    if pixels < COMPILE_PAYS_PIXELS or not openvino_installed():
        return model
    return compile_unet(model, height, width)
