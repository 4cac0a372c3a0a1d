"""Drive360 CSV in and out: ``mapfeat import drive360`` and ``mapfeat export --format drive360``.

A Drive360 CSV has one row per 0.1 s step, grouped by ``chapter``, with the front camera
image path (``cameraFront``), the CAN steering angle (``canSteering``, deg) and speed
(``canSpeed``, km/h), the HERE map-matched position (``hereMmLatitude``,
``hereMmLongitude``) and HERE map features (``here*``). It carries no clock: rows are
10 Hz steps, and the importer gives them times from a start instant (or reads a ``ts``
column, which ``mapfeat export`` writes).

The HERE features map onto mapfeat's feature columns (:data:`DRIVE360_FEATURES`); they are
imported as a *reference* feature version (``reference/drive360.parquet`` in the drive
folder, ``features/drive360/`` in the store after ``ingest``), never mixed with the
features mapfeat computes (``features/v2/``). The values are taken as they are: HERE's
definitions (sign of headings, curvature estimate) may differ from mapfeat's.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pandas as pd

from mapfeat.errors import InputError

__all__ = [
    "DRIVE360_FEATURES",
    "DRIVE360_EXTRA",
    "DRIVE360_REQUIRED",
    "REFERENCE_NAME",
    "DEFAULT_START",
    "read_drive360",
    "import_drive360",
    "drive360_frame",
    "parse_heading_list",
]

#: Drive360 column -> mapfeat feature column (the paper's 15 features, HERE's names).
DRIVE360_FEATURES: dict[str, str] = {
    "hereIntersection": "dist_intersection_m",
    "hereSignal": "dist_traffic_light_m",
    "herePedestrian": "dist_pedestrian_crossing_m",
    "hereYield": "dist_yield_sign_m",
    "hereSpeedLimit": "speed_limit_kmh",
    "hereFreeFlowSpeed": "free_flow_speed_kmh",
    "hereCurvature": "curvature_1pm",
    "hereTurnNumber": "turn_number",
    "hereSegmentExitHeading": "our_road_heading_deg",
    "hereSegmentOthersHeading": "other_roads_heading_deg",
    "here1mHeading": "future_heading_1m_deg",
    "here5mHeading": "future_heading_5m_deg",
    "here10mHeading": "future_heading_10m_deg",
    "here20mHeading": "future_heading_20m_deg",
    "here50mHeading": "future_heading_50m_deg",
}
#: Further HERE columns without a mapfeat counterpart, kept under their own names.
DRIVE360_EXTRA: tuple[str, ...] = (
    "hereSpeedLimit_2",
    "hereMmIntersection",
    "hereSegmentEntryHeading",
    "hereCurrentHeading",
)
#: Columns an imported CSV must have.
DRIVE360_REQUIRED: tuple[str, ...] = (
    "chapter",
    "cameraFront",
    "canSteering",
    "canSpeed",
    "hereMmLatitude",
    "hereMmLongitude",
)
#: Name of the reference feature version the HERE features land in.
REFERENCE_NAME = "drive360"
#: Time of a chapter's first row when the CSV has no ``ts`` column.
DEFAULT_START = "2000-01-01T00:00:00Z"
_STEP_US = 100_000  # 10 Hz
_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def parse_heading_list(value: object) -> list[float] | None:
    """A list of headings from a CSV cell: ``"[-90.0, 90.0]"``, ``"[ -90.  90.]"``, ``"-90;90"``.

    NULL/NaN → ``None``; ``"[]"`` → ``[]``; a list or array → floats.
    """
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return None
    if isinstance(value, list | tuple | np.ndarray):
        return [float(v) for v in value]
    text = str(value).strip()
    if not text or text.lower() in ("nan", "none", "null"):
        return None
    return [float(x) for x in _NUMBER.findall(text)]


def _heading_text(value: object) -> str:
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return ""
    return "[" + ", ".join(repr(float(v)) for v in value) + "]"


def read_drive360(path: str | os.PathLike[str]) -> pd.DataFrame:
    """Read a Drive360 CSV (``chapter`` as text), checking the required columns."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    try:
        df = pd.read_csv(
            p, dtype={"chapter": str, "cameraFront": str}, low_memory=False, skipinitialspace=True
        )
    except pd.errors.EmptyDataError:
        raise InputError(f"{p}: empty file") from None
    except (pd.errors.ParserError, UnicodeDecodeError, ValueError, OSError) as exc:
        raise InputError(f"{p}: unreadable: {' '.join(str(exc).split())}") from None
    df.columns = [str(c).strip() for c in df.columns]
    missing = [c for c in DRIVE360_REQUIRED if c not in df.columns]
    if missing:
        raise InputError(f"{p}: not a Drive360 CSV: missing column(s) {', '.join(missing)}")
    if df.empty:
        raise InputError(f"{p}: no rows")
    bad = df["chapter"].isna().to_numpy()
    if bad.any():
        raise InputError(f"{p}: row {int(np.flatnonzero(bad)[0]) + 1}: empty chapter")
    return df


