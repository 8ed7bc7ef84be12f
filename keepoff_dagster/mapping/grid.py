"""A route map of a drive: every scan's route probability fused in a world-frame grid as log-odds.

The grid is the local tangent plane at the sequence's geodetic origin (x east, y north, metres),
row 0 its northern edge, as the ROS map_server image is. Each scan's probability lies in the
frame of its first azimuth's pose (the motion-compensated image the labels use); every cell of
the scan's reach is pulled from it with cv2.remap (bilinear, so no holes at any cell size), and
its log-odds added, so a cell seen from many places and ranges holds the sum of what each look
said. Beside the fused map the latest scan's probability of each cell is kept: the single-scan
placement the fusion is measured against.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from keepoff_dagster.formats.cartesian import metric_to_pixel, pixel_coordinates
from keepoff_dagster.formats.limits import check_memory
from keepoff_dagster.trajectory.frames import vehicle_to_world, world_to_vehicle

BYTES_A_CELL = 32  # a route map cell: its arrays and the working copies of fusing a look


@dataclass(frozen=True)
class RouteMapConfig:
    """The grid and how looks are weighed."""

    resolution_m: dict[str, float] = field(default_factory=lambda: {"short": 0.4, "long": 1.0})
    extent_m: float | None = None  # side of a square centred on the origin; None: just what the drive's scans reach
    clamp: float = 8.0  # |log-odds| bound: no cell gets so sure that a few later looks cannot turn it
    probability_floor: float = 0.02  # one look moves a cell by at most logit(0.98) = 3.9
    # A look at range r weighs exp(-r / (range_decay * the scan's radius)): nearby pixels are the sharpest (the beam
    # widens with range) and its route IoU falls from 0.33 within 10 m to 0.16 beyond (demo seed 0, short range).
    # None: every look weighs 1. Chosen on the demo's seed-0 test drives, held on seed 1 (docs/route_maps.md).
    range_decay: float | None = 0.2
    route_threshold: float = 0.5  # the fused probability at and above which a cell is route (as a scan decides)

    def resolution(self, range_mode: str) -> float:
        return float(self.resolution_m[range_mode])


def scan_reach(width: int, cart_resolution: float, max_range_m: float) -> float:
    """How far from the radar a Cartesian scan sees: its square's corners, or the radar's range if that is shorter."""
    return min(max_range_m, width / 2 * cart_resolution * np.sqrt(2))


@dataclass(frozen=True)
class PlacedScan:
    """One scan's route probability [W, W] in the frame of its radar pose (x east, y north, yaw CCW from east)."""

    probability: np.ndarray
    pose: tuple[float, float, float]
    cart_resolution: float
    max_range_m: float

    @property
    def radius_m(self) -> float:
        """Half the scan's width on the ground (or the radar's range, if shorter): the scale of the range weighting."""
        return min(self.max_range_m, self.probability.shape[0] / 2 * self.cart_resolution)


@dataclass(frozen=True)
class Footprint:
    """The cells one scan observed: flat cell indices, the scan pixel (row, column) each was read at, its range
    from the radar (m) and the scan's probability there; and the scan's radius (PlacedScan.radius_m)."""

    cells: np.ndarray
    rows: np.ndarray
    columns: np.ndarray
    range_m: np.ndarray
    probability: np.ndarray
    radius_m: float


