"""Import any CSV drive log with a column map, units and a time zone (``mapfeat import csv``).

``--columns ts=Time,lat=Latitude,lon=Longitude,speed=Speed,steering=SteeringAngle`` names
the file's columns for mapfeat's fields (:data:`FIELDS`). Times are ISO-8601 (with or
without an offset) or epoch numbers in seconds, milliseconds, microseconds or nanoseconds
(detected by magnitude; the choice is printed). Times without a UTC offset need ``--tz``
(``--tz UTC`` if they really are UTC): a local time is never stored as UTC by accident.
A mapped speed needs ``--speed-unit``. The output is a drive folder of the ingest layout:
``gps.parquet`` (``ts`` in UTC, ``lat``, ``lon``, and ``speed_kmh``, ``heading_deg``,
``accuracy_m`` when mapped) and, when ``steering`` and ``speed`` are mapped,
``can.parquet``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from mapfeat.errors import InputError

__all__ = ["FIELDS", "SPEED_UNITS", "parse_columns", "import_csv"]

#: Fields a column map may name, and what each becomes.
FIELDS: dict[str, str] = {
    "ts": "time (ISO-8601 or epoch s/ms/us/ns)",
    "lat": "latitude, WGS84 degrees",
    "lon": "longitude, WGS84 degrees",
    "speed": "vehicle speed (unit from --speed-unit)",
    "heading": "course over ground, degrees clockwise from north",
    "accuracy": "horizontal accuracy, metres",
    "steering": "steering-wheel angle, degrees, left positive",
    "drive": "drive id per row (one drive folder per value)",
}
#: Speed unit -> factor to km/h.
SPEED_UNITS: dict[str, float] = {"kmh": 1.0, "mph": 1.609344, "mps": 3.6}
_REQUIRED = ("ts", "lat", "lon")
_UNIT_WORDS = {"s": "seconds", "ms": "milliseconds", "us": "microseconds", "ns": "nanoseconds"}


def parse_columns(spec: str) -> dict[str, str]:
    """``"ts=Time,lat=Latitude"`` -> ``{"ts": "Time", "lat": "Latitude"}``, checked."""
    out: dict[str, str] = {}
    for part in (spec or "").split(","):
        if not part.strip():
            continue
        field, sep, col = part.partition("=")
        field, col = field.strip(), col.strip()
        if not sep or not col:
            raise InputError(f"--columns: {part.strip()!r} is not FIELD=COLUMN")
        if field not in FIELDS:
            raise InputError(f"--columns: unknown field {field!r} (fields: {', '.join(FIELDS)})")
        if field in out:
            raise InputError(f"--columns: field {field!r} given twice")
        out[field] = col
    missing = [f for f in _REQUIRED if f not in out]
    if missing:
        raise InputError(f"--columns: missing {', '.join(missing)} (e.g. ts=Time,lat=Lat,lon=Lon)")
    return out


def _read(path: Path, sep: str) -> pd.DataFrame:
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        df = pd.read_csv(path, sep=sep, dtype=str, keep_default_na=True, skipinitialspace=True)
    except pd.errors.EmptyDataError:
        raise InputError(f"{path}: empty file") from None
    except (pd.errors.ParserError, UnicodeDecodeError, ValueError, OSError) as exc:
        raise InputError(f"{path}: unreadable: {' '.join(str(exc).split())}") from None
    df.columns = [str(c).strip() for c in df.columns]
    if df.empty:
        raise InputError(f"{path}: no rows")
    return df


def _times(raw: pd.Series, path: Path, col: str, tz: str | None) -> tuple[pd.Series, list[str]]:
    from mapfeat.io._clean import _TZ_SUFFIX, epoch_unit, parse_timestamps

    text = raw.astype("string").str.strip()
    num = pd.to_numeric(text, errors="coerce").to_numpy(dtype="float64", na_value=np.nan)
    notes = []
    if np.isfinite(num).sum() > 0.5 * text.notna().sum():
        unit, _ = epoch_unit(num)
        median = float(np.nanmedian(num))
        notes.append(
            f"{path.name}: {col} read as epoch {_UNIT_WORDS[unit]} "
            f"(detected by magnitude, median {median:.4g})"
        )
    ts, counts = parse_timestamps(raw, tz)
    if counts.get("naive_ts") and tz is None:
        has_tz = text.str.contains(_TZ_SUFFIX).fillna(True).to_numpy(dtype=bool)
        naive = ts.notna().to_numpy() & ~has_tz & ~np.isfinite(num)
        first = int(np.flatnonzero(naive)[0]) if naive.any() else 0
        raise InputError(
            f"{path}: row {first + 1}: time {str(raw.iloc[first])!r} has no UTC offset: "
            "give --tz ZONE (e.g. --tz Europe/Zurich, or --tz UTC if it is UTC)"
        )
    if counts.get("naive_ts"):
        notes.append(f"{path.name}: {counts['naive_ts']} local time(s) in {tz} converted to UTC")
    return ts, notes


def _number(df: pd.DataFrame, col: str) -> np.ndarray:
    return pd.to_numeric(df[col], errors="coerce").to_numpy(dtype="float64")


def import_csv(
    path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    columns: dict[str, str] | str,
    speed_unit: str | None = None,
    tz: str | None = None,
    drive_id: str | None = None,
    sep: str = ",",
    force: bool = False,
) -> dict:
    """Write a CSV drive log as drive folder(s) of the ingest layout.

    Parameters
    ----------
    path
        The CSV.
    out
        Source folder to write.
    columns
        Field -> CSV column (:func:`parse_columns` syntax or a dict); ``ts``, ``lat``,
        ``lon`` required.
    speed_unit
        ``"kmh"``, ``"mph"`` or ``"mps"``; required when ``speed`` is mapped.
    tz
        IANA zone of times without a UTC offset; required when there are such times.
    drive_id
        The drive id (default: the file name made safe); not with a ``drive`` column.
    sep
        Field separator.
    force
        Replace drive folders that exist.

    Returns
    -------
    dict
        ``drives`` (drive id -> rows per table) and ``notes`` (epoch unit, zone, rows
        dropped).
    """
    from mapfeat.io._clean import check_tz
    from mapfeat.io._srcwrite import write_drive
    from mapfeat.io.ids import safe_drive_id

    p = Path(path)
    cols = parse_columns(columns) if isinstance(columns, str) else dict(columns)
    tz = check_tz(tz)
    if "speed" in cols and speed_unit not in SPEED_UNITS:
        raise InputError(
            f"speed column {cols['speed']!r} needs --speed-unit ({'|'.join(SPEED_UNITS)})"
        )
    if "steering" in cols and "speed" not in cols:
        raise InputError("a steering column needs a speed column too (CAN rows hold both)")
    if "drive" in cols and drive_id:
        raise InputError("give either --drive-id or a drive= column, not both")
    df = _read(p, sep)
    missing = [c for c in cols.values() if c not in df.columns]
    if missing:
        raise InputError(
            f"{p}: no column(s) {', '.join(map(repr, missing))} (columns: {', '.join(df.columns)})"
        )
    ts, notes = _times(df[cols["ts"]], p, cols["ts"], tz)
    bad = ts.isna().to_numpy()
    if bad.all():
        raise InputError(f"{p}: row 1: unparseable time {str(df[cols['ts']].iloc[0])!r}")
    if bad.any():
        notes.append(
            f"{p.name}: row {int(np.flatnonzero(bad)[0]) + 1}: {int(bad.sum())} row(s) "
            "with a bad time dropped"
        )
    gps = pd.DataFrame({"ts": ts, "lat": _number(df, cols["lat"]), "lon": _number(df, cols["lon"])})
    if "speed" in cols:
        gps["speed_kmh"] = _number(df, cols["speed"]) * SPEED_UNITS[speed_unit]
        if speed_unit != "kmh":
            notes.append(f"{p.name}: speed in {speed_unit} converted to km/h")
    if "heading" in cols:
        gps["heading_deg"] = _number(df, cols["heading"])
    if "accuracy" in cols:
        gps["accuracy_m"] = _number(df, cols["accuracy"])
    if "drive" in cols:
        ids = df[cols["drive"]].fillna("").astype(str)
    else:
        ids = pd.Series(drive_id or safe_drive_id(p.stem), index=df.index)
    drives: dict[str, dict[str, int]] = {}
    keep = ~bad
    for name, idx in ids[keep].groupby(ids[keep], sort=False).groups.items():
        did = safe_drive_id(name) if "drive" in cols else name
        if did in drives:
            raise InputError(f"{p}: two drive values become drive id {did!r}")
        tables = {"gps": gps.loc[idx].reset_index(drop=True)}
        if "steering" in cols:
            tables["can"] = pd.DataFrame(
                {
                    "ts": gps.loc[idx, "ts"].to_numpy(),
                    "steering_deg": _number(df.loc[idx], cols["steering"]),
                    "speed_kmh": gps.loc[idx, "speed_kmh"].to_numpy(),
                }
            )
            tables["can"]["ts"] = tables["can"]["ts"].astype("datetime64[us, UTC]")
        write_drive(out, did, tables, force=force)
        drives[did] = {k: len(v) for k, v in tables.items()}
        if did != name:
            notes.append(f"drive {name!r} -> drive id {did!r}")
    return {"drives": drives, "notes": notes}
