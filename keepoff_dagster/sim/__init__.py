"""The simulated park: the paper's setting written in the real sensor formats (docs/simulated_park.md).

`sim.config` holds the settings (light: the graph's presets load it); `sim.dataset` is the simulation itself, with
scipy.signal and the rest, loaded by the steps that simulate, not by every process that loads the graph."""
