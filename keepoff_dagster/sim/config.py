"""Simulator configuration: every number is a field a user can override; the presets (keepoff_dagster.presets)
say which differ from these defaults.

The values were calibrated against the difficulty bounds of docs/simulated_park.md with
`make bench` (bench/difficulty.py); docs/simulated_park.md lists them.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

Range = tuple[float, float]


# One rule for what a number may be, by what its name says it measures: durations, rates and speeds above 0 (zero or
# less is no time, no signal, no motion), probabilities and shares within [0, 1], counts (whole numbers) 0 or more.
POSITIVE_UNITS = ("_s", "_hz", "_mps", "_mps2", "sample_rate")
SHARES = ("_probability", "_share")


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @model_validator(mode="after")
    def _physical(self) -> _Model:
        for name, value in self:
            numbers = [v for v in (value if isinstance(value, tuple) else (value,)) if type(v) in (int, float)]
            if not numbers:
                continue
            if name.endswith(POSITIVE_UNITS) and min(numbers) <= 0:
                raise ValueError(f"{name} is {value}: a duration, rate or speed must be above 0")
            if name.endswith(SHARES) and not all(0 <= v <= 1 for v in numbers):
                raise ValueError(f"{name} is {value}: a probability or share must be within [0, 1]")
            if all(type(v) is int for v in numbers) and min(numbers) < 0:
                raise ValueError(f"{name} is {value}: a count must be 0 or more")
        return self


class WorldConfig(_Model):
    """The park tile: grass crossed by spline gravel paths, an asphalt edge on some tiles, obstacles."""

    size_m: float = Field(400.0, gt=0)
    resolution_m: float = Field(0.1, gt=0)
    main_paths: int = 3
    side_paths: int = 5
    path_width_m: Range = (2.0, 6.0)
    asphalt_probability: float = 0.75
    asphalt_width_m: Range = (7.0, 12.0)
    tree_clusters: int = 28
    trees_per_cluster: tuple[int, int] = (4, 14)
    tree_cluster_spread_m: float = 7.0
    avenues: int = 2
    tree_radius_m: Range = (0.15, 0.6)
    hedges: int = 6
    hedge_length_m: Range = (10.0, 40.0)
    hedge_depth_m: float = 1.2
    hedge_step_m: float = Field(8.0, gt=0, description="a hedge's control points are this far apart")
    hedge_turn_sigma: float = Field(0.15, description="radians a hedge's heading wanders between control points")
    hedge_extent_share: float = Field(0.9, gt=0, le=1, description="hedges start within this share of the half-tile")
    avenue_length_m: float = Field(120.0, gt=0, description="the stretch of a main path an avenue of trees lines")
    avenue_tree_spacing_m: float = 8.0
    avenue_offset_m: float = Field(2.5, description="an avenue's trunks stand this far beyond the path's edge")
    avenue_tree_radius_m: Range = (0.3, 0.6)
    benches: int = 12
    bench_length_m: float = 1.6
    bench_depth_m: float = 0.6
    bench_offset_m: float = Field(1.0, description="a bench stands this far beyond its path's edge")
    lamp_spacing_m: float = 28.0
    lamp_offset_m: float = Field(0.7, description="a lamp post stands this far beyond the path's edge")
    lamp_radius_m: float = 0.08
    pedestrians: int = 14
    pedestrian_speed_mps: float = 1.2


class VehicleConfig(_Model):
    """Husky-like platform and its route: long stretches on paths, grass crossings, back again."""

    length_m: float = 0.99
    width_m: float = 0.67
    speed_mps: Range = (0.3, 1.5)
    path_stretch_m: Range = (30.0, 90.0)
    grass_crossing_m: Range = (12.0, 35.0)
    max_yaw_rate_dps: float = 30.0
    microphone_x_m: float = 0.26
    microphone_y_m: float = 0.28
    wheel_width_m: float = 0.25


class RadarSimConfig(_Model):
    """Navtech CTS350-X-like FMCW radar: geometry, backscatter, speckle, noise, quantisation."""

    num_azimuths: int = Field(400, gt=0)
    rotation_hz: float = 4.0
    beam_width_deg: float = 1.8
    azimuth_sidelobe_db: float = -30.0
    range_sidelobe_db: float = -25.0
    short_range_bins: int = Field(3600, gt=0)
    long_range_bins: int = Field(3600, gt=0)
    short_range_resolution_m: float = 0.0438
    long_range_resolution_m: float = 0.1752
    height_m: float = 0.8
    grass_db: float = 0.0
    gravel_db: float = -4.0
    asphalt_db: float = -16.0
    texture_shape: float = Field(4.0, ge=2.0, le=8.0)
    texture_correlation_m: float = 1.0
    vegetation_std_db: float = 1.5
    vegetation_scale_m: float = 20.0
    grazing_exponent: float = 0.5
    range_exponent: float = Field(0.1, description="after the radar's range-gain compensation (Navtech-like: nearly flat)")
    reference_range_m: float = 10.0
    level_at_reference: float = 40.0
    noise_floor_level: float = 8.0
    db_per_level: float = 0.5
    tree_db: float = 34.0
    lamp_db: float = 38.0
    bench_db: float = 30.0
    hedge_db: float = 16.0
    hedge_transmission_per_m: float = 0.35
    pedestrian_db: float = 16.0
    ghost_db: float = -22.0
    ghost_offset_m: float = 1.5
    scan_stride: int = Field(4, ge=1, description="Write one sweep in this many (the radar still spins at rotation_hz).")
    speckle: bool = Field(
        True,
        description="False: no fading on the ground and echoes (each cell at its mean; receiver noise and texture stay), "
        "with the same random draws, so the same park and drives: a diagnostic of what the speckle costs (issue 41).",
    )


class AudioSimConfig(_Model):
    """Wheel microphones: terrain signatures driven by speed, shared motor, wind, gain, distractors."""

    sample_rate: int = 44_100
    sessions_per_terrain: int = 3
    session_s: float = Field(60.0, gt=0, le=3600, description="seconds a terrain session lasts; an hour at most")
    gain_db: float = 6.0
    motor_level_db: Range = (-6.0, 6.0)
    wind_level_db: Range = (-12.0, 6.0)
    hiss_level_db: Range = (-16.0, 0.0)
    level_wander_db: float = 3.0
    distractors_per_min: float = 4.0
    crossfade_s: float = Field(0.05, description="seconds a wheel hears both terrains as it crosses a path's edge")
    session_cruise_s: Range = Field(
        (2.0, 12.0), description="a terrain session holds each speed this long (a drive's slow bends last up to ~30 s)"
    )
    session_acceleration_mps2: Range = Field((0.1, 0.5), description="accelerating and braking between a session's speeds")
    session_change_s: float = Field(12.0, gt=0, description="a session's motor, wind, hiss and gain are redrawn this often")
    # What makes real wheel audio hard (docs/audio.md's "Terrain sounds that overlap"); off by default (the tiny preset's
    # mechanics), on in the demo and paper presets (presets.OVERLAPPING_SOUNDS).
    terrain_variation: float = Field(
        0.0,
        ge=0,
        le=1,
        description="how far a terrain's character (stone size, moisture, grass length, surface wear) strays from its"
        " typical one: drawn every character_change_s in a session, once a drive; 0: always the typical",
    )
    character_change_s: float = Field(12.0, description="a session's terrain character is redrawn this often")
    patch_share: float = Field(
        0.0, ge=0, lt=1, description="share of the time a wheel also hears a second terrain (grass over gravel, leaves)"
    )
    patch_weight: Range = Field((0.15, 0.45), description="the second terrain's share of the contact sound in a patch")
    patch_s: Range = Field((1.0, 4.0), description="seconds a patch lasts")
    quiet_share: float = Field(
        0.0, ge=0, lt=1, description="share of the time the contact sound falls under the motor (soft ground, a slow roll)"
    )
    quiet_db: Range = Field((-26.0, -12.0), description="the contact sound's level in a quiet stretch")
    quiet_s: Range = Field((0.5, 3.0), description="seconds a quiet stretch lasts")


class GpsConfig(_Model):
    """GPS at 1 Hz (the paper's receiver): noise, wandering bias, outliers, dropouts."""

    rate_hz: float = 1.0
    white_sigma_m: float = 1.6
    bias_sigma_m: float = 1.0
    bias_time_constant_s: float = 15.0
    outlier_probability: float = 0.01
    outlier_m: Range = (10.0, 30.0)
    dropouts_per_min: float = 0.6
    dropout_s: Range = (2.0, 6.0)


class VoConfig(_Model):
    """Visual odometry as Oxford vo.csv relative poses, drifting."""

    rate_hz: float = 10.0
    scale_error: Range = (0.01, 0.03)
    yaw_rate_bias_dps: Range = (0.05, 0.12)
    translation_noise_m: float = 0.004
    yaw_noise_rad: float = 0.0005
    drop_probability: float = 0.005


class SequenceSpec(_Model):
    """One drive: its split, its radar mode and its length, on its own park tile."""

    split: Literal["train", "test"]
    range_mode: Literal["short", "long"] = "short"
    duration_s: float = Field(
        120.0,
        gt=0,
        le=3600,
        description="seconds; an hour at most (14400 sweeps at 4 Hz, several GB: the paper's drives are minutes)",
    )
    start_by_undriven: bool = Field(
        False, description="start where a driven path passes closest to the never-driven one (a test drive that sees it)"
    )


class CartesianSpec(_Model):
    """Cartesian geometry of the ground-truth masks, per range mode (a preset's geometry: keepoff_dagster.presets)."""

    width: int
    short_range_resolution_m: float
    long_range_resolution_m: float

    def resolution(self, range_mode: str) -> float:
        """Metres a pixel in the range mode (short or long)."""
        return self.short_range_resolution_m if range_mode == "short" else self.long_range_resolution_m


class SimulationConfig(_Model):
    """A whole simulated dataset: terrain sessions and sequences; `preset` names where it came from."""

    preset: str = "custom"
    world: WorldConfig = WorldConfig()
    vehicle: VehicleConfig = VehicleConfig()
    radar: RadarSimConfig = RadarSimConfig()
    audio: AudioSimConfig = AudioSimConfig()
    gps: GpsConfig = GpsConfig()
    vo: VoConfig = VoConfig()
    cartesian: CartesianSpec
    sequences: tuple[SequenceSpec, ...] = (SequenceSpec(split="train"), SequenceSpec(split="test"))
    origin_latitude: float = 51.7596
    origin_longitude: float = -1.2536
    origin_altitude_m: float = 62.0
    start_time_us: int = 1_593_597_600_000_000  # 2020-07-01 10:00 UTC


def configure(name: str, sections: dict[str, Any], overrides: dict[str, Any] | None = None) -> SimulationConfig:
    """A SimulationConfig from a preset's sections (keepoff_dagster.presets) with dotted overrides applied,
    e.g. {"radar.gravel_db": -3.0}; `name` is recorded as where it came from."""
    data: dict[str, Any] = {"preset": name, **{k: dict(v) if isinstance(v, dict) else v for k, v in sections.items()}}
    for dotted, value in (overrides or {}).items():
        section, _, field = dotted.partition(".")
        if field:
            data.setdefault(section, {})[field] = value
        else:
            data[section] = value
    return SimulationConfig.model_validate(data)


def parse_override(text: str) -> tuple[str, Any]:
    """`radar.gravel_db=-3` -> ("radar.gravel_db", -3.0); values are parsed as JSON where they can be."""
    import json

    key, sep, raw = text.partition("=")
    if not sep or not key:
        raise ValueError(f"override {text!r} is not of the form section.field=value")
    try:
        return key.strip(), json.loads(raw)
    except json.JSONDecodeError:
        return key.strip(), raw
