"""What a route model must beat to be registered (the gate), the research goals it is reported against, and when it
replaces the champion: apart from torch, so that the Dagster configs take their defaults from them."""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Gate:
    """The registry's bar: stage 2, at the decision it stores, beats by `margin` of route IoU each baseline a user has
    without it (the label-free thresholds and the no-curriculum baseline), on the evaluation's test scans. Gated at
    the `gated` range modes; elsewhere (long range) only where the baseline itself beats calling everything route."""

    margin: float = 0.02
    gated: tuple[str, ...] = ("short",)


@dataclass(frozen=True)
class Goals:
    """The research goals (issue 17's and the paper's) stage 2 is reported against, at each range mode: not a bar a
    product ships through, so their check does not block the registration."""

    iou: dict[str, float] = field(default_factory=lambda: {"short": 0.40, "long": 0.15})
    over_threshold: dict[str, float] = field(default_factory=lambda: {"short": 0.15, "long": 0.10})
    share_of_reference: float = 0.85
    undriven_recall: float = 0.5


@dataclass(frozen=True)
class ChampionRule:
    """When a newly evaluated model replaces the registered champion: it beats the champion's `figure`, both scored on
    the same test scans in the same evaluation, by at least `margin`; else it is registered as the challenger."""

    figure: str = "route_iou_short"
    margin: float = 0.01

    def decide(self, new: float, champion: float | None) -> tuple[str, str]:
        """("champion" or "challenger", a line saying why) for a new model's figure against the champion's (None: none)."""
        if champion is None:
            return "champion", f"no champion yet: {self.figure} {new:.3f}"
        if math.isnan(new):
            return "challenger", f"{self.figure} not measured"
        bound = champion + self.margin
        if new >= bound:
            return "champion", f"{self.figure} {new:.3f} >= champion's {champion:.3f} + margin {self.margin:.3f}"
        return "challenger", f"{self.figure} {new:.3f} < champion's {champion:.3f} + margin {self.margin:.3f}"


@dataclass(frozen=True)
class Bars:
    """Everything an evaluation judges a model by: the registry's gate, the research goals, the champion rule."""

    gate: Gate = field(default_factory=Gate)
    goals: Goals = field(default_factory=Goals)
    rule: ChampionRule = field(default_factory=ChampionRule)
