"""Readers and writers of the sensor formats (docs/formats.md), and the polar/Cartesian conversion.

Real recordings and simulated ones go through these same functions.
"""

from keepoff_dagster.formats.audio import PIPELINE_SAMPLE_RATE, read_wav, wav_info, write_wav
from keepoff_dagster.formats.cartesian import metric_to_pixel, pixel_coordinates, polar_to_cartesian, scan_to_cartesian
from keepoff_dagster.formats.catalogue import discover_recordings
from keepoff_dagster.formats.errors import BadDataError
from keepoff_dagster.formats.files import atomic_path
from keepoff_dagster.formats.masks import NOT_ROUTE, ROUTE, UNKNOWN, read_mask, write_mask
from keepoff_dagster.formats.radar import (
    ENCODER_SIZE,
    RadarScan,
    decode_scan,
    encode_scan,
    read_radar_timestamps,
    read_scan,
    write_radar_timestamps,
    write_scan,
)
from keepoff_dagster.formats.sequence import (
    TERRAINS,
    Extrinsics,
    GeodeticOrigin,
    Microphone,
    RadarConfig,
    Sequence,
    SequenceConfig,
    read_sequence_config,
    write_sequence_config,
)
from keepoff_dagster.formats.tables import GPS_COLUMNS, VO_COLUMNS, read_gps, read_vo, write_gps, write_vo

__all__ = [
    "ENCODER_SIZE",
    "GPS_COLUMNS",
    "NOT_ROUTE",
    "PIPELINE_SAMPLE_RATE",
    "ROUTE",
    "TERRAINS",
    "UNKNOWN",
    "VO_COLUMNS",
    "BadDataError",
    "Extrinsics",
    "GeodeticOrigin",
    "Microphone",
    "RadarConfig",
    "RadarScan",
    "Sequence",
    "SequenceConfig",
    "atomic_path",
    "decode_scan",
    "discover_recordings",
    "encode_scan",
    "metric_to_pixel",
    "pixel_coordinates",
    "polar_to_cartesian",
    "read_gps",
    "read_mask",
    "read_radar_timestamps",
    "read_scan",
    "read_sequence_config",
    "read_vo",
    "read_wav",
    "scan_to_cartesian",
    "wav_info",
    "write_gps",
    "write_mask",
    "write_radar_timestamps",
    "write_scan",
    "write_sequence_config",
    "write_vo",
    "write_wav",
]
