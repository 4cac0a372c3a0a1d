"""Readers that turn a user's drive-log files into clean columns (the ingest layout, docs/store.md).

``read_gps`` (CSV, GPX, Parquet), ``read_can`` (CSV, Parquet) and ``read_frames``
(``frames/`` folder or ``frames.parquet``) each return ``(df, counts)``: the clean rows
(``ts`` as ``datetime64[us, UTC]``, sorted, exact duplicates dropped) and the counts of what
was dropped or repaired. Both ``mapfeat ingest`` and ``mapfeat match --gps`` use them.
"""

from __future__ import annotations

from mapfeat.io._clean import EPOCH_MAX_S, ReadResult, parse_timestamps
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
]
