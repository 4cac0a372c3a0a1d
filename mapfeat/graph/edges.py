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

import numpy as np

from mapfeat.errors import EdgesFileError, InputError
from mapfeat.graph.config import GraphConfig
from mapfeat.graph.roadgraph import RoadGraph

__all__ = ["import_edges", "import_graphml", "read_edges_file"]

_LINES_SUFFIXES = (".geojsonl", ".geojsonseq", ".geojsons", ".jsonl", ".ndjson")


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
        WKB bytes (GeoParquet). ``df.attrs["crs"]`` is the file's CRS (None: WGS84
        lon/lat, the default of both formats); :func:`import_edges` reprojects.

    Raises
    ------
    EdgesFileError
        Missing or unreadable file, a feature without geometry.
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
        crs = None
        if b"geo" in md:
            geo = json.loads(md[b"geo"])
            crs = geo["columns"].get(geo["primary_column"], {}).get("crs")
        if "geometry" not in table.column_names:
            raise EdgesFileError(f"{p}: missing required column 'geometry'")
        df = table.to_pandas()
        if any(n is not None for n in df.index.names):  # GeoPandas writes its index too:
            df = df.reset_index()  # osmnx's edges are indexed by (u, v, key)
        df.attrs["crs"] = crs  # absent: OGC:CRS84
        return df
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
    crs = (doc.get("crs") or {}).get("properties", {}).get("name")  # GDAL writes one
    df = _features_to_frame(doc["features"], p, "feature", geom_type)
    df.attrs["crs"] = crs
    return df


_OGR_SUFFIXES = (".shp", ".gpkg", ".fgb", ".gml", ".sqlite", ".zip", ".gdb", ".tab", ".kml")


def _read_any(p: Path, layer: str | None, geom_type: str):
    """(DataFrame, crs, format) of GeoParquet, GeoJSON(L) or any GDAL file."""
    if not p.exists():
        raise EdgesFileError(f"{p}: no such file")
    ogr = p.is_dir() or p.name.lower().endswith(_OGR_SUFFIXES)
    if not ogr and p.is_file():
        with open(p, "rb") as fh:
            head = fh.read(16)
        ogr = head.startswith(b"SQLite format 3") or head[:4] == b"\x00\x00\x27\x0a"
    if ogr:
        from mapfeat.graph.formats import read_vector

        df, crs, layer = read_vector(p, layer, geom_type)
        fmt = {"gpkg": "gpkg", "shp": "shapefile"}.get(p.suffix.lower().lstrip("."), "ogr")
        return df, crs, fmt, layer
    if layer is not None:
        raise EdgesFileError(f"{p}: --layer is for GeoPackage and other multi-layer files")
    df = read_edges_file(p, geom_type=geom_type)
    fmt = "geoparquet" if _is_parquet(p) else "geojson"
    return df, df.attrs.get("crs"), fmt, None


def _is_parquet(p: Path) -> bool:
    with open(p, "rb") as fh:
        return fh.read(4) == b"PAR1"


def import_edges(
    path: str | os.PathLike,
    config: GraphConfig | None = None,
    nodes: str | os.PathLike | None = None,
    *,
    layer: str | None = None,
    nodes_layer: str | None = None,
) -> RoadGraph:
    """Build a graph from an external edges file (``mapfeat graph --edges``).

    Parameters
    ----------
    path
        The edges: GeoParquet, GeoJSON, GeoJSON lines (see :func:`read_edges_file`), a
        shapefile, a GeoPackage or another file GDAL reads (pyogrio), in any CRS
        (reprojected to WGS84). Our columns or osmnx's (``ox.graph_to_gdfs``,
        ``ox.save_graph_geopackage``): see :func:`mapfeat.graph.formats.normalize_edges`.
    config
        Speed-limit defaults for edges without ``maxspeed_kmh``.
    nodes
        Optional nodes file (``node_id`` or osmnx ``osmid``; a point geometry, ``lon``/
        ``lat`` or ``x``/``y``; tag booleans or the OSM ``highway`` tag). Without it, a
        GeoPackage's ``nodes`` layer is read where there is one.
    layer, nodes_layer
        Layer names in multi-layer files (default: ``edges`` / ``nodes``, or the only
        layer of the right geometry type).

    Returns
    -------
    RoadGraph
        The graph. Edge ids of the file are kept exactly; rows with ``oneway`` false get
        a reverse edge with a new id (``max(edge_id) + 1, ...`` in row order) unless
        their reverse is already a row (osmnx tables list every direction: nothing is
        added). Missing ``length_m`` is computed, missing ``edge_id`` assigned (row
        number). ``meta["source"]`` records the format, layer, CRS and the columns not
        used.

    Raises
    ------
    EdgesFileError
        Unreadable file, unknown CRS, missing ``u``/``v``/``geometry``, bad geometry or
        ids.
    EmptyGraphError
        No edge.
    """
    config = config or GraphConfig()
    p = Path(path)
    df, crs, fmt, layer = _read_any(p, layer, "LineString")
    ndf, ncrs, nsrc, nlayer = None, None, None, None
    if nodes is not None:
        nsrc = Path(nodes)
        ndf, ncrs, _, nlayer = _read_any(nsrc, nodes_layer, "Point")
    elif fmt == "gpkg":
        import pyogrio

        if "nodes" in [str(n) for n, _ in pyogrio.list_layers(p)]:
            nsrc = p
            ndf, ncrs, _, nlayer = _read_any(p, nodes_layer or "nodes", "Point")
    source = {
        "path": str(p.resolve()),
        "kind": "edges",
        "format": fmt,
        "layer": layer,
        "nodes_path": None if nsrc is None else str(nsrc.resolve()),
        "nodes_layer": nlayer,
        "bytes": p.stat().st_size if p.is_file() else None,
    }
    return _build(df, crs, ndf, ncrs, config, str(p), source, graphml=False, every_direction=None)


