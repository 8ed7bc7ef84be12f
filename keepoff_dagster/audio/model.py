"""The terrain CNN: convolution and max-pooling blocks, then a classifier head.

Adaptive pooling makes it take any clip length and any number of bands (STFT, mel, gammatone).
Saved as a state_dict plus its config, and loaded with weights_only=True.
"""

from __future__ import annotations

import io
from dataclasses import fields
from pathlib import Path
from typing import Any

import torch
from torch import nn

from keepoff_dagster.audio.config import CnnConfig
from keepoff_dagster.audio.features import FeatureConfig
from keepoff_dagster.formats.artifacts import check_field, check_known, check_weights, load_model_file


class TerrainCNN(nn.Module):
    """[batch, 1, bands, frames] log-normalised features -> [batch, classes] logits."""

    def __init__(self, config: CnnConfig | None = None) -> None:
        super().__init__()
        config = config or CnnConfig()
        layers: list[nn.Module] = []
        channels = 1
        for block in range(config.blocks):
            out = config.width * 2**block
            layers += [
                nn.Conv2d(channels, out, 3, padding=1, bias=False),
                nn.BatchNorm2d(out),
                nn.ReLU(inplace=True),
                nn.MaxPool2d(2),
            ]
            channels = out
        self.features = nn.Sequential(*layers)
        self.pool = nn.AdaptiveMaxPool2d((4, 1))  # keep coarse frequency, pool all of time
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Dropout(config.dropout),
            nn.Linear(channels * 4, 64),
            nn.ReLU(inplace=True),
            nn.Dropout(config.dropout),
            nn.Linear(64, config.classes),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.pool(self.features(x)))


def shortest_clip_s(config: dict[str, Any]) -> float:
    """The shortest clip (seconds) a classifier of `config` can take: each of its max-pooling blocks halves the frames,
    so it needs 2**blocks frames of its features' framing."""
    frames = 2 ** int(config["cnn"].get("blocks", CnnConfig().blocks))
    features = FeatureConfig(**config["features"])
    return (features.nwin + (frames - 1) * features.nhop) / features.sample_rate


def to_artifact(model: TerrainCNN, config: dict[str, Any]) -> dict[str, Any]:
    """The stored form: {"state_dict", "config"} with plain types only (loadable with weights_only=True)."""
    return {"state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}, "config": config}


def from_artifact(artifact: dict[str, Any]) -> tuple[TerrainCNN, dict[str, Any]]:
    config = artifact["config"]
    model = TerrainCNN(CnnConfig(**config["cnn"]))
    model.load_state_dict(artifact["state_dict"])
    return model.eval(), config


def save_artifact(path: str | Path, artifact: dict[str, Any]) -> None:
    from keepoff_dagster.formats.files import write_bytes_atomic

    buffer = io.BytesIO()
    torch.save(artifact, buffer)
    write_bytes_atomic(path, buffer.getvalue())


def validate_artifact(artifact: dict[str, Any], path: str | Path) -> dict[str, Any]:
    """The terrain classifier, refused with one line naming the file and the field unless its config describes the
    features it reads (rate, windows, bands) and a CNN its state_dict fits with finite weights."""
    from keepoff_dagster.audio.features import FEATURES, FeatureConfig

    config = artifact["config"]
    number = (int, float)
    check_field(path, "feature", config.get("feature"), str, lambda v: v in FEATURES, f"one of {FEATURES}")
    check_field(path, "clip_s", config.get("clip_s"), number, lambda v: 0 < v <= 60, "seconds, above 0 and at most 60")
    features, cnn = config.get("features"), config.get("cnn")
    for name, section in (("features", features), ("cnn", cnn)):
        check_field(path, name, section, dict, lambda _: True, f"the classifier's {name} settings")
    check_known(path, "features", features, {f.name for f in fields(FeatureConfig)})
    check_known(path, "cnn", cnn, {f.name for f in fields(CnnConfig)})
    rate = features.get("sample_rate")
    check_field(path, "features.sample_rate", rate, int, lambda v: 8_000 <= v <= 768_000, "samples a second, 8000 to 768000")
    for name in ("window_s", "hop_s"):
        check_field(path, f"features.{name}", features.get(name), number, lambda v: 0 < v <= 1, "seconds, above 0 and at most 1")
    check_field(path, "features.channels", features.get("channels"), int, lambda v: 1 <= v <= 512, "bands, 1 to 512")
    check_field(path, "features.f_min", features.get("f_min"), number, lambda v: 0 <= v < rate / 2, "Hz, below half the rate")
    check_field(path, "cnn.width", cnn.get("width"), int, lambda v: 1 <= v <= 512, "channels, 1 to 512")
    check_field(path, "cnn.blocks", cnn.get("blocks"), int, lambda v: 1 <= v <= 8, "convolution blocks, 1 to 8")
    check_field(path, "cnn.dropout", cnn.get("dropout"), number, lambda v: 0 <= v < 1, "a share, at least 0 and below 1")
    check_field(path, "cnn.classes", cnn.get("classes"), int, lambda v: 2 <= v <= 64, "terrains, 2 to 64")
    check_weights(path, artifact["state_dict"], TerrainCNN(CnnConfig(**cnn)).state_dict())
    return artifact


def load_artifact(path: str | Path) -> dict[str, Any]:
    """A saved terrain classifier, read with weights_only=True and validated (`validate_artifact`); BadDataError naming
    the file and what is wrong if it is none or unusable."""
    return validate_artifact(load_model_file(path, "cnn", "terrain classifier"), path)
