"""The error hierarchy of mapfeat.

Every error a user can cause is a :class:`MapfeatError`; bad input is additionally a
``ValueError`` so that callers can catch it the ordinary way. The CLI turns any
``MapfeatError`` into one line on stderr and a non-zero exit, without a traceback.
Messages name the file, row or drive and the cause, e.g.
``"drives/0042/gps.csv: row 17: lat 123.4 out of range [-90, 90]"``.
"""

from __future__ import annotations

__all__ = [
    "MapfeatError",
    "InputError",
    "OSMFileError",
    "EdgesFileError",
    "EmptyGraphError",
    "TraceFileError",
    "DriveLogError",
    "StoreError",
    "SchemaError",
    "ConfigError",
    "QueryError",
    "MatchError",
    "ExtractError",
    "EngineError",
    "NotBuiltError",
    "OutputDirError",
    "CheckpointError",
    "SimulationError",
    "OffMapError",
    "TraceSpeedError",
]


class MapfeatError(Exception):
    """Base of every error mapfeat raises on purpose."""


class InputError(MapfeatError, ValueError):
    """Bad input: a file, row, argument or drive that cannot be used."""


class OSMFileError(InputError):
    """An OpenStreetMap file is missing, truncated, not OSM, or unsafe (DOCTYPE/entities)."""


class EdgesFileError(InputError):
    """An external edges file (GeoParquet/GeoJSON) lacks columns or has bad geometry."""


class EmptyGraphError(InputError):
    """The input holds no drivable road, so no graph can be built or used."""


class TraceFileError(InputError):
    """A GPS trace file (CSV, GPX, Parquet) cannot be read or has no usable fix."""


class DriveLogError(InputError):
    """A drive folder of the ingest layout is unusable (missing or invalid logs)."""


class StoreError(MapfeatError):
    """The feature store is missing, read-only, or inconsistent."""


class SchemaError(StoreError, ValueError):
    """A table does not match its checked-in Arrow schema (or a newer schema version)."""


class ConfigError(InputError):
    """A job configuration has unknown keys, bad values, or impossible shapes."""


class QueryError(InputError):
    """User SQL failed (syntax, unknown column, write attempt)."""


class MatchError(MapfeatError):
    """Map matching could not produce a result for a trace."""


class ExtractError(MapfeatError):
    """Feature extraction could not produce a result for a drive."""


class EngineError(MapfeatError):
    """A batch engine (local pool or Ray) is unavailable or failed as a whole."""


class NotBuiltError(MapfeatError):
    """A CLI verb or option that the project does not implement yet."""


class OutputDirError(InputError):
    """An output folder that mapfeat may not write or replace (not provably its own)."""


class CheckpointError(InputError):
    """A run folder's checkpoint or normalisation file is unreadable, unsafe or mismatched."""


class SimulationError(MapfeatError):
    """The simulator could not produce a usable drive (e.g. after every re-draw)."""


class OffMapError(MatchError):
    """A trace has no fix near the road graph (outside its extent, or no road in reach)."""


class TraceSpeedError(MatchError, InputError):
    """A trace moves faster than any car: wrong time unit, or not a drive."""
