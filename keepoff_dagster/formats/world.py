"""The simulator's world truth, `ground_truth/world/` (evaluation only): terrain and path-id rasters and the paths.

The rasters are north-up PNGs (row 0 north) of a square tile centred on the sequence origin,
x east and y north; `world.json` gives the tile's size and resolution and each path's id,
width and whether the vehicle ever drove it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path

import cv2
import numpy as np

from keepoff_dagster.formats.errors import BadDataError
from keepoff_dagster.formats.files import source
from keepoff_dagster.formats.png import decode_png

TILE_PIXELS = 16_384  # wider than any simulated tile (400 m at 0.1 m is 4000): a bigger header is refused


@dataclass(frozen=True)
class WorldTruth:
    """The tile's terrain codes (`terrain_names` order), path ids (0 none) and never-driven path ids."""

    terrain: np.ndarray
    path_id: np.ndarray
    terrain_names: tuple[str, ...]
    never_driven: tuple[int, ...]
    resolution_m: float
    size_m: float

    def pixel(self, east: np.ndarray, north: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fractional (column, row) of world points in the rasters."""
        return (np.asarray(east) + self.size_m / 2) / self.resolution_m - 0.5, (
            self.size_m / 2 - np.asarray(north)
        ) / self.resolution_m - 0.5

    def sample(self, raster: np.ndarray, east: np.ndarray, north: np.ndarray, outside: int = 255) -> np.ndarray:
        """A raster's values at world points (nearest), `outside` beyond the tile."""
        column, row = self.pixel(east, north)
        return cv2.remap(
            raster,
            np.asarray(column, np.float32),
            np.asarray(row, np.float32),
            cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=outside,
        )

    @cached_property
    def undriven(self) -> np.ndarray:
        """uint8 raster, 1 on the paths the vehicle never drove (computed once: each labelled scan samples it)."""
        return np.isin(self.path_id, self.never_driven).astype(np.uint8)

    def code(self, terrain: str) -> int:
        return self.terrain_names.index(terrain)


@lru_cache(maxsize=4)
def read_world_truth(folder: str | Path) -> WorldTruth | None:
    """The world truth in `folder` (cached: a tile is read once per process), or None where there is none."""
    folder = source(folder)
    meta_path = folder / "world.json"
    if not meta_path.is_file():
        return None
    try:
        meta = json.loads(meta_path.read_text())
        names = tuple(meta["terrain_codes"][str(k)] for k in range(len(meta["terrain_codes"])))
        never = tuple(int(p["path_id"]) for p in meta["paths"] if not p["driven"])
        resolution, size = float(meta["resolution_m"]), float(meta["size_m"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
        raise BadDataError(meta_path, f"not a world description: {error}") from error
    rasters = []
    for name in ("terrain", "path_id"):
        path = folder / f"{name}.png"
        try:
            data = path.read_bytes()
        except OSError as error:
            raise BadDataError(path, f"cannot read the {name} raster: {error.strerror}") from error
        raster = decode_png(data, path, max_width=TILE_PIXELS, max_height=TILE_PIXELS)
        if raster.ndim != 2 or raster.shape[0] != raster.shape[1]:
            raise BadDataError(path, f"expected a square single-channel raster, got shape {raster.shape}")
        rasters.append(raster)
    return WorldTruth(rasters[0], rasters[1], names, never, resolution, size)
