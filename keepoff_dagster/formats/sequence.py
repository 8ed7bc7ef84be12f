"""A recording sequence on disk (docs/formats.md section 1): typed `sequence.json` and a lazy folder view."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, get_args

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from keepoff_dagster.formats.audio import PIPELINE_SAMPLE_RATE, read_wav
from keepoff_dagster.formats.errors import BadDataError
from keepoff_dagster.formats.files import open_source, source, write_text_atomic
from keepoff_dagster.formats.masks import read_mask
from keepoff_dagster.formats.radar import RadarScan, read_radar_timestamps, read_scan
from keepoff_dagster.formats.tables import read_gps, read_vo

if TYPE_CHECKING:  # pandas is imported where a table is read or written: with pyarrow, 80 MiB and 0.4 s a process
    import pandas as pd

EARTH_RADIUS_M = 6_371_000.0
MAX_FIX_DISTANCE_M = 50_000.0  # a park drive stays within a few km of its origin; 50 km leaves room for any drive

Terrain = Literal["grass", "gravel", "asphalt"]  # the terrains, in the order of their codes
RangeMode = Literal["short", "long"]  # the radar's two configurations (docs/simulated_park.md): range resolution and reach
RANGE_MODES: tuple[str, ...] = get_args(RangeMode)
TERRAINS: tuple[str, ...] = get_args(Terrain)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Extrinsics(_Strict):
    """A sensor's pose in the vehicle frame: x forward, y right, z down (metres), yaw (radians)."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    yaw: float = 0.0


class RadarConfig(_Strict):
    """The scanning radar: what the PNG cannot say about itself."""

    model: str = "Navtech CTS350-X"
    range_mode: RangeMode = "short"
    num_azimuths: int = Field(gt=0, description="rows of every scan PNG: no default, a wrong one blames every scan")
    num_bins: int = Field(gt=0, description="power columns of every scan PNG: no default, a wrong one blames every scan")
    range_resolution_m: float = Field(gt=0, description="metres a range bin: no default, a wrong one scales every map")
    rotation_hz: float = Field(4.0, gt=0)
    beam_width_deg: float = Field(1.8, gt=0)
    mount: Extrinsics = Extrinsics(z=-0.8)


class Microphone(_Strict):
    """A wheel microphone: its WAV channel and where it sits on the vehicle."""

    name: str
    channel: int = Field(ge=0)
    mount: Extrinsics


class GeodeticOrigin(_Strict):
    """The WGS84 point that local metric coordinates (east, north) are measured from."""

    latitude: float = Field(ge=-90, le=90)
    longitude: float = Field(ge=-180, le=180)
    altitude: float


class SequenceConfig(_Strict):
    """Contents of `sequence.json`: radar config, microphones and extrinsics, origin, provenance.

    The radar's range resolution, the origin and the microphones have no defaults: a silent
    default (the Oxford 0.0438 m, an Oxford origin) would give confident wrong maps and labels.
    """

    sequence_id: str = Field(min_length=1)
    radar: RadarConfig
    microphones: tuple[Microphone, ...] = Field(min_length=1)
    audio_sample_rate: int = Field(PIPELINE_SAMPLE_RATE, gt=0)
    wheel_width_m: float = Field(0.25, gt=0)
    vehicle_length_m: float = Field(0.99, gt=0)
    vehicle_width_m: float = Field(0.67, gt=0)
    gps_antenna: Extrinsics = Extrinsics()
    camera: Extrinsics = Extrinsics(x=0.4, z=-0.5)
    origin: GeodeticOrigin
    provenance: dict[str, Any] = Field(default_factory=dict)


def read_sequence_config(path: str | os.PathLike[str]) -> SequenceConfig:
    """Read and validate `sequence.json`; BadDataError names the file and the offending fields."""
    try:
        raw = json.loads(source(path).read_text())
    except FileNotFoundError as error:
        raise BadDataError(path, "sequence.json is missing") from error
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise BadDataError(path, f"not valid JSON: {error}") from error
    try:
        return SequenceConfig.model_validate(raw)
    except ValidationError as error:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or '<root>'}: {e['msg']}" for e in error.errors())
        raise BadDataError(path, f"invalid sequence config: {problems}") from error


def write_sequence_config(path: str | os.PathLike[str], config: SequenceConfig) -> None:
    """Write `sequence.json` atomically (stable key order, so the same config gives the same bytes)."""
    write_text_atomic(path, json.dumps(config.model_dump(mode="json"), indent=2, sort_keys=True) + "\n")


