"""Shared cleaning steps of the readers: timestamps, numbers, duplicates, order."""

from __future__ import annotations

import re
from typing import NamedTuple

import numpy as np
import pandas as pd

__all__ = [
    "ReadResult",
    "parse_timestamps",
    "epoch_unit",
    "check_tz",
    "to_float",
    "finish",
    "EPOCH_MAX_S",
    "EPOCH_UNITS",
    "GPX_ASSUMED_SPEED_MPS",
    "notes",
]

#: Largest epoch-seconds value accepted (2100-01-01): times outside 1970..2100 are dropped
#: and counted (``ts_out_of_years``), whatever their unit.
EPOCH_MAX_S = 4102444800.0

#: Speed at which times are synthesized along a GPX path without any ``<time>``: under the
#: matcher's speed bound, and slow enough that fixes up to 2.7 km apart stay within its
#: largest gap (180 s), so a sparse trace is not broken into one-fix segments.
GPX_ASSUMED_SPEED_MPS = 15.0

#: Epoch units, detected by magnitude: a number below the first bound is seconds, below the
#: second milliseconds, and so on (a millisecond value below 1e11 would be before 1973-03, a
#: second value above it after the year 5000, so the classes do not overlap in practice).
EPOCH_UNITS: tuple[tuple[str, float, float], ...] = (
    ("s", 1e11, 1.0),
    ("ms", 1e14, 1e3),
    ("us", 1e17, 1e6),
    ("ns", np.inf, 1e9),
)

# an explicit UTC offset after a time of day: ...T12:00:00Z, ...12:00+02:00, ...12:00-0500
_TZ_SUFFIX = re.compile(
    r"[Tt ]\d{1,2}(?::?\d{2}){0,2}(?:[.,]\d+)?\s*(?:[Zz]|[+-]\d{2}(?::?\d{2})?)$"
)


class ReadResult(NamedTuple):
    """A reader's output: the clean rows and the counts of what was dropped or repaired.

    Unpacks as ``df, counts = read_gps(path)``.
    """

    df: pd.DataFrame
    counts: dict[str, int]


def to_float(values: pd.Series) -> np.ndarray:
    """Numbers as float64; anything unparseable becomes NaN."""
    if pd.api.types.is_numeric_dtype(values.dtype) and not pd.api.types.is_bool_dtype(values.dtype):
        return values.to_numpy(dtype="float64", na_value=np.nan)
    return pd.to_numeric(values, errors="coerce").to_numpy(dtype="float64", na_value=np.nan)


def _unit_class(sec: np.ndarray) -> np.ndarray:
    bounds = np.array([b for _, b, _ in EPOCH_UNITS[:-1]])
    return np.searchsorted(bounds, sec, side="right")


def epoch_unit(sec: np.ndarray) -> tuple[str, float]:
    """The epoch unit of a column of numbers, by magnitude: ``("ms", 1e3)`` etc.

    Each positive finite value is classed by :data:`EPOCH_UNITS`; the most common class
    wins (ties go to the smaller unit, seconds first). No positive value: seconds.
    """
    v = sec[np.isfinite(sec) & (sec > 0)]
    if not len(v):
        return "s", 1.0
    votes = np.bincount(_unit_class(v), minlength=len(EPOCH_UNITS))
    name, _, scale = EPOCH_UNITS[int(np.argmax(votes))]
    return name, scale


def _epoch_to_ts(sec: np.ndarray, counts: dict[str, int]) -> tuple[np.ndarray, np.ndarray]:
    unit, scale = epoch_unit(sec)
    finite = np.isfinite(sec)
    # a value of another magnitude class than the column's is in another unit: dropped,
    # never read in the column's unit (seconds read as ms would land in January 1970)
    k = [name for name, _, _ in EPOCH_UNITS].index(unit)
    other = finite & (_unit_class(np.where(finite, sec, 0.0)) != k)
    if unit != "s":
        counts[f"epoch_{unit}"] = int((finite & ~other).sum())
        sec = sec / scale
    ok = finite & ~other & (sec >= 0) & (sec <= EPOCH_MAX_S)
    _count_rows(other, counts, "epoch_other_unit")
    _count_rows(finite & ~other & ~ok, counts, "ts_out_of_years")
    us = np.zeros(len(sec), dtype="int64")
    us[ok] = np.round(sec[ok] * 1e6).astype("int64")
    return us, ok


def _count_rows(mask: np.ndarray, counts: dict[str, int], key: str) -> None:
    """Count ``mask`` under ``key`` and its first 1-based row under ``key + "_row"``."""
    n = int(mask.sum())
    if n:
        first = int(np.flatnonzero(mask)[0]) + 1
        counts[key] = counts.get(key, 0) + n
        counts[key + "_row"] = min(counts.get(key + "_row", first), first)


