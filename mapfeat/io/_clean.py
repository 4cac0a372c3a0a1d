"""Shared cleaning steps of the readers: timestamps, numbers, duplicates, order."""

from __future__ import annotations

import re
from typing import NamedTuple

import numpy as np
import pandas as pd

__all__ = ["ReadResult", "parse_timestamps", "to_float", "finish", "EPOCH_MAX_S"]

#: Largest epoch-seconds value accepted (2100-01-01); larger numbers are most likely
#: milliseconds or microseconds and are rejected rather than guessed.
EPOCH_MAX_S = 4102444800.0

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


def _epoch_to_ts(sec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ok = np.isfinite(sec) & (sec >= 0) & (sec <= EPOCH_MAX_S)
    us = np.zeros(len(sec), dtype="int64")
    us[ok] = np.round(sec[ok] * 1e6).astype("int64")
    return us, ok


def parse_timestamps(values: pd.Series) -> tuple[pd.Series, dict[str, int]]:
    """Parse timestamps (ISO-8601 strings, epoch seconds, or datetimes) to UTC microseconds.

    A timezone-less ISO string or naive datetime is taken as UTC and counted
    (``naive_ts``). Unparseable values, and epoch values outside 1970..2100, become NaT.

    Parameters
    ----------
    values
        The raw ``ts`` column.

    Returns
    -------
    tuple of pandas.Series and dict
        ``datetime64[us, UTC]`` series (NaT where invalid, same index) and
        ``{"naive_ts": n}``.
    """
    n = len(values)
    index = values.index
    dtype = values.dtype
    naive = 0
    if isinstance(dtype, pd.DatetimeTZDtype):
        out = values.dt.tz_convert("UTC").astype("datetime64[us, UTC]")
    elif pd.api.types.is_datetime64_dtype(dtype):
        naive = int(values.notna().sum())
        out = values.dt.tz_localize("UTC").astype("datetime64[us, UTC]")
    elif pd.api.types.is_numeric_dtype(dtype) and not pd.api.types.is_bool_dtype(dtype):
        us, ok = _epoch_to_ts(values.to_numpy(dtype="float64", na_value=np.nan))
        arr = us.astype("datetime64[us]")
        arr[~ok] = np.datetime64("NaT")
        out = pd.Series(arr, index=index).dt.tz_localize("UTC")
    else:
        text = values.astype("string").str.strip()
        sec = pd.to_numeric(text, errors="coerce").to_numpy(dtype="float64", na_value=np.nan)
        is_num = ~np.isnan(sec)
        us, ok = _epoch_to_ts(sec)
        arr = np.full(n, np.datetime64("NaT"), dtype="datetime64[us]")
        arr[ok] = us[ok].astype("datetime64[us]")
        rest = (~is_num) & text.notna().to_numpy()
        if rest.any():
            iso = text[rest]
            parsed = pd.to_datetime(iso, format="ISO8601", utc=True, errors="coerce")
            good = parsed.notna().to_numpy()
            has_tz = iso.str.contains(_TZ_SUFFIX).fillna(False).to_numpy(dtype=bool)
            naive = int((good & ~has_tz).sum())
            idx = np.flatnonzero(rest)
            arr[idx] = parsed.dt.tz_localize(None).to_numpy(dtype="datetime64[us]")
        out = pd.Series(arr, index=index).dt.tz_localize("UTC")
    return out, {"naive_ts": naive}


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
