"""Readers of drive logs: GPS traces, CAN series and camera frames.

Every reader returns a :class:`~mapfeat.io._clean.ReadResult` ``(df, counts)``: clean
columns (``ts`` as ``datetime64[us, UTC]``, rows sorted by ``ts``, exact duplicate rows
dropped) and a dict of what was dropped or repaired. Row-level problems are dropped and
counted; a file that cannot be read, lacks a required column or keeps no usable row raises
:class:`~mapfeat.errors.TraceFileError` (GPS) or :class:`~mapfeat.errors.DriveLogError`
(CAN, frames) naming the file, the row (1-based data row) and the cause.

Timestamp rule: ISO-8601 strings (a string without a UTC offset is counted as ``naive_ts``
and read in the ``tz`` given, else as UTC), epoch numbers (seconds, milliseconds,
microseconds or nanoseconds, detected by magnitude and counted as ``epoch_ms`` ...), or
Parquet timestamps (naive ones as for strings). Times before 1970 or after 2100 are dropped
(``bad_ts``) and counted as ``ts_out_of_years`` with the first row. :func:`notes` turns the
counts into one-line notes on what was assumed.

Count keys. GPS: ``rows_in``, ``naive_ts``, ``bad_ts``, ``nonfinite_coords``,
``out_of_range_coords``, ``speed_nulled``, ``heading_nulled``, ``heading_wrapped``,
``accuracy_nulled``, ``duplicates``, ``unsorted``, ``rows_out`` (GPX also
``ts_synthesized``). CAN: ``rows_in``, ``naive_ts``, ``bad_ts``, ``nonfinite``,
``steering_out_of_range``, ``speed_out_of_range``, ``duplicates``, ``unsorted``,
``rows_out``. Frames: ``rows_in``, ``naive_ts``, ``bad_ts``, ``bad_image``,
``image_absent`` (rows with a time but no image bytes: kept, ``image`` NULL),
``skipped_files``, ``duplicates``, ``unsorted``, ``rows_out``.
"""

from __future__ import annotations

import io
import os
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import defusedxml
import defusedxml.ElementTree as DET
import numpy as np
import pandas as pd

from mapfeat.errors import DriveLogError, TraceFileError
from mapfeat.io._clean import (
    GPX_ASSUMED_SPEED_MPS,
    ReadResult,
    finish,
    first_bad,
    parse_timestamps,
    to_float,
)

__all__ = [
    "read_gps",
    "read_can",
    "read_frames",
    "ReadResult",
    "GPS_OPTIONAL",
    "SPEED_RANGE_KMH",
    "STEERING_RANGE_DEG",
    "IMAGE_SUFFIXES",
]