def _times(df: pd.DataFrame, path: Path, start: str) -> tuple[pd.Series, str]:
    from mapfeat.io._clean import parse_timestamps

    if "ts" in df.columns:
        ts, counts = parse_timestamps(df["ts"])
        bad = ts.isna().to_numpy()
        if bad.any():
            raise InputError(f"{path}: row {int(np.flatnonzero(bad)[0]) + 1}: bad ts")
        how = "times from its ts column"
        if counts.get("naive_ts"):
            how += " (without offset: UTC)"
        return ts, how
    t0, _ = parse_timestamps(pd.Series([start]))
    if t0.isna().iloc[0]:
        raise InputError(f"bad --start {start!r} (use ISO-8601 with a zone, e.g. {DEFAULT_START})")
    step = df.groupby("chapter", sort=False).cumcount().to_numpy(dtype="int64")
    us = t0.iloc[0].value // 1000 + step * _STEP_US
    ts = pd.Series(pd.to_datetime(us, unit="us", utc=True), index=df.index)
    return ts.astype("datetime64[us, UTC]"), (
        f"no ts column: each chapter's rows are 0.1 s steps from {start} (Drive360 has no clock)"
    )


def _num(df: pd.DataFrame, col: str) -> np.ndarray:
    return pd.to_numeric(df[col], errors="coerce").to_numpy(dtype="float64")


def _image(root: Path | None, rel: object) -> bytes | None:
    if root is None or not isinstance(rel, str) or not rel:
        return None
    f = root / rel
    try:
        return f.read_bytes() if f.is_file() else None
    except OSError:
        return None


def _reference(df: pd.DataFrame) -> pd.DataFrame:
    ref = pd.DataFrame(
        {"ts": df["ts"], "lat": _num(df, "hereMmLatitude"), "lon": _num(df, "hereMmLongitude")}
    )
    for here, ours in DRIVE360_FEATURES.items():
        if here not in df.columns:
            continue
        if ours == "other_roads_heading_deg":
            ref[ours] = pd.Series([parse_heading_list(v) for v in df[here]], dtype=object).values
        elif ours == "turn_number":
            ref[ours] = pd.array(np.round(_num(df, here)), dtype="Int32")
        else:
            ref[ours] = _num(df, here)
    for extra in DRIVE360_EXTRA:
        if extra in df.columns:
            ref[extra] = _num(df, extra)
    return ref


def import_drive360(
    path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    images: str | os.PathLike[str] | None = None,
    start: str = DEFAULT_START,
    prefix: str = "",
    force: bool = False,
) -> dict:
    """Write every chapter of a Drive360 CSV as a drive of the ingest layout.

    Per chapter, ``OUT/drives/<prefix><chapter>/`` gets ``gps.parquet`` (the HERE
    map-matched position, ``canSpeed``), ``can.parquet`` (``canSteering``, ``canSpeed``),
    ``frames.parquet`` (``cameraFront`` as ``path``; the image bytes when ``images`` holds
    the file) and ``reference/drive360.parquet`` (the HERE features under mapfeat's column
    names, :data:`DRIVE360_FEATURES`, plus :data:`DRIVE360_EXTRA`).

    Parameters
    ----------
    path
        The CSV.
    out
        Source folder to write.
    images
        Folder the ``cameraFront`` paths are relative to (default: no image bytes, the
        paths are kept).
    start
        Time of each chapter's first row when the CSV has no ``ts`` column.
    prefix
        Put before each chapter to make its drive id.
    force
        Replace drive folders that exist.

    Returns
    -------
    dict
        ``drives`` (drive id -> rows per table) and ``notes``.
    """
    from mapfeat.io._srcwrite import write_drive
    from mapfeat.io.ids import safe_drive_id

    p = Path(path)
    df = read_drive360(p)
    df["ts"], how = _times(df, p, start)
    root = Path(images) if images is not None else None
    notes = [f"{p.name}: {how}"]
    drives: dict[str, dict[str, int]] = {}
    for chapter, rows in df.groupby("chapter", sort=False):
        did = safe_drive_id(f"{prefix}{chapter}")
        if did in drives:
            raise InputError(f"{p}: chapters {chapter!r} and another both become drive {did!r}")
        speed = _num(rows, "canSpeed")
        tables = {
            "gps": pd.DataFrame(
                {
                    "ts": rows["ts"],
                    "lat": _num(rows, "hereMmLatitude"),
                    "lon": _num(rows, "hereMmLongitude"),
                    "speed_kmh": speed,
                }
            ),
            "can": pd.DataFrame(
                {"ts": rows["ts"], "steering_deg": _num(rows, "canSteering"), "speed_kmh": speed}
            ),
            "frames": pd.DataFrame(
                {
                    "ts": rows["ts"],
                    "camera": "front",
                    "image": pd.Series(
                        [_image(root, r) for r in rows["cameraFront"]], dtype=object
                    ).values,
                    "path": rows["cameraFront"]
                    .astype(object)
                    .where(rows["cameraFront"].notna(), None),
                }
            ),
            f"reference/{REFERENCE_NAME}": _reference(rows),
        }
        write_drive(out, did, tables, force=force)
        drives[did] = {k: len(v) for k, v in tables.items()}
        if did != str(chapter):
            notes.append(f"chapter {chapter!r} -> drive {did!r}")
    if root is None:
        notes.append("no --images folder: frames keep their cameraFront paths, without bytes")
    return {"drives": drives, "notes": notes}


