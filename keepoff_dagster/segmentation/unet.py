"""The route segmenter: a U-Net (Ronneberger et al. 2015) with batch norm, one log-power channel in, one route logit out.

Stored as a state_dict plus its config (and the Cartesian geometry it was trained at), loaded
with `weights_only=True`, so a model file never runs code.
"""

from __future__ import annotations

import hashlib
import itertools
from dataclasses import asdict, fields
from pathlib import Path

import torch
from torch import nn

from keepoff_dagster.formats.artifacts import check_field, check_known, check_weights, load_model_file
from keepoff_dagster.formats.sequence import RANGE_MODES
from keepoff_dagster.segmentation.config import VIEWS, UNetConfig


def _block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class UNet(nn.Module):
    """Down path of conv blocks and max-pools, up path of transposed convs with skip connections, a 1x1 head."""

    def __init__(self, config: UNetConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or UNetConfig()
        channels = [config.width * 2**i for i in range(config.depth + 1)]
        self.down = nn.ModuleList([_block(1, channels[0])] + [_block(a, b) for a, b in itertools.pairwise(channels)])
        self.pool = nn.MaxPool2d(2)
        self.up = nn.ModuleList([nn.ConvTranspose2d(b, a, 2, stride=2) for a, b in itertools.pairwise(channels)])
        self.merge = nn.ModuleList([_block(2 * a, a) for a in channels[:-1]])
        self.head = nn.Conv2d(channels[0], 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for k, block in enumerate(self.down):
            x = block(x if k == 0 else self.pool(x))
            skips.append(x)
        x = skips.pop()
        for k in reversed(range(self.config.depth)):
            x = self.merge[k](torch.cat([self.up[k](x), skips.pop()], dim=1))
        return self.head(x)


def to_artifact(model: UNet, geometry: dict) -> dict:
    """The stored form: state_dict, U-Net config and the training geometry (width, resolution per range mode, ...)."""
    return {
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "config": {"unet": asdict(model.config), **geometry},
    }


def weights_digest(state_dict: dict[str, torch.Tensor]) -> str:
    """SHA-256 of a state_dict's names, dtypes, shapes and values, in name order: a model's identity, whatever file holds it."""
    digest = hashlib.sha256()
    for name in sorted(state_dict):
        tensor = state_dict[name].detach().cpu().contiguous()
        digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)}".encode())
        digest.update(tensor.numpy().tobytes())
    return digest.hexdigest()


def from_artifact(artifact: dict) -> tuple[UNet, dict]:
    model = UNet(UNetConfig(**artifact["config"]["unet"]))
    model.load_state_dict(artifact["state_dict"])
    return model.eval(), artifact["config"]


def validate_artifact(artifact: dict, path: str | Path) -> dict:
    """The route model, refused with one line naming the file and the field unless its config describes a U-Net and a
    training width it can take, and its state_dict fits that U-Net with finite weights."""

    config = artifact["config"]
    unet = config.get("unet")
    check_field(path, "unet", unet, dict, lambda _: True, "the U-Net's depth and width")
    check_known(path, "unet", unet, {f.name for f in fields(UNetConfig)})
    check_field(path, "unet.depth", unet.get("depth"), int, lambda v: 1 <= v <= 8, "a whole number of 2x poolings, 1 to 8")
    check_field(path, "unet.width", unet.get("width"), int, lambda v: 1 <= v <= 512, "channels of the first level, 1 to 512")
    multiple = 2 ** unet["depth"]
    check_field(
        path,
        "train_width",
        config.get("train_width"),
        int,
        lambda v: 0 < v <= 16384 and v % multiple == 0,
        f"pixels, a positive multiple of {multiple} (2 ** unet.depth) up to 16384",
    )
    if "views" in config:
        check_field(path, "views", config["views"], int, lambda v: v in VIEWS, f"one of {VIEWS}")
    if "route_cuts" in config:  # the stored decision (segmentation.decision): a probability a range mode
        cuts = config["route_cuts"]
        check_field(path, "route_cuts", cuts, dict, lambda _: True, f"a cut a range mode of {RANGE_MODES}")
        check_known(path, "route_cuts", cuts, set(RANGE_MODES))
        for mode, cut in cuts.items():
            check_field(path, f"route_cuts.{mode}", cut, float, lambda v: 0 < v < 1, "a probability between 0 and 1")
    check_weights(path, artifact["state_dict"], UNet(UNetConfig(**unet)).state_dict())
    return artifact


def load_artifact(path: str | Path) -> dict:
    """A saved route model, read with weights_only=True (no pickled code runs) and validated (`validate_artifact`);
    BadDataError naming the file and what is wrong if it is none or unusable."""
    return validate_artifact(load_model_file(path, "unet", "route segmentation model"), path)
