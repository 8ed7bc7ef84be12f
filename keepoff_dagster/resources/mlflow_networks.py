"""keepoff networks as MLflow pyfunc models: rebuilt from their state_dict + config artifact with `weights_only=True`.

Input: a float32 batch [n, 1, H, W] (normalised radar scans, or gammatonegram clips); output: probabilities
(route [n, H, W], or one column a terrain in `TERRAINS` order).
"""

from __future__ import annotations

import numpy as np
import torch
from mlflow.pyfunc import PythonModel


def network_of(artifact: dict, path: str = "network.pt") -> tuple[str, torch.nn.Module]:
    """("route" or "terrain", the network) of a state_dict + config artifact, validated as any model file is."""
    from keepoff_dagster.audio import model as terrain
    from keepoff_dagster.segmentation import unet

    kind = "route" if "unet" in artifact["config"] else "terrain"
    module = unet if kind == "route" else terrain
    return kind, module.from_artifact(module.validate_artifact(artifact, path))[0]


@torch.no_grad()
def probabilities(kind: str, network: torch.nn.Module, batch: np.ndarray) -> np.ndarray:
    """The network's probabilities of a batch; a route batch large enough to pay for it runs through OpenVINO."""
    if kind == "route":
        from keepoff_dagster.segmentation.runtime import for_scans

        network = for_scans(network, "cpu", *batch.shape[-2:], pixels=batch.size)
    logits = network.eval()(torch.from_numpy(np.ascontiguousarray(batch, dtype=np.float32)))
    return (torch.sigmoid(logits)[:, 0] if kind == "route" else torch.softmax(logits, dim=1)).numpy()


class StateDictModel(PythonModel):
    """The pyfunc model: its `model` artifact is the network file."""

    def load_context(self, context) -> None:
        path = context.artifacts["model"]
        self.kind, self.network = network_of(torch.load(path, map_location="cpu", weights_only=True), path)

    def predict(self, context, model_input: np.ndarray, params=None) -> np.ndarray:
        return probabilities(self.kind, self.network, model_input)
