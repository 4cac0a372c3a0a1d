"""Export drives from the store: Drive360 CSV, GeoJSON, GPX (``mapfeat export``).

- ``drive360``: one CSV, one row per 0.1 s feature step, one ``chapter`` per drive, under
  the Drive360 column names (:mod:`mapfeat.io.drive360`), so Drive360 loaders read
  mapfeat's features; a ``ts`` column (ISO-8601 UTC) is added.
  ``mapfeat import drive360`` reads the file back.
- ``geojson``: a FeatureCollection per file: one ``LineString`` per matched segment (the
  route's edge geometry with ``--graph``, else the snapped fix positions) and one ``Point``
  per GPS fix with its match (``edge_id``, ``dist_m``, ``prob``, ``segment``); for QGIS.
- ``gpx``: GPX 1.1: the GPS fixes as a track (``<trk>``, times included) and each matched
  segment as a route (``<rte>``) of snapped points; for GPX viewers. ``mapfeat``'s own
  GPX reader reads the track, so an exported trace can be matched again.

Files are written to a temporary name and renamed into place.
"""

from __future__ import annotations

import json
import math
import os
import uuid
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np
import pandas as pd

from mapfeat.errors import InputError

__all__ = ["FORMATS", "export_drives", "drive360_rows", "geojson_doc", "gpx_doc"]

#: Export format -> file suffix.
FORMATS: dict[str, str] = {"drive360": ".csv", "geojson": ".geojson", "gpx": ".gpx"}


def _read(
    store, table: str, drive_id: str, columns: list[str] | None = None
) -> pd.DataFrame | None:
    from mapfeat.errors import StoreError

    try:
        if store.manifest(table, drive_id) is None:
            return None
        return store.read(table, drive_id, columns=columns)
    except (FileNotFoundError, StoreError):
        return None


def drive360_rows(store, drive_id: str) -> pd.DataFrame:
    """One drive's features as Drive360 rows (see :func:`mapfeat.io.drive360.drive360_frame`)."""
    from mapfeat.io.drive360 import drive360_frame

    feats = _read(store, "features", drive_id)
    if feats is None or feats.empty:
        raise InputError(f"drive {drive_id!r}: no features in the store (run mapfeat extract)")
    matched = _read(store, "matched", drive_id)
    pos = None
    if matched is not None:
        pos = matched.rename(columns={"snap_lat": "lat", "snap_lon": "lon"})[["ts", "lat", "lon"]]
    return drive360_frame(
        feats,
        drive_id,
        can=_read(store, "can", drive_id),
        position=pos,
        frames=_read(store, "frames", drive_id, columns=["ts", "path"]),
    )


def _num(v) -> float | int | None:
    if v is None or (isinstance(v, float) and not math.isfinite(v)) or v is pd.NA:
        return None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v) if np.isfinite(v) else None
    return v


def _iso(ts: pd.Series) -> list[str]:
    return ts.dt.strftime("%Y-%m-%dT%H:%M:%S.%fZ").tolist()


def _route_lines(graph, route: pd.DataFrame) -> dict[int, list[list[float]]]:
    lines: dict[int, list[list[float]]] = {}
    for seg, rows in route.sort_values(["segment", "seq"]).groupby("segment"):
        coords: list[list[float]] = []
        for e in graph.edge_index(rows["edge_id"].to_numpy()):
            lon, lat = graph.to_lonlat(*graph.edge_xy(int(e)).T)
            pts = np.column_stack([lon, lat]).tolist()
            coords.extend(pts[1:] if coords and coords[-1] == pts[0] else pts)
        lines[int(seg)] = coords
    return lines


def geojson_doc(store, drive_id: str, graph=None) -> list[dict]:
    """GeoJSON features of one drive: matched segments (LineString) and fixes (Point)."""
    gps = _read(store, "gps", drive_id)
    if gps is None:
        raise InputError(f"drive {drive_id!r}: no GPS fixes in the store")
    matched = _read(store, "matched", drive_id)
    feats: list[dict] = []
    if matched is not None and len(matched) == len(gps):
        m = matched.reset_index(drop=True)
        route = _read(store, "route", drive_id) if graph is not None else None
        lines = _route_lines(graph, route) if route is not None else {}
        for seg, rows in m.dropna(subset=["snap_lat", "snap_lon"]).groupby("segment"):
            coords = lines.get(int(seg)) or rows[["snap_lon", "snap_lat"]].to_numpy().tolist()
            if len(coords) < 2:
                coords = coords * 2  # a one-fix segment: a zero-length line
            feats.append(
                {
                    "type": "Feature",
                    "geometry": {"type": "LineString", "coordinates": coords},
                    "properties": {
                        "drive_id": drive_id,
                        "kind": "matched_route",
                        "segment": int(seg),
                        "geometry_from": "graph" if int(seg) in lines else "snapped fixes",
                        "start": _iso(rows["ts"].iloc[:1])[0],
                        "end": _iso(rows["ts"].iloc[-1:])[0],
                    },
                }
            )
    else:
        m = None
    times = _iso(gps["ts"])
    for i, row in enumerate(gps.itertuples(index=False)):
        props = {"drive_id": drive_id, "kind": "fix", "ts": times[i]}
        for col in ("speed_kmh", "heading_deg", "accuracy_m"):
            if col in gps.columns:
                props[col] = _num(getattr(row, col))
        if m is not None:
            for col in ("edge_id", "offset_m", "snap_lat", "snap_lon", "dist_m", "segment", "prob"):
                props[col] = _num(m[col].iloc[i])
        feats.append(
            {
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": [float(row.lon), float(row.lat)]},
                "properties": props,
            }
        )
    return feats


