"""The simulated park: the paper's setting written in the real sensor formats (docs/simulated_park.md)."""

from keepoff_dagster.sim.config import SimulationConfig, configure, parse_override
from keepoff_dagster.sim.dataset import SimulationOutputError, simulate, simulation_info, worker_processes

__all__ = [
    "SimulationConfig",
    "SimulationOutputError",
    "configure",
    "parse_override",
    "simulate",
    "simulation_info",
    "worker_processes",
]
