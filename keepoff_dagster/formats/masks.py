"""Route masks: 8-bit PNGs the size of a Cartesian scan; 1 route, 0 not route, 255 unknown."""

from __future__ import annotations

import os

import numpy as np

from keepoff_dagster.formats.errors import BadDataError
from keepoff_dagster.formats.files import source, write_bytes_atomic
from keepoff_dagster.formats.png import decode_png, encode_image

ROUTE = 1
NOT_ROUTE = 0
UNKNOWN = 255
MASK_VALUES = (NOT_ROUTE, ROUTE, UNKNOWN)
MAX_MASK_WIDTH = 16_384
"""Wider than any Cartesian scan the pipeline makes: a PNG header beyond it is refused before decoding."""


def read_mask(path: str | os.PathLike[str], *, size: int | None = None) -> np.ndarray:
    """Read a route mask PNG as uint8 [H, W]; raise BadDataError for other values or sizes."""
    try:
        data = source(path).read_bytes()
    except OSError as error:
        raise BadDataError(path, f"cannot read mask: {error.strerror}") from error
    image = decode_png(data, path, max_width=MAX_MASK_WIDTH, max_height=MAX_MASK_WIDTH)
    if image.ndim != 2 or image.dtype != np.uint8:
        raise BadDataError(path, f"expected an 8-bit single-channel mask, got shape {image.shape} dtype {image.dtype}")
    if size is not None and image.shape != (size, size):
        raise BadDataError(path, f"mask is {image.shape[1]} x {image.shape[0]}, expected {size} x {size}")
    bad = ~np.isin(image, MASK_VALUES)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise BadDataError(path, f"mask value {image[row, col]} is not 0, 1 or 255", row=int(row), column=int(col))
    return image


def write_mask(path: str | os.PathLike[str], mask: np.ndarray) -> None:
    """Write a route mask PNG atomically."""
    mask = np.asarray(mask)
    if mask.dtype != np.uint8 or mask.ndim != 2 or not np.isin(mask, MASK_VALUES).all():
        raise ValueError("a route mask is a 2-D uint8 array of 0, 1 and 255")
    write_bytes_atomic(path, encode_image(mask, "the mask"))
