"""The simulated park: the paper's setting written in the real sensor formats (simulation.md)."""

from keepoff_dagster.sim.config import PRESET_NAMES, SimulationConfig, parse_override, preset
from keepoff_dagster.sim.dataset import SimulationOutputError, simulate, simulation_info

__all__ = ["PRESET_NAMES", "SimulationConfig", "SimulationOutputError", "parse_override", "preset", "simulate", "simulation_info"]
