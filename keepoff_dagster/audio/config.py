"""The terrain classifier's settings, apart from torch so that the Dagster configs can take their defaults from them."""

from __future__ import annotations

from dataclasses import dataclass, field

from keepoff_dagster.audio.augment import AugmentConfig
from keepoff_dagster.formats.sequence import TERRAINS


@dataclass(frozen=True)
class CnnConfig:
    width: int = 8
    blocks: int = 3
    dropout: float = 0.3
    classes: int = len(TERRAINS)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings; early stopping watches the validation loss."""

    epochs: int = 20
    patience: int = 5
    min_improvement: float = 0.02  # a validation loss 2 % below the best so far counts as better
    batch_size: int = 64
    learning_rate: float = 2e-3
    weight_decay: float = 1e-4
    cnn: CnnConfig = field(default_factory=CnnConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)  # used where the clip set keeps its waveforms