@dataclass
class RouteMap:
    """Log-odds and look count per cell; cell (0, 0) is the north-west corner, `origin` the south-west one."""

    origin: tuple[float, float]  # east, north (m) of the lower-left corner of the lower-left cell
    resolution: float
    log_odds: np.ndarray  # float32 [rows, columns]
    observations: np.ndarray  # int32: how many scans saw each cell
    latest: np.ndarray  # float32: the last scan's probability (NaN never observed)

    @classmethod
    def empty(cls, origin: tuple[float, float], resolution: float, shape: tuple[int, int]) -> RouteMap:
        return cls(origin, resolution, np.zeros(shape, np.float32), np.zeros(shape, np.int32), np.full(shape, np.nan, np.float32))

    @classmethod
    def covering(cls, poses: np.ndarray, reach_m: float, resolution: float, extent_m: float | None = None) -> RouteMap:
        """An empty map reaching `reach_m` past every (x, y) in `poses` (or a square of side `extent_m` on the origin)."""
        if extent_m is not None:
            low, high = np.full(2, -extent_m / 2), np.full(2, extent_m / 2)
        else:
            low, high = poses.min(axis=0) - reach_m, poses.max(axis=0) + reach_m
        low = np.floor(low / resolution) * resolution
        columns, rows = np.ceil((high - low) / resolution).astype(int)
        check_memory(  # the float32 log-odds and latest, the int32 counts, and a float64 copy or two as it is fused
            f"a {rows} x {columns} route map of {resolution:g} m cells",
            BYTES_A_CELL * float(rows) * float(columns),
            "choose a coarser resolution or a smaller extent",
        )
        return cls.empty((float(low[0]), float(low[1])), resolution, (int(rows), int(columns)))

    @property
    def shape(self) -> tuple[int, int]:
        return self.log_odds.shape

    def cell_centres(self, rows: np.ndarray, columns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(east, north) of cell centres; rows and columns broadcast."""
        east = self.origin[0] + (np.asarray(columns) + 0.5) * self.resolution
        north = self.origin[1] + (self.shape[0] - np.asarray(rows) - 0.5) * self.resolution
        return east, north

    def cell_of(self, east: np.ndarray, north: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Integer (row, column) of the cells holding world points (may fall outside the map)."""
        column = np.floor((np.asarray(east) - self.origin[0]) / self.resolution).astype(int)
        row = self.shape[0] - 1 - np.floor((np.asarray(north) - self.origin[1]) / self.resolution).astype(int)
        return row, column

    @property
    def observed(self) -> np.ndarray:
        return self.observations > 0

    @property
    def probability(self) -> np.ndarray:
        """The fused route probability, NaN where no scan looked."""
        return np.where(self.observed, 1.0 / (1.0 + np.exp(-self.log_odds)), np.nan).astype(np.float32)

    def route(self, threshold: float = 0.5) -> np.ndarray:
        """bool: observed cells the fusion calls route."""
        return self.observed & (self.log_odds >= _logit(threshold))

    def latest_route(self, threshold: float = 0.5) -> np.ndarray:
        """bool: observed cells the latest scan to see them called route (the single-scan placement)."""
        return self.observed & (np.nan_to_num(self.latest, nan=0.0) >= threshold)

    def scan_view(self, pose: tuple[float, float, float], width: int, cart_resolution: float) -> np.ndarray:
        """The fused probability [W, W] float32 seen from a radar pose as a Cartesian scan of `width` pixels of
        `cart_resolution` m (bilinear between cell centres; NaN where a cell no scan observed is involved, or off the
        map): the map painted back into a scan's frame, where a path many poses confirmed differs from a moving shadow."""
        forward, right = pixel_coordinates(width, cart_resolution)
        east, north = vehicle_to_world(*pose, forward, right)
        columns = ((east - self.origin[0]) / self.resolution - 0.5).astype(np.float32)
        rows = (self.shape[0] - (north - self.origin[1]) / self.resolution - 0.5).astype(np.float32)
        return cv2.remap(self.probability, columns, rows, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)

    def add(self, scan: PlacedScan, config: RouteMapConfig) -> Footprint:
        """Fuse one scan; returns what it observed (for evaluation)."""
        footprint = self.footprint(scan)
        p = np.clip(footprint.probability, config.probability_floor, 1 - config.probability_floor)
        weight = 1.0 if config.range_decay is None else np.exp(-footprint.range_m / (config.range_decay * footprint.radius_m))
        flat = self.log_odds.reshape(-1)
        flat[footprint.cells] = np.clip(flat[footprint.cells] + weight * _logit(p), -config.clamp, config.clamp)
        self.observations.reshape(-1)[footprint.cells] += 1
        self.latest.reshape(-1)[footprint.cells] = footprint.probability
        return footprint

    def footprint(self, scan: PlacedScan) -> Footprint:
        """The cells the scan covers (its Cartesian square, within the radar's range), each read from the scan's
        probability at the cell's centre (bilinear). Only the bounding box of the scan's square is computed, in
        float32, with row and column vectors broadcast (a long-range scan covers 300 000 cells of 1 m)."""
        width = scan.probability.shape[0]
        half = width / 2 * scan.cart_resolution
        x, y, yaw = scan.pose
        corners_east, corners_north = vehicle_to_world(
            x, y, yaw, np.array([half, half, -half, -half]), np.array([half, -half, half, -half])
        )
        reach = scan.max_range_m
        east_low, east_high = max(corners_east.min(), x - reach), min(corners_east.max(), x + reach)
        north_low, north_high = max(corners_north.min(), y - reach), min(corners_north.max(), y + reach)
        (top, bottom), (left, right) = self.cell_of(np.array([east_low, east_high]), np.array([north_high, north_low]))
        top, left = max(int(top), 0), max(int(left), 0)
        bottom, right = min(int(bottom), self.shape[0] - 1), min(int(right), self.shape[1] - 1)
        if bottom < top or right < left:
            empty = np.zeros(0, np.int64)
            return Footprint(empty, empty, empty, np.zeros(0, np.float32), np.zeros(0, np.float32), scan.radius_m)
        rows, columns = np.arange(top, bottom + 1)[:, None], np.arange(left, right + 1)[None, :]
        east, north = (np.asarray(v, np.float32) for v in self.cell_centres(rows, columns))
        forward, rightward = world_to_vehicle(east, north, (np.float32(x), np.float32(y), np.float32(yaw)))
        i, j = (np.asarray(v, np.float32) for v in metric_to_pixel(forward, rightward, width, scan.cart_resolution))
        distance = np.hypot(forward, rightward)
        seen = (distance <= reach) & (i >= 0) & (i <= width - 1) & (j >= 0) & (j <= width - 1)
        probability = cv2.remap(np.ascontiguousarray(scan.probability, np.float32), j, i, cv2.INTER_LINEAR)
        return Footprint(
            (rows * self.shape[1] + columns)[seen],
            np.round(i[seen]).astype(np.int64),
            np.round(j[seen]).astype(np.int64),
            distance[seen],
            probability[seen],
            scan.radius_m,
        )


def _logit(p: np.ndarray | float) -> np.ndarray | float:
    return np.log(p) - np.log1p(-p)
