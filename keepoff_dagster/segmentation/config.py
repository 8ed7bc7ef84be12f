"""The route segmenter's settings as plain data (no torch): the U-Net, augmentation, a training stage, pseudo-labelling,
and the curriculum that holds them. `keepoff_dagster.presets` fills them in; the code location loads them without torch."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, is_dataclass, replace
from typing import Any


@dataclass(frozen=True)
class UNetConfig:
    """Depth (number of 2x poolings) and width (channels of the first level, doubled at each level)."""

    depth: int = 3
    width: int = 16

    @property
    def multiple(self) -> int:
        """Input sides must be multiples of this."""
        return 2**self.depth


@dataclass(frozen=True)
class AugmentConfig:
    rotate: bool = True
    flip: bool = True
    scale_range: tuple[float, float] = (0.8, 1.25)
    elastic_alpha_px: float = 2.0
    elastic_sigma_px: float = 3.0
    labelled_centre_share: float = 0.8  # crops centred on a labelled pixel: half on a route label, half on a not-route one


VIEWS = (1, 2, 4, 8)  # test-time views: the scan, then rotations by 90 degrees, then those mirrored


@dataclass(frozen=True)
class StageConfig:
    """One training stage: crops of `crop` pixels (0: whole scans), iterations, batch, optimiser."""

    crop: int = 32
    iterations: int = 1500
    batch_size: int = 32
    learning_rate: float = 3e-3
    weight_decay: float = 1e-4
    log_every: int = 100
    max_class_weight: float = 30.0
    # 0: the masked loss (255 counts for nothing). Above 0: unlabelled pixels of the scan count as
    # not-route evidence with this weight (positive-unlabelled learning: routes cover a few
    # per cent of a scan). Off in every preset; research/label_supervision.py measures it.
    unlabelled_weight: float = 0.0
    # Above 0: the non-negative positive-unlabelled risk (Kiryo et al. 2017) with this route prior
    # among the unlabelled pixels, in place of the class-balanced masked loss (see `pu_loss`).
    route_prior: float = 0.0
    # The model ends holding the exponential moving average of its weights over about this share of the stage's
    # steps (0: the last iterate). The demo's three seeds of stage 2 spread less with it (docs/research_log.md).
    ema_share: float = 0.15
    augment: AugmentConfig = field(default_factory=AugmentConfig)


@dataclass(frozen=True)
class PseudoLabelConfig:
    tile: int = 32
    stride: int = 16
    rotations: int = 4
    route_above: float = 0.9
    not_route_below: float = 0.1
    # Above 0: the scan's disc is cut into this many rings of equal width about the radar, and in each ring its
    # `ring_route_share` most route-like pixels are route and its `ring_not_route_share` least are not route, as
    # far as the model's decision (p = 0.5) allows, beside the global cuts above: the model is surest near the
    # vehicle, where the audio labels are, and one cut leaves the far rings unlabelled.
    rings: int = 0
    ring_route_share: float = 0.05
    ring_not_route_share: float = 0.5


@dataclass(frozen=True)
class CurriculumConfig:
    """The sizes of a preset's route training: width, network, the stages and the pseudo-labelling between them."""

    train_width: int
    unet: UNetConfig
    stage1: StageConfig
    pseudo: PseudoLabelConfig
    stage2: StageConfig
    baseline: StageConfig
    threshold_box: int = 5
    views: int = 4  # a prediction averages this many exact rotations of the scan (1, 2, 4 or 8: see training.predict)
    # The share of the training scans' disc each trained model's stored cut calls route, per range mode
    # (`decision.share_cuts`): the middle of the 2 % to 10 % of a scan the specification's parks put on paths.
    route_share: float = 0.06


def curriculum_from_dict(data: dict) -> CurriculumConfig:
    """A curriculum from its `dataclasses.asdict` form (JSON: a torchrun spec), tuples restored."""

    def stage(values: dict) -> StageConfig:
        augment = values["augment"]
        return StageConfig(**{**values, "augment": AugmentConfig(**{**augment, "scale_range": tuple(augment["scale_range"])})})

    return CurriculumConfig(
        train_width=int(data["train_width"]),
        unet=UNetConfig(**data["unet"]),
        stage1=stage(data["stage1"]),
        pseudo=PseudoLabelConfig(**data["pseudo"]),
        stage2=stage(data["stage2"]),
        baseline=stage(data["baseline"]),
        threshold_box=int(data["threshold_box"]),
        views=int(data.get("views", 1)),
        route_share=float(data.get("route_share", CurriculumConfig.route_share)),
    )


def with_overrides(config: Any, overrides: dict[str, Any]) -> Any:
    """A settings dataclass with dotted fields replaced, e.g. {"stage1.iterations": 350, "stage2.ema_share": 0};
    an unknown field is an error naming it (a study's configuration is checked before anything trains)."""
    for dotted, value in overrides.items():
        head, _, rest = dotted.partition(".")
        names = {f.name for f in fields(config)}
        if head not in names:
            raise ValueError(f"{type(config).__name__} has no field {head!r} (in {dotted!r}); fields: {', '.join(sorted(names))}")
        inner = getattr(config, head)
        if rest and not is_dataclass(inner):
            raise ValueError(f"{dotted!r}: {head} is a value, not a section")
        new = with_overrides(inner, {rest: value}) if rest else (tuple(value) if isinstance(inner, tuple) else value)
        config = replace(config, **{head: new})
    return config
