"""The terrain CNN: convolution and max-pooling blocks, then a classifier head.

Adaptive pooling makes it take any clip length and any number of bands (STFT, mel, gammatone).
Saved as a state_dict plus its config, and loaded with weights_only=True.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import torch
from torch import nn

from keepoff_dagster.audio.config import CnnConfig
from keepoff_dagster.formats.artifacts import load_model_file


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


def load_artifact(path: str | Path) -> dict[str, Any]:
    """A saved terrain classifier, read with weights_only=True; BadDataError if it is none."""
    return load_model_file(path, "cnn", "terrain classifier")