def import_graphml(path: str | os.PathLike, config: GraphConfig | None = None) -> RoadGraph:
    """Build a graph from a GraphML file as osmnx writes it (``mapfeat graph --graphml``).

    Parameters
    ----------
    path
        ``ox.save_graphml`` output: nodes with ``x``, ``y`` (and ``highway``,
        ``street_count``), edges with ``osmid``, ``highway``, ``name``, ``oneway``,
        ``maxspeed``, ``lanes``, ``length``, ``geometry`` (WKT), ``reversed``; the graph's
        ``crs`` (a projected graph is reprojected to WGS84).
    config
        Speed-limit defaults.

    Returns
    -------
    RoadGraph
        The graph: node ids are the GraphML node ids (OSM ids), every GraphML edge is a
        directed edge (a directed graph lists both directions of a two-way road; an
        undirected one gets both), ``edge_id`` = the edge's position in the file.

    Raises
    ------
    EdgesFileError
        Unreadable, unsafe or non-GraphML file, missing node coordinates.
    EmptyGraphError
        No edge.
    """
    from mapfeat.errors import EmptyGraphError
    from mapfeat.graph.formats import read_graphml

    config = config or GraphConfig()
    p = Path(path)
    edges, nodes, graph = read_graphml(p)
    if not len(edges):
        raise EmptyGraphError(f"{p}: GraphML without edges")
    if not graph.get("directed", True):
        edges["oneway"] = False  # undirected: both directions
    source = {
        "path": str(p.resolve()),
        "kind": "graphml",
        "format": "graphml",
        "created_with": graph.get("created_with"),
        "bytes": p.stat().st_size,
    }
    directed = bool(graph.get("directed", True))
    return _build(
        edges, graph.get("crs"), nodes, graph.get("crs"), config, str(p), source,
        graphml=True, every_direction=directed,
    )  # fmt: skip


def _build(df, crs, ndf, ncrs, config, where: str, source: dict, *, graphml, every_direction):
    """Columns mapped, CRS reprojected, geometry oriented, then ``from_tables``.

    ``every_direction``: the table lists each direction of travel as a row (a directed
    GraphML, an osmnx export), so no reverse edge is added; None: detect osmnx columns.
    """
    import mapfeat
    from mapfeat.graph.formats import (
        crs_name,
        crs_of,
        geoms_to_wgs84,
        is_osmnx_layout,
        normalize_edges,
        normalize_nodes,
        to_wgs84,
    )
    from mapfeat.graph.roadgraph import _to_shapely

    rows = len(df)
    osmnx = is_osmnx_layout(df.columns) if every_direction is None else every_direction
    df, unused = normalize_edges(df, where)
    c = crs_of(crs, where)
    if c is not None and "geometry" in df.columns and rows:
        df["geometry"] = geoms_to_wgs84(c, _to_shapely(df["geometry"].to_numpy(object), where))
    unused_nodes: list[str] = []
    if ndf is not None:
        if graphml and "x" in ndf.columns:  # x/y are in the graph's CRS; lon/lat extra
            ndf = ndf.drop(columns=[k for k in ("lon", "lat") if k in ndf.columns])
        no_uv = "u" not in df.columns and "v" not in df.columns
        ndf, unused_nodes = normalize_nodes(
            ndf, where if graphml else source["nodes_path"], need_id=not no_uv
        )
        nc = crs_of(ncrs, where)
        if nc is not None:
            if "lon" in ndf.columns:
                ndf["lon"], ndf["lat"] = to_wgs84(nc, ndf["lon"], ndf["lat"])
            else:
                ndf["geometry"] = geoms_to_wgs84(
                    nc, _to_shapely(ndf["geometry"].to_numpy(object), "nodes")
                )
    derived = None
    if "u" not in df.columns and "v" not in df.columns and "geometry" in df.columns and rows:
        df, ndf, derived = _ends_as_nodes(df, ndf, where)
    flipped = 0
    if osmnx and ndf is not None and rows:
        df, flipped = _orient(df, ndf)
    g = RoadGraph.from_tables(df, ndf, config=config, add_reverse=not osmnx, source=where)
    source = {
        **source,
        "crs": None if c is None else crs_name(c),
        "reprojected": c is not None,
        "layout": "every direction a row" if osmnx else "two-way rows get a reverse",
        "unused_edge_columns": unused,
        "unused_node_columns": unused_nodes,
    }
    g.meta.update(
        {
            "source": source,
            "built_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "mapfeat_version": mapfeat.__version__,
            "defaults": {
                "speed_limit_kmh_by_highway": {k: float(v) for k, v in config.default_speeds},
                "speed_limit_kmh_fallback": config.fallback_speed_kmh,
                "speed_limit_kmh_for_maxspeed_none": config.no_limit_kmh,
            },
            "edge_id_rule": (
                "edge ids of the file kept (row numbers where it has none); rows with "
                "oneway false and no reverse row got a reverse edge with id max(edge_id)+1, "
                "+2, ... in row order (osmnx: every direction is a row, none added); pieces "
                "of cut loops and parallel roads after those"
            ),
        }
    )
    by_splits = int(g.meta["counts"].get("edges_added_by_splits", 0))
    if derived is not None:
        g.meta["source"]["u_v_from_line_ends"] = True
        g.meta["counts"]["nodes_not_at_a_line_end"] = derived
    g.meta["counts"]["input_rows"] = int(rows)
    g.meta["counts"]["reverse_edges_added"] = int(g.n_edges - rows - by_splits)
    g.meta["counts"]["geometries_reversed"] = int(flipped)
    return g


