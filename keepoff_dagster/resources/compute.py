"""Compute settings shared by the numerical assets: the preset, device, threads and the seed."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Literal

import numpy as np
from dagster import ConfigurableResource
from pydantic import Field

from keepoff_dagster import presets

if TYPE_CHECKING:
    import torch

    from keepoff_dagster.presets import Preset


# Asset metadata naming the resource settings an asset's result depends on, e.g. ["compute.training_preset"]; without
# it, every result setting of every non-storage resource it uses counts (staleness.deployment_configuration).
SETTINGS_READ = "settings_read"
# A setting's mark (its field's json_schema_extra) that it changes how fast a result is computed, not what the result
# is: the staleness rule leaves it out of what an asset's version is computed from (`how_not_what`).
HOW_NOT_WHAT = {"how_not_what": True}


def how_not_what(field: object) -> bool:
    """Whether a pydantic field is marked `HOW_NOT_WHAT`."""
    extra = getattr(field, "json_schema_extra", None)
    return isinstance(extra, dict) and bool(extra.get("how_not_what"))


def default_threads() -> int:
    """OMP_NUM_THREADS where it is set (as torch reads it: runs side by side take one core each), else every core."""
    value = os.environ.get("OMP_NUM_THREADS", "")
    return int(value) if value.isdigit() and int(value) > 0 else os.cpu_count() or 1


class Compute(ConfigurableResource):
    """Where and how to compute. torch is imported and configured only when an asset asks."""

    device: Literal["cpu", "cuda"] = Field("cpu", json_schema_extra=HOW_NOT_WHAT)
    threads: int = Field(default_factory=default_threads, gt=0, json_schema_extra=HOW_NOT_WHAT)
    seed: int = 0
    training_preset: str = Field(
        "demo",
        description="the preset (keepoff_dagster.presets): tiny | demo | paper (GPU). It sets the route curriculum, and the "
        "simulated park and Cartesian geometry unless simulated_recordings or labelled_radar_shards name their own",
    )
    training_processes: int = Field(  # what, not only how: N ranks take global batches of N times the stage's
        1, gt=0, description="above 1: stage 1 and the baseline train under torchrun with this many ranks (Dagster Pipes)"
    )

    def torch_device(self) -> torch.device:
        """Set torch's threads and seed, and return the configured device (an error if CUDA is asked for but absent)."""
        import torch

        if self.device == "cuda" and not torch.cuda.is_available():
            raise RuntimeError("compute.device is 'cuda' but torch sees no CUDA device")
        torch.set_num_threads(self.threads)
        torch.manual_seed(self.seed)
        return torch.device(self.device)

    def preset(self) -> Preset:
        """The named preset: its simulation, Cartesian geometry and curriculum."""
        return presets.get(self.training_preset)

    def rng(self, *salt: int) -> np.random.Generator:
        """A NumPy generator seeded by the compute seed and `salt` (e.g. a partition's index)."""
        return np.random.default_rng([self.seed, *salt])
