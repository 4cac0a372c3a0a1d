"""Import a road graph from an external edges file (GeoParquet, GeoJSON, GeoJSON lines).

Edges need ``u`` and ``v`` (node ids) and a LineString geometry in WGS84 lon/lat, and may
carry ``edge_id``, ``oneway``, ``highway``, ``maxspeed_kmh``, ``name``, ``osm_way_id``,
``length_m``. Given edge ids are kept exactly; every row with ``oneway`` false (or no
``oneway``) whose reverse twin is not in the file gets a reverse edge with a new id
(``max(edge_id) + 1, + 2, ...`` in row order). See ``RoadGraph.from_tables``.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from mapfeat.errors import EdgesFileError, InputError
from mapfeat.graph.config import GraphConfig
from mapfeat.graph.roadgraph import RoadGraph

__all__ = ["import_edges", "read_edges_file"]

_LINES_SUFFIXES = (".geojsonl", ".geojsonseq", ".geojsons", ".jsonl", ".ndjson")
_WGS84_NAMES = (
    "EPSG:4326",
    "OGC:CRS84",
    "urn:ogc:def:crs:OGC:1.3:CRS84",
    "urn:ogc:def:crs:EPSG::4326",
)


def _check_crs(crs: Any, path: Path) -> None:
    if crs is None:
        return  # GeoParquet: absent crs means OGC:CRS84
    try:
        from pyproj import CRS

        c = CRS.from_user_input(crs)
        ok = c.equals(CRS.from_epsg(4326), ignore_axis_order=True)
    except Exception:  # unknown crs description
        ok = isinstance(crs, str) and crs in _WGS84_NAMES
    if not ok:
        raise EdgesFileError(
            f"{path}: geometry CRS is not WGS84 lon/lat (EPSG:4326); reproject first"
        )


def _features_to_frame(features: list, path: Path, what: str, geom_type: str = "LineString"):
    import pandas as pd
    import shapely

    props: list[dict] = []
    geoms: list = []
    for i, f in enumerate(features):
        if not isinstance(f, dict) or f.get("type") != "Feature":
            raise EdgesFileError(f"{path}: {what} {i}: not a GeoJSON Feature")
        g = f.get("geometry")
        if g is None:
            raise EdgesFileError(f"{path}: {what} {i}: no geometry")
        try:
            geom = shapely.geometry.shape(g)
        except Exception as exc:  # malformed coordinates
            raise EdgesFileError(f"{path}: {what} {i}: bad geometry ({exc})") from None
        if geom.geom_type != geom_type:
            raise EdgesFileError(
                f"{path}: {what} {i}: geometry is a {geom.geom_type}, not a {geom_type}"
            )
        if geom.has_z:
            geom = shapely.force_2d(geom)
        p = dict(f.get("properties") or {})
        if "id" in f and "edge_id" not in p and isinstance(f["id"], int):
            p["edge_id"] = f["id"]
        props.append(p)
        geoms.append(geom)
    df = pd.DataFrame(props)
    df["geometry"] = np.array(geoms, dtype=object) if geoms else np.empty(0, dtype=object)
    return df


def read_edges_file(path: str | os.PathLike, geom_type: str = "LineString"):
    """Read an edges (or nodes) file into a DataFrame with a ``geometry`` column.

    Parameters
    ----------
    path
        GeoParquet (``.parquet``/``.geoparquet``), GeoJSON FeatureCollection
        (``.geojson``/``.json``) or GeoJSON lines (one Feature per line:
        ``.geojsonl``, ``.geojsonseq``, ``.jsonl``, ``.ndjson``; also detected by content).
    geom_type
        The geometry type every GeoJSON feature must have (``"Point"`` for nodes).

    Returns
    -------
    pandas.DataFrame
        The properties as columns; ``geometry`` holds shapely geometries (GeoJSON) or
        WKB bytes (GeoParquet).

    Raises
    ------
    EdgesFileError
        Missing or unreadable file, a CRS other than WGS84, a feature without geometry.
    """
    p = Path(path)
    if not p.is_file():
        raise EdgesFileError(f"{p}: no such file")
    with open(p, "rb") as fh:
        magic = fh.read(4)
    if magic == b"PAR1":
        from mapfeat.graph.geoparquet import read_geoparquet

        try:
            table = read_geoparquet(p)
        except InputError as exc:
            raise EdgesFileError(str(exc)) from None
        md = table.schema.metadata or {}
        if b"geo" in md:
            geo = json.loads(md[b"geo"])
            col = geo["columns"].get(geo["primary_column"], {})
            _check_crs(col.get("crs"), p)
        if "geometry" not in table.column_names:
            raise EdgesFileError(f"{p}: missing required column 'geometry'")
        return table.to_pandas()
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise EdgesFileError(f"{p}: not a readable GeoParquet/GeoJSON file ({exc})") from None
    stripped = text.lstrip()
    if not stripped:
        raise EdgesFileError(f"{p}: empty file")
    lines_mode = p.name.lower().endswith(_LINES_SUFFIXES) or stripped.startswith("\x1e")
    if not lines_mode:
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            if exc.msg == "Extra data":
                lines_mode = True
            else:
                raise EdgesFileError(f"{p}: not GeoJSON (line {exc.lineno}: {exc.msg})") from None
    if lines_mode:
        feats = []
        for n, line in enumerate(text.splitlines(), start=1):
            line = line.strip().lstrip("\x1e")
            if not line:
                continue
            try:
                feats.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise EdgesFileError(f"{p}: line {n}: not JSON ({exc.msg})") from None
        return _features_to_frame(feats, p, "line", geom_type)
    if not isinstance(doc, dict):
        raise EdgesFileError(f"{p}: not a GeoJSON object")
    if doc.get("type") == "Feature":
        return _features_to_frame([doc], p, "feature", geom_type)
    if doc.get("type") != "FeatureCollection" or not isinstance(doc.get("features"), list):
        raise EdgesFileError(f"{p}: GeoJSON must be a FeatureCollection of {geom_type}s")
    crs = (doc.get("crs") or {}).get("properties", {}).get("name")
    if crs:
        _check_crs(crs, p)
    return _features_to_frame(doc["features"], p, "feature", geom_type)


def import_edges(
    path: str | os.PathLike,
    config: GraphConfig | None = None,
    nodes: str | os.PathLike | None = None,
) -> RoadGraph:
    """Build a graph from an external edges file (``mapfeat graph --edges``).

    Parameters
    ----------
    path
        The edges file (see :func:`read_edges_file`).
    config
        Speed-limit defaults for edges without ``maxspeed_kmh``.
    nodes
        Optional nodes file (``node_id``, point geometry or ``lon``/``lat``, tag booleans).

    Returns
    -------
    RoadGraph
        The graph. Edge ids of the file are kept exactly; rows with ``oneway`` false get
        a reverse edge with a new id (``max(edge_id) + 1, ...`` in row order) unless
        their reverse is already a row. Missing ``length_m`` is computed, missing
        ``edge_id`` assigned (row number).

    Raises
    ------
    EdgesFileError
        Unreadable file, missing ``u``/``v``/``geometry``, bad geometry or ids.
    EmptyGraphError
        No edge.
    """
    import mapfeat

    config = config or GraphConfig()
    p = Path(path)
    df = read_edges_file(p)
    ndf = None
    if nodes is not None:
        ndf = read_edges_file(nodes, geom_type="Point")
    rows = len(df)
    g = RoadGraph.from_tables(df, ndf, config=config, source=str(p))
    g.meta.update(
        {
            "source": {
                "path": str(p.resolve()),
                "kind": "edges",
                "nodes_path": None if nodes is None else str(Path(nodes).resolve()),
                "bytes": p.stat().st_size,
            },
            "built_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "mapfeat_version": mapfeat.__version__,
            "defaults": {
                "speed_limit_kmh_by_highway": {k: float(v) for k, v in config.default_speeds},
                "speed_limit_kmh_fallback": config.fallback_speed_kmh,
                "speed_limit_kmh_for_maxspeed_none": config.no_limit_kmh,
            },
            "edge_id_rule": (
                "edge ids of the file kept; rows with oneway false and no reverse row got a "
                "reverse edge with id max(edge_id)+1, +2, ... in row order"
            ),
        }
    )
    g.meta["counts"]["input_rows"] = int(rows)
    by_splits = int(g.meta["counts"].get("edges_added_by_splits", 0))
    g.meta["counts"]["reverse_edges_added"] = int(g.n_edges - rows - by_splits)
    return g
