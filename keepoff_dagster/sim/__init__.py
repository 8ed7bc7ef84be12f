"""The simulated park: world, vehicle, sensors and presets, writing the real sensor formats."""

from keepoff_dagster.sim.config import PRESET_NAMES, SimulationConfig, parse_override, preset
from keepoff_dagster.sim.dataset import simulate

__all__ = ["PRESET_NAMES", "SimulationConfig", "parse_override", "preset", "simulate"]
