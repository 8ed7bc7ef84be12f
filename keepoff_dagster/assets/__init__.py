"""Dagster assets, one module a stage; thin wrappers around the domain library."""

from keepoff_dagster.assets.audio import AUDIO_ASSETS, AUDIO_CHECKS
from keepoff_dagster.assets.evaluation import EVALUATION_ASSETS
from keepoff_dagster.assets.mapping import MAPPING_ASSETS
from keepoff_dagster.assets.radar import RADAR_ASSETS
from keepoff_dagster.assets.raw import SimulationSettings, recording_catalogue, simulated_recordings
from keepoff_dagster.assets.training import TRAINING_ASSETS
from keepoff_dagster.assets.trajectory import TRAJECTORY_ASSETS

ALL_ASSETS = [
    simulated_recordings,
    recording_catalogue,
    *AUDIO_ASSETS,
    *TRAJECTORY_ASSETS,
    *RADAR_ASSETS,
    *TRAINING_ASSETS,
    *EVALUATION_ASSETS,
    *MAPPING_ASSETS,
]
ALL_CHECKS = [*AUDIO_CHECKS]

__all__ = ["ALL_ASSETS", "ALL_CHECKS", "SimulationSettings", "recording_catalogue", "simulated_recordings"]
