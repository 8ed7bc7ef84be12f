"""Occupancy maps in the ROS map_server layout (what Nav2's map_server loads): an 8-bit PGM and a YAML beside it.

In `trinary` mode with `negate: 0` map_server reads a pixel value v as occupancy (255 - v) / 255:
above `occupied_thresh` occupied, below `free_thresh` free, else unknown. The values written
are the conventional ones: 254 free, 0 occupied, 205 unknown. The image's row 0 is the map's
top (largest y); `origin` is the pose (x, y, yaw) of its lower-left pixel's lower-left corner.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from keepoff_dagster.formats.errors import BadDataError
from keepoff_dagster.formats.files import write_bytes_atomic, write_text_atomic
from keepoff_dagster.formats.png import encode_image

FREE, OCCUPIED, UNKNOWN_CELL = 254, 0, 205
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.196


@dataclass(frozen=True)
class OccupancyMap:
    """map_server's view of a map: -1 unknown, 0 free, 100 occupied, row 0 the top; resolution and origin."""

    cells: np.ndarray
    resolution: float
    origin: tuple[float, float, float]


def write_ros_map(
    yaml_path: str | os.PathLike[str],
    free: np.ndarray,
    known: np.ndarray,
    resolution: float,
    origin: tuple[float, float],
    comments: list[str],
) -> Path:
    """Write `<stem>.pgm` and then `<stem>.yaml` (each atomically; the YAML, the map's entry point, last).

    free, known: bool [rows, columns], row 0 the top. `comments` head the YAML (the frame, what the values mean).
    """
    yaml_path = Path(yaml_path)
    image_path = yaml_path.with_suffix(".pgm")
    image = np.where(known, np.where(free, FREE, OCCUPIED), UNKNOWN_CELL).astype(np.uint8)
    write_bytes_atomic(image_path, encode_image(image, "the map", ".pgm"))  # binary P5
    fields = {
        "image": image_path.name,
        "mode": "trinary",
        "resolution": float(resolution),
        "origin": [round(float(origin[0]), 6), round(float(origin[1]), 6), 0.0],
        "negate": 0,
        "occupied_thresh": OCCUPIED_THRESH,
        "free_thresh": FREE_THRESH,
    }
    header = "".join(f"# {line}\n" for line in comments)
    write_text_atomic(yaml_path, header + yaml.safe_dump(fields, sort_keys=False, default_flow_style=None))
    return yaml_path


def read_ros_map(yaml_path: str | os.PathLike[str]) -> OccupancyMap:
    """Load a map as map_server does (trinary and negate as the YAML says), for checks and tests."""
    yaml_path = Path(yaml_path)
    try:
        fields = yaml.safe_load(yaml_path.read_text())
        image_path = yaml_path.parent / fields["image"]
        resolution, origin = float(fields["resolution"]), tuple(float(v) for v in fields["origin"])
        negate, occupied, free = int(fields["negate"]), float(fields["occupied_thresh"]), float(fields["free_thresh"])
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError) as error:
        raise BadDataError(yaml_path, f"not a map_server YAML: {error}") from error
    image = cv2.imread(str(image_path), cv2.IMREAD_UNCHANGED)
    if image is None or image.ndim != 2:
        raise BadDataError(image_path, "missing, undecodable or not a single-channel map image")
    value = image.astype(np.float64)
    occupancy = value / 255.0 if negate else (255.0 - value) / 255.0
    cells = np.full(image.shape, -1, np.int8)
    cells[occupancy > occupied] = 100
    cells[occupancy < free] = 0
    return OccupancyMap(cells, resolution, (origin[0], origin[1], origin[2]))