_LO = np.datetime64(0, "us")
_HI = np.datetime64(int(EPOCH_MAX_S * 1e6), "us")


def _years_only(arr: np.ndarray, counts: dict[str, int]) -> np.ndarray:
    """NaT for times before 1970 or after 2100 (naive ``datetime64[us]``), counted."""
    valid = ~np.isnat(arr)
    out = valid & ((arr < _LO) | (arr > _HI))
    _count_rows(out, counts, "ts_out_of_years")
    arr = arr.copy()
    arr[out] = np.datetime64("NaT")
    return arr


def _localize(wall: pd.Series, tz: str) -> pd.Series:
    """Wall-clock times (naive) in ``tz`` -> UTC; DST gaps and unresolvable folds -> NaT."""
    try:
        local = wall.dt.tz_localize(tz, ambiguous="infer", nonexistent="NaT")
    except (ValueError, TypeError):  # a fold that the order cannot resolve
        local = wall.dt.tz_localize(tz, ambiguous="NaT", nonexistent="NaT")
    return local.dt.tz_convert("UTC").dt.tz_localize(None)


def check_tz(tz: str | None) -> str | None:
    """``tz`` if it names an IANA time zone (``Europe/Zurich``, ``UTC``), else InputError."""
    if tz is None:
        return None
    from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

    from mapfeat.errors import InputError

    try:
        ZoneInfo(str(tz))
    except (ZoneInfoNotFoundError, ValueError):
        raise InputError(
            f"unknown time zone {tz!r} (use an IANA name such as Europe/Zurich or UTC)"
        ) from None
    return str(tz)


def parse_timestamps(values: pd.Series, tz: str | None = None) -> tuple[pd.Series, dict[str, int]]:
    """Parse timestamps (ISO-8601 strings, epoch numbers, or datetimes) to UTC microseconds.

    A time without a UTC offset (ISO string or naive datetime) is counted (``naive_ts``)
    and read as wall-clock time in ``tz``, or as UTC when ``tz`` is ``None``. Epoch numbers
    are seconds, milliseconds, microseconds or nanoseconds, detected by magnitude
    (:func:`epoch_unit`; a unit other than seconds is counted as ``epoch_ms`` /
    ``epoch_us`` / ``epoch_ns``). Unparseable values, epoch numbers of another magnitude
    than the column's (``epoch_other_unit``) and times before 1970 or after 2100
    (``ts_out_of_years``) become NaT; the last two also count their first 1-based row
    (``epoch_other_unit_row``, ``ts_out_of_years_row``).

    Parameters
    ----------
    values
        The raw ``ts`` column.
    tz
        IANA zone of the times without an offset (``"Europe/Zurich"``); ``None``: UTC.

    Returns
    -------
    tuple of pandas.Series and dict
        ``datetime64[us, UTC]`` series (NaT where invalid, same index) and the counts
        (``naive_ts`` always, the others when they occur).
    """
    tz = check_tz(tz)
    n = len(values)
    index = values.index
    dtype = values.dtype
    counts: dict[str, int] = {"naive_ts": 0}
    if isinstance(dtype, pd.DatetimeTZDtype):
        arr = values.dt.tz_convert("UTC").dt.tz_localize(None).to_numpy(dtype="datetime64[us]")
    elif pd.api.types.is_datetime64_dtype(dtype):
        counts["naive_ts"] = int(values.notna().sum())
        wall = values.astype("datetime64[us]")
        arr = (wall if tz is None else _localize(wall, tz)).to_numpy(dtype="datetime64[us]")
    elif pd.api.types.is_numeric_dtype(dtype) and not pd.api.types.is_bool_dtype(dtype):
        us, ok = _epoch_to_ts(values.to_numpy(dtype="float64", na_value=np.nan), counts)
        arr = us.astype("datetime64[us]")
        arr[~ok] = np.datetime64("NaT")
        return _as_utc(arr, index), counts
    else:
        text = values.astype("string").str.strip()
        sec = pd.to_numeric(text, errors="coerce").to_numpy(dtype="float64", na_value=np.nan)
        is_num = ~np.isnan(sec)
        arr = np.full(n, np.datetime64("NaT"), dtype="datetime64[us]")
        if is_num.any():
            us, ok = _epoch_to_ts(np.where(is_num, sec, np.nan), counts)
            arr[ok] = us[ok].astype("datetime64[us]")
        rest = (~is_num) & text.notna().to_numpy()
        if rest.any():
            iso = text[rest]
            parsed = pd.to_datetime(iso, format="ISO8601", utc=True, errors="coerce")
            good = parsed.notna().to_numpy()
            has_tz = iso.str.contains(_TZ_SUFFIX).fillna(False).to_numpy(dtype=bool)
            naive = good & ~has_tz
            counts["naive_ts"] = int(naive.sum())
            wall = parsed.dt.tz_localize(None).astype("datetime64[us]")
            if tz is not None and naive.any():
                wall = wall.where(~naive, _localize(wall.where(naive), tz))
            arr[np.flatnonzero(rest)] = wall.to_numpy(dtype="datetime64[us]")
    return _as_utc(_years_only(arr, counts), index), counts


