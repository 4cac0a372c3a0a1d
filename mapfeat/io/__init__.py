"""Readers that turn a user's drive-log files into clean columns (the ingest layout, docs/store.md).

``read_gps`` (CSV, GPX, Parquet), ``read_can`` (CSV, Parquet) and ``read_frames``
(``frames/`` folder or ``frames.parquet``) each return ``(df, counts)``: the clean rows
(``ts`` as ``datetime64[us, UTC]``, sorted, exact duplicates dropped) and the counts of what
was dropped or repaired; :func:`notes` turns those counts into one-line notes on what was
assumed (epoch unit, time zone, synthesized times). Both ``mapfeat ingest`` and
``mapfeat match --gps`` use them. ``mapfeat import`` (comma2k19, Drive360, any CSV) writes
the ingest layout and ``mapfeat export`` writes Drive360 CSV, GeoJSON and GPX.
"""

from __future__ import annotations

from mapfeat.io._clean import (
    EPOCH_MAX_S,
    GPX_ASSUMED_SPEED_MPS,
    ReadResult,
    check_tz,
    epoch_unit,
    notes,
    parse_timestamps,
)
from mapfeat.io.ids import safe_drive_id
from mapfeat.io.readers import (
    GPS_OPTIONAL,
    IMAGE_SUFFIXES,
    SPEED_RANGE_KMH,
    STEERING_RANGE_DEG,
    read_can,
    read_frames,
    read_gps,
)

__all__ = [
    "read_gps",
    "read_can",
    "read_frames",
    "ReadResult",
    "parse_timestamps",
    "GPS_OPTIONAL",
    "SPEED_RANGE_KMH",
    "STEERING_RANGE_DEG",
    "IMAGE_SUFFIXES",
    "EPOCH_MAX_S",
    "GPX_ASSUMED_SPEED_MPS",
    "epoch_unit",
    "check_tz",
    "notes",
    "safe_drive_id",
]
