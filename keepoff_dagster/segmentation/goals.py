"""What a route model must reach to be registered, and when it replaces the champion: apart from torch, so that the
Dagster configs take their defaults from them."""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Goals:
    """What the registered model must reach on the test scans, at each range mode (issue 17's goals)."""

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