#: Optional GPS columns kept when present.
GPS_OPTIONAL: tuple[str, ...] = ("speed_kmh", "heading_deg", "accuracy_m")
#: Sane vehicle speed, km/h (both ends included).
SPEED_RANGE_KMH: tuple[float, float] = (0.0, 180.0)
#: Sane steering-wheel angle, degrees (both ends included).
STEERING_RANGE_DEG: tuple[float, float] = (-720.0, 720.0)
#: File suffixes of frame images in a ``frames/`` folder.
IMAGE_SUFFIXES: tuple[str, ...] = (".png", ".jpg", ".jpeg")
_MAGIC = (b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff")
_DEFAULT_CAMERA = "front"


# --------------------------------------------------------------------------- tabular files
def _read_table(path: Path, err: type[Exception]) -> pd.DataFrame:
    suffix = path.suffix.lower()
    if not path.is_file():
        raise err(f"{path}: no such file")
    try:
        if suffix == ".parquet":
            import pyarrow.parquet as pq

            return pq.read_table(path).to_pandas()
        if suffix in (".csv", ".txt", ".tsv") or path.name.endswith(".csv.gz"):
            sep = "\t" if suffix == ".tsv" else ","
            return pd.read_csv(path, sep=sep, skipinitialspace=True, low_memory=False)
    except pd.errors.EmptyDataError:
        raise err(f"{path}: empty file") from None
    except (pd.errors.ParserError, UnicodeDecodeError, ValueError, OSError) as exc:
        raise err(f"{path}: unreadable: {' '.join(str(exc).split())}") from None
    except Exception as exc:  # pyarrow errors on corrupt Parquet
        raise err(
            f"{path}: unreadable: {' '.join(str(exc).split()) or type(exc).__name__}"
        ) from None
    raise err(f"{path}: unsupported file type {suffix!r} (use .csv, .parquet or .gpx)")


def _need(df: pd.DataFrame, cols: tuple[str, ...], path: Path, err: type[Exception]) -> None:
    df.columns = [str(c).strip() for c in df.columns]
    missing = [c for c in cols if c not in df.columns]
    if missing:
        have = ", ".join(map(str, df.columns)) or "none"
        raise err(f"{path}: missing column(s) {', '.join(missing)} (columns: {have})")
    if len(df) == 0:
        raise err(f"{path}: no rows")


# ---------------------------------------------------------------------------------- GPS
def _clean_gps(
    raw: pd.DataFrame, where: str, extra: dict[str, int] | None = None, tz: str | None = None
) -> ReadResult:
    ts, counts = parse_timestamps(raw["ts"], tz)
    counts.update(extra or {})
    lat = to_float(raw["lat"])
    lon = to_float(raw["lon"])
    bad_ts = ts.isna().to_numpy()
    nonfinite = ~(np.isfinite(lat) & np.isfinite(lon))
    with np.errstate(invalid="ignore"):
        out_of_range = ~nonfinite & ((np.abs(lat) > 90) | (np.abs(lon) > 180))
    df = pd.DataFrame({"ts": ts, "lat": lat, "lon": lon})
    for col in GPS_OPTIONAL:
        if col not in raw.columns:
            continue
        v = to_float(raw[col])
        if col == "speed_kmh":
            lo, hi = SPEED_RANGE_KMH
            with np.errstate(invalid="ignore"):
                bad = np.isfinite(v) & ((v < lo) | (v > hi)) | (np.isinf(v))
            counts["speed_nulled"] = int(bad.sum())
        elif col == "heading_deg":
            bad = np.isinf(v)
            with np.errstate(invalid="ignore"):
                wrap = np.isfinite(v) & ((v < 0) | (v >= 360))
            counts["heading_nulled"] = int(bad.sum())
            counts["heading_wrapped"] = int(wrap.sum())
            v = np.where(wrap, np.mod(v, 360.0), v)
        else:
            with np.errstate(invalid="ignore"):
                bad = np.isinf(v) | (np.isfinite(v) & (v < 0))
            counts["accuracy_nulled"] = int(bad.sum())
        df[col] = np.where(bad, np.nan, v)
    reasons = {
        "bad_ts": bad_ts,
        "nonfinite_coords": nonfinite,
        "out_of_range_coords": out_of_range,
    }
    drop = bad_ts | nonfinite | out_of_range
    clean, counts = finish(df, drop, reasons, counts)
    if clean.empty:
        cause = first_bad(
            reasons,
            {
                "bad_ts": _bad_ts_message(counts),
                "nonfinite_coords": "lat/lon missing, NaN or infinite",
                "out_of_range_coords": "lat/lon out of range [-90, 90] / [-180, 180]",
            },
        )
        raise TraceFileError(f"{where}: no usable GPS fix ({cause})")
    # A trace whose fixes all share one time has no time axis (seen in GraphHopper's test tracks). It is
    # kept, flagged in the counts: the matcher then drops its speed bound (docs/match.md).
    if len(clean) > 1 and clean["ts"].nunique() == 1:
        counts["all_one_timestamp"] = len(clean)
    return ReadResult(clean, counts)


def _bad_ts_message(counts: dict[str, int]) -> str:
    if counts.get("ts_out_of_years") and counts.get("ts_out_of_years_row") == 1:
        return "timestamp before 1970 or after 2100"
    return "unparseable timestamp (use ISO-8601 or epoch seconds)"


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _synth_times(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """Seconds along a path without times: its haversine steps at the assumed speed, at
    least 1 s apart (identical fixes stay distinct rows), from 1970-01-01."""
    la, lo = np.radians(lat), np.radians(lon)
    a = (
        np.sin(np.diff(la) / 2) ** 2
        + np.cos(la[:-1]) * np.cos(la[1:]) * np.sin(np.diff(lo) / 2) ** 2
    )
    step = 2 * 6371008.8 * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0))) / GPX_ASSUMED_SPEED_MPS
    # a NaN step (a bad coordinate, dropped later) also counts as 1 s
    step = np.where(np.isfinite(step), np.maximum(step, 1.0), 1.0)
    return np.concatenate([[0.0], np.cumsum(step)])