def _as_utc(arr: np.ndarray, index: pd.Index) -> pd.Series:
    return pd.Series(arr, index=index).dt.tz_localize("UTC")


def finish(
    df: pd.DataFrame,
    drop: np.ndarray,
    reasons: dict[str, np.ndarray],
    counts: dict[str, int],
) -> tuple[pd.DataFrame, dict[str, int]]:
    """Drop flagged rows, exact duplicates, and sort by ``ts`` (stable).

    Parameters
    ----------
    df
        Parsed rows (``ts`` first), same length as ``drop``.
    drop
        Rows to drop (bool).
    reasons
        Name -> bool mask; each dropped row is counted under the first reason it meets.
    counts
        Counts so far; ``rows_in``, the per-reason counts, ``duplicates``, ``unsorted``
        and ``rows_out`` are added.

    Returns
    -------
    tuple of pandas.DataFrame and dict
        The clean rows (fresh 0..n-1 index) and the counts.
    """
    counts = {"rows_in": len(df), **counts}
    taken = np.zeros(len(df), dtype=bool)
    for name, mask in reasons.items():
        counts[name] = int((mask & ~taken).sum())
        taken |= mask
    keep = df.loc[~drop].reset_index(drop=True)
    dup = keep.duplicated(keep="first").to_numpy()
    counts["duplicates"] = int(dup.sum())
    keep = keep.loc[~dup]
    ts = keep["ts"].to_numpy(dtype="datetime64[us]").view("int64")
    counts["unsorted"] = int((np.diff(ts) < 0).sum()) if len(ts) > 1 else 0
    if counts["unsorted"]:
        keep = keep.iloc[np.argsort(ts, kind="stable")]
    keep = keep.reset_index(drop=True)
    counts["rows_out"] = len(keep)
    return keep, counts


def first_bad(reasons: dict[str, np.ndarray], messages: dict[str, str]) -> str:
    """One-line cause of the first dropped row: ``"row 3: lat out of range"``."""
    best = None
    for name, mask in reasons.items():
        hit = np.flatnonzero(mask)
        if len(hit) and (best is None or hit[0] < best[0]):
            best = (int(hit[0]), messages.get(name, name))
    if best is None:
        return "no rows"
    return f"row {best[0] + 1}: {best[1]}"


_UNIT_NAMES = {"ms": "milliseconds", "us": "microseconds", "ns": "nanoseconds"}


def notes(counts: dict[str, int], where: str, tz: str | None = None) -> list[str]:
    """One-line notes on the assumptions and choices a reader made, from its counts.

    Parameters
    ----------
    counts
        A reader's counts.
    where
        The file (or drive and file) the notes name.
    tz
        The zone given for times without an offset (``None``: they were read as UTC).

    Returns
    -------
    list of str
        E.g. ``"gps.csv: epoch times read as milliseconds (by magnitude)"``; empty when the
        reader assumed nothing.
    """
    out = []
    for unit, name in _UNIT_NAMES.items():
        if counts.get(f"epoch_{unit}"):
            out.append(f"{where}: epoch times read as {name} (detected by magnitude)")
    n = counts.get("naive_ts", 0)
    if n and tz is None:
        out.append(
            f"{where}: {n} time(s) without a UTC offset read as UTC "
            "(give --tz ZONE if they are local time)"
        )
    elif n:
        out.append(f"{where}: {n} time(s) without a UTC offset read as {tz} local time")
    n = counts.get("ts_out_of_years", 0)
    if n:
        row = counts.get("ts_out_of_years_row", 0)
        out.append(f"{where}: row {row}: {n} time(s) before 1970 or after 2100 dropped")
    n = counts.get("epoch_other_unit", 0)
    if n:
        row = counts.get("epoch_other_unit_row", 0)
        out.append(f"{where}: row {row}: {n} epoch time(s) in another unit than the rest dropped")
    if counts.get("ts_synthesized"):
        out.append(
            f"{where}: no <time> in the GPX: times synthesized along the path at "
            f"{GPX_ASSUMED_SPEED_MPS:g} m/s (at least 1 s apart), so speeds and time steps "
            "are not measured"
        )
    if counts.get("image_absent"):
        out.append(
            f"{where}: {counts['image_absent']} frame(s) without image bytes kept as "
            "times only (image absent)"
        )
    return out