def drive360_frame(
    features: pd.DataFrame,
    drive_id: str,
    *,
    can: pd.DataFrame | None = None,
    position: pd.DataFrame | None = None,
    frames: pd.DataFrame | None = None,
) -> pd.DataFrame:
    """A drive's features as Drive360 rows (one per 0.1 s step), for export.

    Parameters
    ----------
    features
        The drive's ``features`` rows (``ts`` and the feature columns).
    drive_id
        Written as ``chapter``.
    can
        ``ts``, ``steering_deg``, ``speed_kmh``: the latest sample at or before each step
        (within 0.2 s) fills ``canSteering`` / ``canSpeed``.
    position
        ``ts``, ``lat``, ``lon`` (the matched positions), interpolated in time to each step
        for ``hereMmLatitude`` / ``hereMmLongitude``.
    frames
        ``ts``, ``path``: the latest frame at or before each step (within 1 s) gives
        ``cameraFront``.

    Returns
    -------
    pandas.DataFrame
        ``chapter``, ``ts`` (ISO-8601 UTC), ``cameraFront``, ``canSteering``, ``canSpeed``,
        ``hereMmLatitude``, ``hereMmLongitude`` and the ``here*`` columns of
        :data:`DRIVE360_FEATURES`.
    """
    f = features.sort_values("ts", kind="stable").reset_index(drop=True)
    ts = f["ts"]
    out = pd.DataFrame({"chapter": drive_id, "ts": ts.dt.strftime("%Y-%m-%dT%H:%M:%S.%fZ")})
    out["cameraFront"] = _asof(ts, frames, "path", 1.0)
    out["canSteering"] = _asof(ts, can, "steering_deg", 0.2)
    out["canSpeed"] = _asof(ts, can, "speed_kmh", 0.2)
    lat = lon = np.full(len(f), np.nan)
    if position is not None and len(position):
        pos = position.dropna(subset=["lat", "lon"]).sort_values("ts", kind="stable")
        if len(pos):
            x = _us(pos["ts"])
            lat = np.interp(_us(ts), x, pos["lat"].to_numpy(dtype=float), left=np.nan, right=np.nan)
            lon = np.interp(_us(ts), x, pos["lon"].to_numpy(dtype=float), left=np.nan, right=np.nan)
    out["hereMmLatitude"] = lat
    out["hereMmLongitude"] = lon
    for here, ours in DRIVE360_FEATURES.items():
        if ours not in f.columns:
            out[here] = np.nan
        elif ours == "other_roads_heading_deg":
            out[here] = [_heading_text(v) for v in f[ours]]
        else:
            out[here] = f[ours].to_numpy()
    return out


def _us(ts: pd.Series) -> np.ndarray:
    return ts.to_numpy(dtype="datetime64[us]").view("int64").astype("float64")


def _asof(ts: pd.Series, table: pd.DataFrame | None, col: str, tol_s: float) -> np.ndarray:
    if table is None or not len(table) or col not in table.columns:
        return np.full(
            len(ts), None if col == "path" else np.nan, dtype=object if col == "path" else float
        )
    right = table[["ts", col]].sort_values("ts", kind="stable")
    left = pd.DataFrame({"ts": ts.astype("datetime64[us, UTC]")})
    right = right.assign(ts=right["ts"].astype("datetime64[us, UTC]"))
    got = pd.merge_asof(
        left, right, on="ts", direction="backward", tolerance=pd.Timedelta(seconds=tol_s)
    )
    return got[col].to_numpy()