def _parse_gpx_bytes(data: bytes):
    """Iterate over the parse events with defusedxml, which refuses DTDs and entities in any
    encoding (a UTF-16 file hides them from a byte scan)."""
    return DET.iterparse(io.BytesIO(data), events=("end",), forbid_dtd=True)


def _read_gpx(path: Path, tz: str | None = None) -> ReadResult:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise TraceFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if re.search(rb"<!\s*(DOCTYPE|ENTITY)", data, flags=re.IGNORECASE):
        raise TraceFileError(f"{path}: GPX with DOCTYPE/entity declarations is not accepted")
    lat, lon, times, speed, course = [], [], [], [], []
    other = 0
    try:
        for _event, el in _parse_gpx_bytes(data):
            name = _local(el.tag)
            if name == "trkpt":
                lat.append(el.get("lat"))
                lon.append(el.get("lon"))
                t = s = c = es = ec = None
                for child in el:
                    cname = _local(child.tag)
                    if cname == "time":
                        t = (child.text or "").strip() or None
                    elif cname == "speed":  # GPX 1.0, m/s
                        s = child.text
                    elif cname == "course":  # GPX 1.0, degrees
                        c = child.text
                    elif cname == "extensions":
                        # GPX 1.1 has neither: receivers put them in extensions, in the
                        # same units (Garmin's TrackPointExtension v2 gpxtpx:speed and
                        # gpxtpx:course, OsmAnd's speed); a GPX 1.0 element comes first
                        for sub in child.iter():
                            sname = _local(sub.tag)
                            if sname == "speed" and es is None:
                                es = sub.text
                            elif sname == "course" and ec is None:
                                ec = sub.text
                if s is None:
                    s = es
                if c is None:
                    c = ec
                times.append(t)
                speed.append(s)
                course.append(c)
                el.clear()
            elif name in ("rtept", "wpt"):
                other += 1
    except defusedxml.DefusedXmlException:
        raise TraceFileError(
            f"{path}: GPX with DOCTYPE/entity declarations is not accepted"
        ) from None
    except (ET.ParseError, ValueError, LookupError) as exc:
        # ValueError/LookupError: an encoding that the XML declaration names but Python lacks
        raise TraceFileError(f"{path}: not valid GPX/XML: {exc}") from None
    if not lat:
        kind = " (only route/way points)" if other else ""
        raise TraceFileError(f"{path}: GPX holds no track points (<trkpt>){kind}")
    raw = pd.DataFrame({"ts": pd.Series(times, dtype=object), "lat": lat, "lon": lon})
    if any(s is not None for s in speed):
        raw["speed_kmh"] = to_float(pd.Series(speed, dtype=object)) * 3.6
    if any(c is not None for c in course):
        raw["heading_deg"] = pd.Series(course, dtype=object)
    extra = {"ts_synthesized": 0}
    if all(t is None for t in times):
        # A GPX without any <time> is still a usable path. Fixed 1 s steps would make a
        # sparse trace (fixes 100s of m apart) exceed the matcher's speed bound at every
        # step, one segment per fix: times follow the path at a plausible speed instead.
        raw["ts"] = _synth_times(to_float(raw["lat"]), to_float(raw["lon"]))
        extra["ts_synthesized"] = len(raw)
    return _clean_gps(raw, str(path), extra, tz)