def gpx_doc(store, drive_ids: list[str]) -> str:
    """A GPX 1.1 document: per drive, a track of its fixes and a route per matched segment."""
    parts = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        '<gpx version="1.1" creator="mapfeat" xmlns="http://www.topografix.com/GPX/1/1">',
    ]
    for d in drive_ids:
        gps = _read(store, "gps", d)
        if gps is None:
            raise InputError(f"drive {d!r}: no GPS fixes in the store")
        matched = _read(store, "matched", d)
        if matched is not None:
            ok = matched.dropna(subset=["snap_lat", "snap_lon"])
            for seg, rows in ok.groupby("segment"):
                parts.append(f"<rte><name>{escape(d)} matched segment {int(seg)}</name>")
                for t, la, lo in zip(
                    _iso(rows["ts"]), rows["snap_lat"], rows["snap_lon"], strict=True
                ):
                    parts.append(f'<rtept lat="{la:.8f}" lon="{lo:.8f}"><time>{t}</time></rtept>')
                parts.append("</rte>")
        parts.append(f"<trk><name>{escape(d)}</name><desc>{escape('GPS fixes')}</desc><trkseg>")
        for t, la, lo in zip(_iso(gps["ts"]), gps["lat"], gps["lon"], strict=True):
            parts.append(f'<trkpt lat="{la:.8f}" lon="{lo:.8f}"><time>{t}</time></trkpt>')
        parts.append("</trkseg></trk>")
    parts.append("</gpx>")
    return "\n".join(parts) + "\n"


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{uuid.uuid4().hex[:8]}.tmp"
    try:
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise InputError(f"{path}: write failed: {exc.strerror or exc}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _render(store, fmt: str, drive_ids: list[str], graph) -> str:
    if fmt == "drive360":
        frames = [drive360_rows(store, d) for d in drive_ids]
        return pd.concat(frames, ignore_index=True).to_csv(index=False)
    if fmt == "geojson":
        feats = [f for d in drive_ids for f in geojson_doc(store, d, graph)]
        return json.dumps({"type": "FeatureCollection", "features": feats}) + "\n"
    return gpx_doc(store, drive_ids)


def export_drives(
    store,
    fmt: str,
    out: str | os.PathLike[str],
    drive_ids: list[str] | None = None,
    *,
    graph=None,
) -> list[Path]:
    """Export drives of ``store`` as ``fmt`` to ``out``.

    Parameters
    ----------
    store
        A :class:`~mapfeat.store.Store`.
    fmt
        ``"drive360"``, ``"geojson"`` or ``"gpx"``.
    out
        A file with a suffix (all the drives in one file), or a folder: one that exists,
        or a new path without a suffix (one file per drive, ``<drive_id>.csv|.geojson|.gpx``).
    drive_ids
        The drives (default: every drive with GPS fixes in the store).
    graph
        A :class:`~mapfeat.graph.RoadGraph`: GeoJSON routes follow its edge geometry.

    Returns
    -------
    list of pathlib.Path
        The files written.
    """
    if fmt not in FORMATS:
        raise InputError(f"unknown export format {fmt!r} (use {', '.join(FORMATS)})")
    ids = list(drive_ids) if drive_ids else store.drive_ids("gps")
    if not ids:
        raise InputError(f"{store.root}: no drives in the store")
    known = set(store.drive_ids("gps"))
    missing = [d for d in ids if d not in known]
    if missing:
        raise InputError(f"{store.root}: no drive {missing[0]!r} in the store")
    target = Path(out)
    as_dir = target.is_dir() or (
        not target.exists() and (str(out).endswith(("/", os.sep)) or not target.suffix)
    )
    if as_dir:
        target.mkdir(parents=True, exist_ok=True)
        paths = []
        for d in ids:
            path = target / f"{d}{FORMATS[fmt]}"
            _atomic_write(path, _render(store, fmt, [d], graph))
            paths.append(path)
        return paths
    _atomic_write(target, _render(store, fmt, ids, graph))
    return [target]
