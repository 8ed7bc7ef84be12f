"""Dagster assets, one module a stage; thin wrappers around the domain library."""

from keepoff_dagster.assets.raw import recording_catalogue

ALL_ASSETS = [recording_catalogue]

__all__ = ["ALL_ASSETS", "recording_catalogue"]
