"""WGS84 <-> a local metric frame (east, north) around a sequence's origin, and UTM, with pyproj.

The local frame is a transverse Mercator projection centred on the origin (scale 1): over a
park of a few hundred metres its distortion is far below GPS noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from pyproj import Transformer


@dataclass(frozen=True)
class LocalFrame:
    """Metres east and north of a geodetic origin."""

    latitude: float
    longitude: float
    altitude: float = 0.0

    @cached_property
    def _to_local(self) -> Transformer:
        proj = f"+proj=tmerc +lat_0={self.latitude} +lon_0={self.longitude} +k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m"
        return Transformer.from_crs("EPSG:4326", proj, always_xy=True)

    @cached_property
    def utm_zone(self) -> tuple[int, str]:
        """UTM zone number and latitude band letter of the origin (e.g. 30, 'U' for Oxford)."""
        number = int((self.longitude + 180) // 6) + 1
        bands = "CDEFGHJKLMNPQRSTUVWXX"
        return number, bands[int((self.latitude + 80) // 8)]

    @cached_property
    def _to_utm(self) -> Transformer:
        number, _ = self.utm_zone
        epsg = (32600 if self.latitude >= 0 else 32700) + number
        return Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True)

    def to_local(self, latitude: np.ndarray, longitude: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(east, north) metres of WGS84 points."""
        east, north = self._to_local.transform(np.asarray(longitude), np.asarray(latitude))
        return np.asarray(east), np.asarray(north)

    def to_geodetic(self, east: np.ndarray, north: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(latitude, longitude) degrees of local points."""
        lon, lat = self._to_local.transform(np.asarray(east), np.asarray(north), direction="INVERSE")
        return np.asarray(lat), np.asarray(lon)

    def to_utm(self, latitude: np.ndarray, longitude: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
        """(northing, easting, zone such as '30U') of WGS84 points."""
        easting, northing = self._to_utm.transform(np.asarray(longitude), np.asarray(latitude))
        number, band = self.utm_zone
        return np.asarray(northing), np.asarray(easting), f"{number}{band}"