class Sequence:
    """One drive on disk. Cheap to open: scans, GPS, VO and audio are read only when asked for."""

    def __init__(self, root: str | os.PathLike[str], config: SequenceConfig | None = None) -> None:
        self.root = source(root)  # a local folder, or one on the lake's object store, read a file at a time
        if not self.root.is_dir():
            raise BadDataError(self.root, "sequence folder does not exist")
        self.config = config if config is not None else read_sequence_config(self.root / "sequence.json")

    @property
    def sequence_id(self) -> str:
        return self.config.sequence_id

    @cached_property
    def scan_timestamps(self) -> np.ndarray:
        """Scan timestamps (us) from `radar.timestamps`, or from the PNG names when it is absent.

        A listing and a radar/ folder that disagree are an error: silently using the listed
        scans would drop the others, and a listed scan without its PNG fails later.
        """
        listing = self.root / "radar.timestamps"
        names = sorted(int(p.stem) for p in (self.root / "radar").glob("*.png") if p.stem.isdigit())
        if not listing.exists():
            return np.asarray(names, dtype=np.int64)
        listed = read_radar_timestamps(listing)[0]
        unlisted = sorted(set(names) - set(listed.tolist()))
        missing = sorted(set(listed.tolist()) - set(names))
        if unlisted or missing:
            problems = [f"{len(unlisted)} PNGs of radar/ are not listed (first {unlisted[0]})"] if unlisted else []
            problems += [f"{len(missing)} listed scans have no PNG (first {missing[0]})"] if missing else []
            raise BadDataError(listing, f"lists {len(listed)} scans, radar/ holds {len(names)} PNGs: {'; '.join(problems)}")
        return listed

    def scan_path(self, timestamp_us: int) -> Path:
        return self.root / "radar" / f"{int(timestamp_us)}.png"

    def read_scan(self, timestamp_us: int) -> RadarScan:
        """Read one scan, checking its size against sequence.json and its name against row 0."""
        radar = self.config.radar
        path = self.scan_path(timestamp_us)
        scan = read_scan(path, num_azimuths=radar.num_azimuths, num_bins=radar.num_bins)
        if scan.timestamp_us != int(timestamp_us):
            raise BadDataError(
                path, f"row 0 timestamp {scan.timestamp_us} differs from the file name", row=0, column="0-7 (timestamp)"
            )
        return scan

    def iter_scans(self) -> Iterator[RadarScan]:
        """Scans in time order, one at a time."""
        for timestamp in self.scan_timestamps:
            yield self.read_scan(int(timestamp))

    def gps(self) -> pd.DataFrame:
        """The GPS fixes, each within `MAX_FIX_DISTANCE_M` of sequence.json's origin (else a wrong origin or file)."""
        path = self.root / "gps" / "gps.csv"
        frame = read_gps(path)
        origin = self.config.origin
        north = np.radians(frame["latitude"].to_numpy() - origin.latitude) * EARTH_RADIUS_M
        east = np.radians(frame["longitude"].to_numpy() - origin.longitude) * EARTH_RADIUS_M * np.cos(np.radians(origin.latitude))
        distance = np.hypot(north, east)
        if np.any(distance > MAX_FIX_DISTANCE_M):
            row = int(np.argmax(distance > MAX_FIX_DISTANCE_M))
            raise BadDataError(
                path,
                f"fix at {frame['latitude'][row]:.6f}, {frame['longitude'][row]:.6f} is {distance[row] / 1000:.1f} km from "
                f"sequence.json's origin ({origin.latitude}, {origin.longitude}); a drive's fixes lie within "
                f"{MAX_FIX_DISTANCE_M / 1000:g} km of it (a wrong origin, or another drive's file)",
                row=row + 2,
                column="latitude",
            )
        return frame

    def vo(self) -> pd.DataFrame:
        return read_vo(self.root / "vo" / "vo.csv")

    @property
    def audio_paths(self) -> list[Path]:
        """Wheel-microphone WAVs, named by their first sample's timestamp (us), in time order."""
        paths = [p for p in (self.root / "audio").glob("*.wav") if p.stem.isdigit()]
        return sorted(paths, key=lambda p: int(p.stem))

    def read_audio(self, path: Path) -> tuple[np.ndarray, int]:
        channels = len(self.config.microphones)
        return read_wav(path, sample_rate=self.config.audio_sample_rate, channels=channels, min_rate=PIPELINE_SAMPLE_RATE)

    @property
    def has_ground_truth(self) -> bool:
        return self.truth_path().is_dir()

    def truth_path(self, *parts: str) -> Path:
        """A path under `ground_truth/` (simulator truth, read only by evaluation and label-quality figures)."""
        return self.root.joinpath("ground_truth", *parts)

    def true_mask_path(self, timestamp_us: int) -> Path:
        return self.truth_path("masks", f"{int(timestamp_us)}.png")

    def true_poses(self) -> pd.DataFrame:
        """Simulator truth: timestamp, x, y, yaw (east, north of the origin; yaw CCW from east)."""
        return _read_truth_csv(self.truth_path("poses.csv"), ("timestamp", "x", "y", "yaw"))

    def true_terrain(self) -> pd.DataFrame:
        """Simulator truth: the terrain under each wheel at every GPS timestamp."""
        frame = _read_truth_csv(self.truth_path("terrain.csv"), ("timestamp", "terrain_left", "terrain_right"))
        for column in ("terrain_left", "terrain_right"):
            bad = ~frame[column].isin(TERRAINS)
            if bad.any():
                row = int(np.argmax(bad.to_numpy()))
                raise BadDataError(
                    self.truth_path("terrain.csv"),
                    f"unknown terrain {frame[column].iloc[row]!r}",
                    row=row + 2,
                    column=column,
                )
        return frame

    def true_mask(self, timestamp_us: int) -> np.ndarray:
        """The "hand-labelled" route mask of one scan (docs/formats.md section 5)."""
        return read_mask(self.true_mask_path(timestamp_us))


def _read_truth_csv(path: Path, columns: tuple[str, ...]) -> pd.DataFrame:
    import pandas as pd  # lazily: see the module's imports

    try:
        with open_source(path) as file:
            frame = pd.read_csv(file)
    except (OSError, pd.errors.EmptyDataError, pd.errors.ParserError) as error:
        raise BadDataError(path, f"cannot read ground truth: {error}") from error
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise BadDataError(path, f"missing columns {missing}")
    return frame.loc[:, list(columns)]
