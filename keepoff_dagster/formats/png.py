"""Image encoding through OpenCV, and PNG decoding that checks the header before allocating (an absurd size is bad
data, not an OpenCV crash)."""

from __future__ import annotations

import os
import struct

import cv2
import numpy as np

from keepoff_dagster.formats.errors import BadDataError, warn_data
from keepoff_dagster.formats.native import folded, native_output

SIGNATURE = b"\x89PNG\r\n\x1a\n"
IEND = b"IEND\xaeB`\x82"


def encode_image(image: np.ndarray, what: str, extension: str = ".png") -> bytes:
    """`image` encoded by OpenCV (".png", or ".pgm" for binary P5); an error naming `what` if OpenCV fails."""
    ok, encoded = cv2.imencode(extension, np.ascontiguousarray(image))
    if not ok:
        raise RuntimeError(f"OpenCV failed to encode {what} as {extension.lstrip('.').upper()}")
    return encoded.tobytes()


def decode_png(data: bytes, path: str | os.PathLike[str], *, max_width: int, max_height: int) -> np.ndarray:
    """Decode PNG bytes as OpenCV does (IMREAD_UNCHANGED), refusing bad signatures, truncation and oversize headers."""
    if not data:
        raise BadDataError(path, "empty file, not a PNG")
    if not data.startswith(SIGNATURE):
        raise BadDataError(path, "not a PNG file (bad signature)")
    if len(data) < 24 or data[12:16] != b"IHDR":
        raise BadDataError(path, "not a PNG file (no IHDR header chunk)")
    width, height = struct.unpack(">II", data[16:24])
    if not (0 < width <= max_width and 0 < height <= max_height):
        raise BadDataError(path, f"PNG header says {width} x {height} pixels, beyond the {max_width} x {max_height} allowed")
    if not data.rstrip(b"\x00").endswith(IEND):
        raise BadDataError(path, "truncated PNG (no IEND chunk at the end)")
    with native_output() as said:  # libpng's own lines, folded into ours (after OpenCV's, if it raised)
        try:
            image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        except cv2.error as error:
            image = None
            said.append(error.err)
    if image is None:
        raise BadDataError(path, f"PNG could not be decoded ({folded(said) or 'corrupt or truncated data'})")
    if said:
        warn_data(path, f"decoded, but libpng said: {folded(said)}")
    return image
