"""How good a route map is, where the simulator's world truth exists: the fused map against the single-scan
placement on the same cells, the never-driven paths, and the false routes in obstacle shadows."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

from keepoff_dagster.formats.cartesian import pixel_ranges
from keepoff_dagster.formats.masks import UNKNOWN
from keepoff_dagster.formats.world import WorldTruth
from keepoff_dagster.mapping.grid import Footprint, RouteMap

ROUTE_TERRAIN = "gravel"


@lru_cache(maxsize=8)
def _polar_lookup(width: int, angles: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(row, column) of every polar sample (angle, range in pixels) of a W x W image, and each pixel's polar index."""
    radius = np.arange(width // 2) + 0.5
    theta = np.arange(angles) * 2 * np.pi / angles
    centre = width / 2 - 0.5
    rows = (centre - np.cos(theta)[:, None] * radius).astype(np.float32)
    columns = (centre + np.sin(theta)[:, None] * radius).astype(np.float32)
    i, j = np.mgrid[0:width, 0:width]
    pixel_angle = np.mod(np.arctan2(j - centre, centre - i), 2 * np.pi)
    angle_index = np.round(pixel_angle / (2 * np.pi / angles)).astype(int) % angles
    range_index = np.minimum(np.floor(pixel_ranges(width)).astype(int), width // 2 - 1)
    return rows, columns, angle_index, range_index


def shadows_behind(blocked: np.ndarray, cart_resolution: float, depth_m: float = 30.0, angles: int = 1440) -> np.ndarray:
    """bool [W, W]: the pixels of `blocked` (obstacles and the radar shadow behind them) within `depth_m` of where
    the blocked stretch of their beam begins: the first `depth_m` behind each obstacle's near face.

    Along each beam (sampled in polar) a blocked run starts where an unblocked bin is followed by a
    blocked one; each bin's distance from the start of its run is carried with a running maximum.
    """
    width = blocked.shape[0]
    rows, columns, angle_index, range_index = _polar_lookup(width, angles)
    polar = cv2.remap(blocked.astype(np.uint8), columns, rows, cv2.INTER_NEAREST, borderValue=0).astype(bool)
    bins = np.arange(polar.shape[1])
    starts = polar & ~np.concatenate([np.zeros((angles, 1), bool), polar[:, :-1]], axis=1)
    run_start = np.maximum.accumulate(np.where(starts, bins, 0), axis=1)
    near = polar & ((bins - run_start) * cart_resolution <= depth_m)
    return near[angle_index, range_index] & blocked


@dataclass
class ShadowTally:
    """Per scan, the true-grass cells it sees within `depth_m` behind an obstacle, and which of them it calls route.

    The hand-labelled mask marks obstacles and their shadows 255 within the radar's range, so it
    gives the shadows as the simulator cast them; the fused map is judged on the same cells later.
    """

    depth_m: float = 30.0
    threshold: float = 0.5
    cells: list[np.ndarray] = field(default_factory=list)
    single_route: list[np.ndarray] = field(default_factory=list)

    def add(
        self, footprint: Footprint, hand_mask: np.ndarray, grass: np.ndarray, cart_resolution: float, max_range_m: float
    ) -> None:
        """One scan: its footprint, hand mask [W, W] (255 beyond `max_range_m`, the radar's range), and whether each
        footprint cell is true grass."""
        width = hand_mask.shape[0]
        blocked = (hand_mask == UNKNOWN) & (pixel_ranges(width, cart_resolution) <= max_range_m)
        shadow = shadows_behind(blocked, cart_resolution, self.depth_m)[footprint.rows, footprint.columns] & grass
        self.cells.append(footprint.cells[shadow])
        self.single_route.append(footprint.probability[shadow] >= self.threshold)

    def counts(self, route_map: RouteMap) -> dict[str, int]:
        """Shadowed grass looks, and how many a scan and the fused map call route."""
        cells = np.concatenate(self.cells) if self.cells else np.zeros(0, np.int64)
        single = np.concatenate(self.single_route) if self.single_route else np.zeros(0, bool)
        fused = route_map.route(self.threshold).reshape(-1)[cells]
        return {
            "shadow_grass_looks": len(cells),
            "shadow_false_routes_single": int(single.sum()),
            "shadow_false_routes_fused": int(fused.sum()),
        }


def _iou(predicted: np.ndarray, truth: np.ndarray) -> float:
    union = (predicted | truth).sum()
    return float((predicted & truth).sum() / union) if union else float("nan")


def truth_on_map(route_map: RouteMap, world: WorldTruth) -> dict[str, np.ndarray]:
    """The world truth at every map cell centre: route, grass, never-driven path, inside the tile (bool rasters)."""
    rows, columns = np.mgrid[0 : route_map.shape[0], 0 : route_map.shape[1]]
    east, north = route_map.cell_centres(rows, columns)
    terrain = world.sample(world.terrain, east, north)
    return {
        "route": terrain == world.code(ROUTE_TERRAIN),
        "grass": terrain == world.code("grass"),
        "undriven": world.sample(world.undriven, east, north, outside=0) == 1,
        "inside": terrain != 255,
    }


def map_scores(route_map: RouteMap, truth: dict[str, np.ndarray], threshold: float = 0.5) -> dict[str, float]:
    """Route IoU, precision and recall of the fused map and of the single-scan placement on the same observed cells."""
    judged = route_map.observed & truth["inside"]
    true_route = truth["route"] & judged
    scores: dict[str, float] = {"observed_cells": int(judged.sum()), "true_route_cells": int(true_route.sum())}
    for name, predicted in (("fused", route_map.route(threshold)), ("single_scan", route_map.latest_route(threshold))):
        predicted = predicted & judged
        hits = (predicted & true_route).sum()
        scores[f"{name}_route_iou"] = _iou(predicted, true_route)
        scores[f"{name}_precision"] = float(hits / predicted.sum()) if predicted.any() else float("nan")
        scores[f"{name}_recall"] = float(hits / true_route.sum()) if true_route.any() else float("nan")
        undriven = truth["undriven"] & judged
        scores[f"{name}_undriven_recall"] = (
            float((predicted & undriven).sum() / undriven.sum()) if undriven.any() else float("nan")
        )
    return scores
