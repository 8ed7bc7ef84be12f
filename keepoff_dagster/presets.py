"""The presets: one name picks the simulated park, the Cartesian geometry and the route curriculum together.

    tiny   the tests: a whole graph in about a minute on two CPU cores; its numbers make it run, not learn
    demo   `make demo`: the paper's method at CPU scale, the whole graph inside 20 minutes on two cores
    paper  the paper's sizes (Williams et al. 2020), for a GPU

`Compute.training_preset` names the preset; the simulator and the labelling follow it unless
their own settings name another on purpose. Every number below has its reason beside it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from keepoff_dagster.formats.cartesian import CartesianConfig
from keepoff_dagster.segmentation.config import (
    AugmentConfig,
    CurriculumConfig,
    PseudoLabelConfig,
    StageConfig,
    UNetConfig,
)
from keepoff_dagster.sim.config import SimulationConfig, configure


@dataclass(frozen=True)
class Preset:
    """What one name sets: the simulated dataset (sections of SimulationConfig that differ from its defaults), the
    Cartesian geometry scans are stored, labelled and evaluated at, and the route training's sizes."""

    simulation: dict[str, Any]
    geometry: CartesianConfig
    curriculum: CurriculumConfig


# docs/formats.md section 5, the Oxford Radar RobotCar convention: 512 pixels of 0.2 m (short range, 102 m across, inside
# the short-range radar's 158 m reach) or 0.78 m (long range, 400 m across, the long-range radar's reach).
STORED = CartesianConfig(512, {"short": 0.2, "long": 0.78})

# The route share the positive-unlabelled loss assumes among unlabelled pixels: the specification's
# parks put 2 % to 10 % of a short-range scan on paths, and crops centred on labelled pixels see
# more route than the scan as a whole. Measured on the demo's stage 1 (docs/research_log.md): 0.05 finds too
# little route (IoU 0.139 vs 0.258); 0.15 scored 0.220 and 0.276 in two runs, within the spread
# between runs, so the middle of the specification's range stays.
ROUTE_PRIOR = 0.10

# What makes real wheel audio hard (docs/audio.md, "Terrain sounds that overlap"): a terrain's character strays 0.3 of
# the way to its neighbours' (stone size, moisture, cover, wear), 4 % of the time a wheel also hears a patch of another
# terrain, 1 % of the time its contact sound falls 8 to 20 dB under the motor. With them the best feature's clips sit in
# the paper's band (98 % to 99.6 %) and the drives' labels need the two CNNs and `audio.labelling`'s rules to hold 0.98.
OVERLAPPING_SOUNDS = {"terrain_variation": 0.3, "patch_share": 0.04, "quiet_share": 0.01, "quiet_db": (-20.0, -8.0)}


