"""Dagster assets, one module a stage; thin wrappers around the domain library."""

from keepoff_dagster.assets.raw import SimulationSettings, recording_catalogue, simulated_recordings

ALL_ASSETS = [simulated_recordings, recording_catalogue]

__all__ = ["ALL_ASSETS", "SimulationSettings", "recording_catalogue", "simulated_recordings"]