def _ends_as_nodes(df, ndf, where: str):
    """``u``/``v`` for lines without them: line ends at the same point are one node.

    Points are the same where they agree to 1e-7 degrees (about 1 cm). Ids are 1, 2, ...
    in the order of the points (lon, then lat). A nodes table is matched by position:
    its ids are replaced by those of the line end at the same point; nodes at no line
    end are dropped (counted). Lines that cross without sharing an end stay unconnected.
    """
    import shapely

    from mapfeat.graph.roadgraph import _to_shapely

    geoms = _to_shapely(df["geometry"].to_numpy(object), where)
    types = shapely.get_type_id(geoms)
    bad = np.flatnonzero(types != 1)
    if bad.size:
        what = "no geometry" if geoms[bad[0]] is None else "not a LineString"
        raise EdgesFileError(f"{where}: row {int(bad[0])}: {what}")
    ends = np.concatenate(
        [
            shapely.get_coordinates(shapely.get_point(geoms, 0)),
            shapely.get_coordinates(shapely.get_point(geoms, -1)),
        ]
    )
    pts = ends
    if ndf is not None:
        if "lon" in ndf.columns:
            nll = ndf[["lon", "lat"]].to_numpy(float)
        else:
            nll = shapely.get_coordinates(_to_shapely(ndf["geometry"].to_numpy(object), "nodes"))
        pts = np.concatenate([ends, nll])
    key = np.round(pts * 1e7).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    ids = inv.ravel().astype(np.int64) + 1
    n = len(df)
    df = df.copy()
    df["u"], df["v"] = ids[:n], ids[n : 2 * n]
    dropped = 0
    if ndf is not None:
        nid = ids[2 * n :]
        at_end = np.isin(nid, ids[: 2 * n])
        dropped = int((~at_end).sum())
        ndf = ndf.loc[at_end].copy()
        ndf["node_id"] = nid[at_end]
    return df, ndf, dropped


def _orient(df, ndf):
    """Reverse geometries drawn from ``v`` to ``u`` (seen in older osmnx exports)."""
    import shapely

    from mapfeat.graph.roadgraph import _to_shapely

    geoms = _to_shapely(df["geometry"].to_numpy(object), "edges")
    if "lon" in ndf.columns:
        ll = ndf[["lon", "lat"]].to_numpy(float)
    else:
        ll = shapely.get_coordinates(_to_shapely(ndf["geometry"].to_numpy(object), "nodes"))
    ids = pd_ids(ndf["node_id"])
    order = np.argsort(ids)
    sid = ids[order]

    def at(col):
        q = pd_ids(df[col])
        k = np.clip(np.searchsorted(sid, q), 0, max(sid.size - 1, 0))
        ok = sid[k] == q if sid.size else np.zeros(q.size, bool)
        return ll[order[k]], ok

    pu, oku = at("u")
    pv, okv = at("v")
    first = shapely.get_coordinates(shapely.get_point(geoms, 0))
    last = shapely.get_coordinates(shapely.get_point(geoms, -1))
    d_keep = np.hypot(*(first - pu).T) + np.hypot(*(last - pv).T)
    d_flip = np.hypot(*(first - pv).T) + np.hypot(*(last - pu).T)
    flip = oku & okv & (d_flip < d_keep)
    if flip.any():
        geoms = geoms.copy()
        geoms[flip] = shapely.reverse(geoms[flip])
        df = df.copy()
        df["geometry"] = geoms
    return df, int(flip.sum())


def pd_ids(col) -> np.ndarray:
    """int64 ids of a column (ints, floats or numeric strings)."""
    import pandas as pd

    return pd.to_numeric(col, errors="coerce").fillna(-(2**62)).to_numpy(np.int64)
