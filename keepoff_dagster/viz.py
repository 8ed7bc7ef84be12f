"""Pictures for people: PNGs small enough to inline in Dagster metadata as markdown."""

from __future__ import annotations

import base64
from pathlib import Path

import cv2
import numpy as np


def png_markdown(image: str | Path | np.ndarray, alt: str, max_width: int = 900) -> str:
    """A markdown image with the PNG inlined as base64 (Dagster shows it in the materialisation)."""
    pixels = cv2.imread(str(image), cv2.IMREAD_UNCHANGED) if not isinstance(image, np.ndarray) else image
    if pixels is None:
        raise FileNotFoundError(f"{image}: not a readable image")
    if pixels.shape[1] > max_width:
        scale = max_width / pixels.shape[1]
        pixels = cv2.resize(pixels, (max_width, round(pixels.shape[0] * scale)), interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode(".png", pixels)
    if not ok:
        raise RuntimeError("OpenCV failed to encode the image")
    return f"![{alt}](data:image/png;base64,{base64.b64encode(data.tobytes()).decode('ascii')})"