def read_gps(path: str | os.PathLike[str], tz: str | None = None) -> ReadResult:
    """Read a GPS trace (CSV, Parquet or GPX) into clean, sorted fixes.

    Parameters
    ----------
    path
        ``.csv`` / ``.parquet`` with ``ts``, ``lat``, ``lon`` and optional ``speed_kmh``,
        ``heading_deg``, ``accuracy_m``; or ``.gpx`` (track points; a GPX without any
        ``<time>`` gets times along its path at 15 m/s, at least 1 s apart, from
        1970-01-01, counted as ``ts_synthesized``). DOCTYPE and entity declarations are
        refused in any encoding.
    tz
        IANA zone of times without a UTC offset (default: they are UTC).

    Returns
    -------
    ReadResult
        ``df`` with ``ts`` (``datetime64[us, UTC]``), ``lat``, ``lon`` (float64) and the
        optional columns present; ``counts`` as in the module docstring.

    Raises
    ------
    TraceFileError
        The file is missing, unreadable, lacks a column, or keeps no usable fix.
    """
    p = Path(path)
    if p.suffix.lower() == ".gpx":
        return _read_gpx(p, tz)
    raw = _read_table(p, TraceFileError)
    _need(raw, ("ts", "lat", "lon"), p, TraceFileError)
    return _clean_gps(raw, str(p), tz=tz)


# ---------------------------------------------------------------------------------- CAN
def read_can(path: str | os.PathLike[str], tz: str | None = None) -> ReadResult:
    """Read a CAN series (CSV or Parquet) of steering angle and speed.

    Parameters
    ----------
    path
        ``.csv`` / ``.parquet`` with ``ts``, ``steering_deg`` (−720..720, left positive)
        and ``speed_kmh`` (0..180).
    tz
        IANA zone of times without a UTC offset (default: they are UTC).

    Returns
    -------
    ReadResult
        ``df`` with ``ts``, ``steering_deg``, ``speed_kmh``; rows with a bad timestamp,
        a NaN/inf value or a value out of range are dropped and counted.

    Raises
    ------
    DriveLogError
        The file is missing, unreadable, lacks a column, or keeps no usable row.
    """
    p = Path(path)
    raw = _read_table(p, DriveLogError)
    _need(raw, ("ts", "steering_deg", "speed_kmh"), p, DriveLogError)
    ts, counts = parse_timestamps(raw["ts"], tz)
    steer = to_float(raw["steering_deg"])
    speed = to_float(raw["speed_kmh"])
    bad_ts = ts.isna().to_numpy()
    nonfinite = ~(np.isfinite(steer) & np.isfinite(speed))
    with np.errstate(invalid="ignore"):
        steer_bad = ~nonfinite & ((steer < STEERING_RANGE_DEG[0]) | (steer > STEERING_RANGE_DEG[1]))
        speed_bad = ~nonfinite & ((speed < SPEED_RANGE_KMH[0]) | (speed > SPEED_RANGE_KMH[1]))
    reasons = {
        "bad_ts": bad_ts,
        "nonfinite": nonfinite,
        "steering_out_of_range": steer_bad,
        "speed_out_of_range": speed_bad,
    }
    df = pd.DataFrame({"ts": ts, "steering_deg": steer, "speed_kmh": speed})
    clean, counts = finish(df, bad_ts | nonfinite | steer_bad | speed_bad, reasons, counts)
    if clean.empty:
        cause = first_bad(
            reasons,
            {
                "bad_ts": _bad_ts_message(counts),
                "nonfinite": "steering_deg/speed_kmh missing, NaN or infinite",
                "steering_out_of_range": "steering_deg out of range [-720, 720]",
                "speed_out_of_range": "speed_kmh out of range [0, 180]",
            },
        )
        raise DriveLogError(f"{p}: no usable CAN sample ({cause})")
    return ReadResult(clean, counts)


# ------------------------------------------------------------------------------- frames
def _absent(value: object) -> bool:
    """No image bytes at all (a NULL/NaN cell), as opposed to bytes that are not an image."""
    return value is None or value is pd.NA or (isinstance(value, float) and np.isnan(value))


def _is_image(data: object) -> bool:
    return isinstance(data, bytes | bytearray | memoryview) and bytes(data[:8]).startswith(_MAGIC)