def _whole(iterations: int, batch: int, lr: float) -> StageConfig:
    """Whole scans: rotations and flips about the centre, no crops, no elastic deformation, no rescaling."""
    return StageConfig(
        crop=0,
        iterations=iterations,
        batch_size=batch,
        learning_rate=lr,
        log_every=max(iterations // 10, 1),  # ten points on the training curve
        route_prior=ROUTE_PRIOR,
        augment=AugmentConfig(elastic_alpha_px=0.0, scale_range=(1.0, 1.0)),
    )


PRESETS: dict[str, Preset] = {
    "tiny": Preset(
        simulation={
            # a 160 m tile with a few of everything, so every code path runs (two paths: one driven, one never)
            "world": {
                "size_m": 160.0,
                "main_paths": 2,
                "side_paths": 2,
                "tree_clusters": 6,
                "avenues": 1,
                "hedges": 2,
                "benches": 3,
                "pedestrians": 4,
            },
            # a third of the bins (52 m of range) and one sweep in eight: small scans, few of them
            "radar": {"short_range_bins": 1200, "long_range_bins": 1200, "scan_stride": 8},
            # short stretches, so a 24 s drive still crosses grass
            "vehicle": {"path_stretch_m": (6.0, 14.0), "grass_crossing_m": (8.0, 14.0)},
            "audio": {"sessions_per_terrain": 1, "session_s": 8.0},  # 16 clips a terrain: enough for every split
            "sequences": [{"split": "train", "duration_s": 24.0}, {"split": "test", "duration_s": 16.0}],
        },
        # half the stored width at the stored resolutions: small images for small scans
        geometry=CartesianConfig(256, {"short": 0.2, "long": 0.78}),
        curriculum=CurriculumConfig(
            train_width=64,  # a quarter of the stored 256: the U-Net's seconds, not its accuracy
            unet=UNetConfig(depth=2, width=8),
            stage1=StageConfig(
                crop=16,
                iterations=40,  # the mechanics only: every stage runs, nothing is expected to learn
                batch_size=16,
                log_every=10,
                route_prior=ROUTE_PRIOR,
                augment=AugmentConfig(elastic_alpha_px=1.0, elastic_sigma_px=2.0),  # scaled to the 16-pixel crop
            ),
            pseudo=PseudoLabelConfig(tile=16, stride=8, rotations=2),  # tiles the size of stage 1's crops
            stage2=_whole(10, 4, 1e-3),
            baseline=_whole(20, 4, 3e-3),
        ),
    ),
    "demo": Preset(
        simulation={
            "radar": {"scan_stride": 8},  # one sweep in eight: 60 scans a 2-minute drive, consecutive ones 2 s apart
            "audio": {"sessions_per_terrain": 3, "session_s": 60.0, **OVERLAPPING_SOUNDS},  # 3 minutes a terrain, 10 s blocks
            # three parks a range mode to train on and two to test on, each drive on its own tile: a model fitted to
            # one park scored less than a threshold on another (issue 24), and one test drive a mode is no test.
            # 80 s drives (40 scans each): the training's cost is set by its iterations, not by the scans. The test
            # drives start by their park's never-driven path, so that short-range scans see one (a park's one
            # never-driven path is otherwise rarely within the short-range radar's 50 m).
            "sequences": [
                *[{"split": "train", "range_mode": mode, "duration_s": 80.0} for mode in ("short", "long") for _ in range(3)],
                *[
                    {"split": "test", "range_mode": mode, "duration_s": 80.0, "start_by_undriven": True}
                    for mode in ("short", "long")
                    for _ in range(2)
                ],
            ],
        },
        geometry=STORED,
        curriculum=CurriculumConfig(
            # half the stored width (0.39 m a pixel at short range, covering the same 100 m): a quarter of the compute
            train_width=256,
            unet=UNetConfig(depth=3, width=8),  # depth 4, width 16 (4x the compute a pixel) ranked pixels no better
            # 64-pixel crops (25 m at short range: a path's bend in view) beat 32 and 96 at the same compute;
            # 700 iterations: 1400 scored no better (docs/route_segmentation.md)
            stage1=StageConfig(crop=64, iterations=700, batch_size=32, log_every=70, route_prior=ROUTE_PRIOR),
            # two rotations (0 and one random angle): the CPU's budget; p >= 0.7 / <= 0.1 beat p >= 0.5 (docs/research_log.md)
            pseudo=PseudoLabelConfig(tile=64, stride=32, rotations=2, route_above=0.7, not_route_below=0.1),
            stage2=_whole(150, 4, 1e-3),  # a fine-tune: a fifth of stage 1's steps, a third of its learning rate
            baseline=_whole(300, 4, 3e-3),  # whole scans from scratch: about stage 1's pixels seen (79 M against 92 M)
        ),
    ),
    "paper": Preset(
        simulation={
            "radar": {"scan_stride": 1},  # every sweep, 4 Hz, as the radar records
            "audio": {"sessions_per_terrain": 3, "session_s": 300.0, **OVERLAPPING_SOUNDS},  # 15 minutes a terrain
            # two drives a range mode to train on (5.5 minutes each), one to test on: the paper's proportions
            "sequences": [
                {"split": "train", "range_mode": "short", "duration_s": 330.0},
                {"split": "train", "range_mode": "long", "duration_s": 330.0},
                {"split": "train", "range_mode": "short", "duration_s": 330.0},
                {"split": "train", "range_mode": "long", "duration_s": 330.0},
                {"split": "test", "range_mode": "short", "duration_s": 240.0},
                {"split": "test", "range_mode": "long", "duration_s": 240.0},
            ],
        },
        geometry=STORED,
        curriculum=CurriculumConfig(
            train_width=512,  # the stored width: the paper trains and predicts at 512 x 512
            unet=UNetConfig(depth=4, width=32),  # 16 times the demo's compute a pixel: a GPU's budget
            stage1=StageConfig(
                crop=64,  # the paper's 64 x 64 crops
                iterations=20000,  # long enough to be interrupted: checkpointed, so it resumes
                batch_size=64,
                log_every=500,
                route_prior=ROUTE_PRIOR,
                augment=AugmentConfig(elastic_alpha_px=4.0, elastic_sigma_px=6.0),
            ),
            pseudo=PseudoLabelConfig(tile=64, stride=32, rotations=8),  # eight rotations: the paper's averaging
            stage2=_whole(4000, 8, 1e-3),
            baseline=_whole(8000, 8, 3e-3),
        ),
    ),
}
NAMES = tuple(PRESETS)


def get(name: str) -> Preset:
    """The named preset; an error naming the choices for any other name."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(NAMES)}")
    return PRESETS[name]


def simulation(name: str, overrides: dict[str, Any] | None = None) -> SimulationConfig:
    """The preset's simulated dataset, its ground truth at the preset's geometry, with dotted overrides applied
    (e.g. {"radar.gravel_db": -3.0})."""
    chosen = get(name)
    geometry = {
        "width": chosen.geometry.width,
        "short_range_resolution_m": chosen.geometry.resolution("short"),
        "long_range_resolution_m": chosen.geometry.resolution("long"),
    }
    return configure(name, {**chosen.simulation, "cartesian": geometry}, overrides)


def curriculum(name: str, **stage_iterations: int) -> CurriculumConfig:
    """The preset's curriculum, with any stage's iterations overridden (stage1=..., stage2=..., baseline=...; 0 keeps)."""
    config = get(name).curriculum
    for stage, iterations in stage_iterations.items():
        if iterations:
            config = replace(config, **{stage: replace(getattr(config, stage), iterations=iterations)})
    return config


def geometry(name: str) -> CartesianConfig:
    """The Cartesian geometry the preset's scans are stored, labelled and evaluated at."""
    return get(name).geometry
