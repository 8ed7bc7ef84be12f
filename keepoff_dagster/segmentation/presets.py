"""Training sizes of the curriculum, per preset: what changes between a test, the CPU demo and the paper's GPU run.

The demo trains at 256 x 256 (half the stored 512 x 512 width, so 0.39 m a pixel at short range,
covering the same 100 m) with 32 x 32 stage-1 crops; the paper's preset at 512 x 512 with 64 x 64
crops, on a GPU. One code path: only these numbers differ.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from keepoff_dagster.segmentation.augment import AugmentConfig
from keepoff_dagster.segmentation.pseudo import PseudoLabelConfig
from keepoff_dagster.segmentation.training import StageConfig
from keepoff_dagster.segmentation.unet import UNetConfig


@dataclass(frozen=True)
class CurriculumConfig:
    train_width: int
    unet: UNetConfig
    stage1: StageConfig
    pseudo: PseudoLabelConfig
    stage2: StageConfig
    baseline: StageConfig
    threshold_box: int = 5
    notes: dict[str, str] = field(default_factory=dict)


# The route share the positive-unlabelled loss assumes among unlabelled pixels: the specification's
# parks put 2 % to 10 % of a short-range scan on paths, and crops centred on labelled pixels see
# more route than the scan as a whole. Measured on the demo's stage 1 (README): 0.05 finds too
# little route (IoU 0.139 vs 0.258); 0.15 scored 0.220 and 0.276 in two runs, within the spread
# between runs, so the middle of the specification's range stays.
ROUTE_PRIOR = 0.10


def _whole(iterations: int, batch: int, lr: float) -> StageConfig:
    """Whole scans: rotations and flips about the centre, no crops, no elastic deformation, no rescaling."""
    return StageConfig(
        crop=0,
        iterations=iterations,
        batch_size=batch,
        learning_rate=lr,
        log_every=max(iterations // 10, 1),
        route_prior=ROUTE_PRIOR,
        augment=AugmentConfig(elastic_alpha_px=0.0, scale_range=(1.0, 1.0)),
    )


PRESETS = {
    "tiny": CurriculumConfig(
        train_width=64,
        unet=UNetConfig(depth=2, width=8),
        stage1=StageConfig(
            crop=16,
            iterations=40,
            batch_size=16,
            log_every=10,
            route_prior=ROUTE_PRIOR,
            augment=AugmentConfig(elastic_alpha_px=1.0, elastic_sigma_px=2.0),
        ),
        pseudo=PseudoLabelConfig(tile=16, stride=8, rotations=2),
        stage2=_whole(10, 4, 1e-3),
        baseline=_whole(20, 4, 3e-3),
    ),
    "demo": CurriculumConfig(
        train_width=256,
        unet=UNetConfig(depth=3, width=8),
        # 64-pixel crops (25 m at short range: a path's bend in view) beat 32 and 96 at the same compute
        stage1=StageConfig(crop=64, iterations=700, batch_size=32, log_every=70, route_prior=ROUTE_PRIOR),
        pseudo=PseudoLabelConfig(tile=64, stride=32, rotations=2, route_above=0.7, not_route_below=0.1),
        stage2=_whole(150, 4, 1e-3),
        baseline=_whole(300, 4, 3e-3),
    ),
    "paper": CurriculumConfig(
        train_width=512,
        unet=UNetConfig(depth=4, width=32),
        stage1=StageConfig(
            crop=64,
            iterations=20000,
            batch_size=64,
            log_every=500,
            route_prior=ROUTE_PRIOR,
            augment=AugmentConfig(elastic_alpha_px=4.0, elastic_sigma_px=6.0),
        ),
        pseudo=PseudoLabelConfig(tile=64, stride=32, rotations=8),
        stage2=_whole(4000, 8, 1e-3),
        baseline=_whole(8000, 8, 3e-3),
    ),
}


def curriculum(name: str, **stage_iterations: int) -> CurriculumConfig:
    """A preset, with any stage's iterations overridden (stage1=..., stage2=..., baseline=...)."""
    if name not in PRESETS:
        raise ValueError(f"unknown training preset {name!r}; choose one of {sorted(PRESETS)}")
    config = PRESETS[name]
    for stage, iterations in stage_iterations.items():
        if iterations:
            config = replace(config, **{stage: replace(getattr(config, stage), iterations=iterations)})
    return config