def _frames_from_dir(p: Path) -> tuple[pd.DataFrame, int]:
    rows_ts, rows_cam, rows_path, rows_img = [], [], [], []
    skipped = 0
    entries = sorted(p.iterdir())
    for entry in entries:
        if entry.is_dir() and not entry.name.startswith("."):
            files = [(entry.name, f) for f in sorted(entry.iterdir())]
        else:
            files = [(_DEFAULT_CAMERA, entry)]
        for camera, f in files:
            if not f.is_file() or f.name.startswith(".") or f.suffix.lower() not in IMAGE_SUFFIXES:
                skipped += 1
                continue
            try:
                data = f.read_bytes()
            except OSError as exc:
                raise DriveLogError(f"{f}: cannot read: {exc.strerror or exc}") from None
            rows_ts.append(f.name[: -len(f.suffix)])
            rows_cam.append(camera)
            rows_path.append(f.relative_to(p.parent).as_posix())
            rows_img.append(data)
    raw = pd.DataFrame(
        {
            "ts": pd.Series(rows_ts, dtype=object),
            "camera": pd.Series(rows_cam, dtype=object),
            "image": pd.Series(rows_img, dtype=object),
            "path": pd.Series(rows_path, dtype=object),
        }
    )
    return raw, skipped


def read_frames(path: str | os.PathLike[str], tz: str | None = None) -> ReadResult:
    """Read camera frames: a ``frames/`` folder or a ``frames.parquet`` file.

    Parameters
    ----------
    path
        A folder of PNG/JPEG images named by timestamp (``<epoch s>.png`` or
        ``<ISO-8601>.jpg``), directly (camera ``"front"``) or in one sub-folder per camera;
        or a Parquet (or CSV) file with ``ts``, optional ``image`` (encoded bytes),
        ``camera`` and ``path``. A row with a time but no image bytes (no ``image``
        column, or a NULL) is kept with ``image`` NULL and counted as ``image_absent``:
        the frame times still serve, and the drive's GPS and CAN are not lost.
    tz
        IANA zone of times without a UTC offset (default: they are UTC).

    Returns
    -------
    ReadResult
        ``df`` with ``ts``, ``camera``, ``image`` (bytes or NULL) and ``path``; rows with a
        bad timestamp or bytes that are not PNG/JPEG are dropped and counted.

    Raises
    ------
    DriveLogError
        The path is missing or unreadable, lacks a column, or keeps no usable frame.
    """
    p = Path(path)
    skipped = 0
    if p.is_dir():
        raw, skipped = _frames_from_dir(p)
        if raw.empty:
            raise DriveLogError(f"{p}: no image files (*.png, *.jpg) in the frames folder")
    else:
        raw = _read_table(p, DriveLogError)
        _need(raw, ("ts",), p, DriveLogError)
        for col, default in (("image", None), ("camera", _DEFAULT_CAMERA), ("path", None)):
            if col not in raw.columns:
                raw[col] = default
    ts, counts = parse_timestamps(raw["ts"], tz)
    counts["skipped_files"] = skipped
    bad_ts = ts.isna().to_numpy()
    images = raw["image"].to_numpy(dtype=object)
    absent = np.fromiter((_absent(b) for b in images), dtype=bool, count=len(images))
    bad_img = ~absent & ~np.fromiter((_is_image(b) for b in images), dtype=bool, count=len(images))
    counts["image_absent"] = int((absent & ~bad_ts).sum())
    camera = raw["camera"].astype(object).where(raw["camera"].notna(), _DEFAULT_CAMERA)
    df = pd.DataFrame(
        {
            "ts": ts,
            "camera": camera.astype(str).to_numpy(dtype=object),
            "image": [bytes(b) if _is_image(b) else None for b in images],
            "path": [None if _absent(x) else str(x) for x in raw["path"].to_numpy(dtype=object)],
        }
    )
    reasons = {"bad_ts": bad_ts, "bad_image": bad_img}
    # exact duplicates are judged on (ts, camera, image bytes)
    clean, counts = finish(df, bad_ts | bad_img, reasons, counts)
    if clean.empty:
        cause = first_bad(
            reasons,
            {
                "bad_ts": "unparseable timestamp in the name/ts (use epoch seconds or ISO-8601)",
                "bad_image": "not PNG or JPEG bytes",
            },
        )
        raise DriveLogError(f"{p}: no usable frame ({cause})")
    return ReadResult(clean, counts)
