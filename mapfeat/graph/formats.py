"""Road networks in the forms people have: osmnx GraphML and GeoDataFrames, GIS files.

- :func:`read_graphml` reads a GraphML file the way ``osmnx.save_graphml`` writes it
  (every attribute a string; lists as Python literals such as
  ``"['residential', 'tertiary']"``; edge ``geometry`` as WKT, absent for straight edges).
- :func:`read_vector` reads a shapefile, GeoPackage (or any file GDAL reads) with pyogrio,
  without geopandas.
- :func:`normalize_edges` and :func:`normalize_nodes` map the columns of osmnx
  (``osmid``, ``length``, ``maxspeed`` strings, list values, node ``highway`` tags,
  ``x``/``y``) onto the import columns of ``RoadGraph.from_tables`` and name every column
  the import does not use.
- :func:`to_wgs84` reprojects geometries and points from any CRS pyproj knows.
"""

from __future__ import annotations

import ast
import math
from pathlib import Path
from typing import Any

import numpy as np

from mapfeat.errors import EdgesFileError
from mapfeat.graph.maxspeed import parse_maxspeed

__all__ = [
    "read_graphml",
    "read_vector",
    "normalize_edges",
    "normalize_nodes",
    "is_osmnx_layout",
    "crs_of",
    "crs_name",
    "to_wgs84",
    "geoms_to_wgs84",
    "EDGE_COLUMNS",
    "as_list",
    "first_value",
]

#: The edge columns the import uses (``RoadGraph.from_tables``).
EDGE_COLUMNS = (
    "u",
    "v",
    "edge_id",
    "oneway",
    "highway",
    "maxspeed_kmh",
    "speed_limit_kmh",
    "name",
    "osm_way_id",
    "length_m",
    "reverse_edge_id",
    "geometry",
)
_NODE_TAGS = ("traffic_signals", "crossing", "give_way", "stop")
_GRAPHML_NS = "{http://graphml.graphdrawing.org/xmlns}"


# ------------------------------------------------------------------ list values


def as_list(value: Any) -> list | None:
    """The elements of a list value, else None.

    osmnx keeps several values where it merged OSM ways into one edge: a Python list in
    memory and GeoJSON (a JSON array), its string form ``"['a', 'b']"`` in GraphML,
    GeoPackage and shapefile attributes.
    """
    if isinstance(value, list | tuple | np.ndarray):
        return list(value)
    if isinstance(value, str):
        s = value.strip()
        if len(s) >= 2 and s[0] == "[" and s[-1] == "]":
            try:
                out = ast.literal_eval(s)
            except (ValueError, SyntaxError, MemoryError, RecursionError):
                return None
            return list(out) if isinstance(out, list | tuple) else None
    return None


def _is_missing(v: Any) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def first_value(value: Any) -> Any:
    """The first present element of a list value; any other value as it is."""
    items = as_list(value)
    if items is None:
        return value
    return next((x for x in items if not _is_missing(x)), None)


def _lowest_kmh(value: Any) -> float:
    """km/h of a ``maxspeed`` value; of several (merged ways), the lowest limit."""
    items = as_list(value)
    vals = [parse_maxspeed(x) for x in (items if items is not None else [value])]
    vals = [x for x in vals if not math.isnan(x)]
    return min(vals) if vals else math.nan


def _any_true(value: Any) -> Any:
    """One-way if any merged way is: never invent a direction osmnx did not list."""
    items = as_list(value)
    if items is None:
        return value
    truthy = {"yes", "true", "1", "-1"}
    return any(x is True or str(x).strip().lower() in truthy for x in items)


def _map(col, fn):
    """``fn`` of every value, computed once per distinct value where they are hashable."""
    import pandas as pd

    try:
        codes, uniq = pd.factorize(col, use_na_sentinel=True)
    except TypeError:  # list values (GeoJSON arrays): one by one
        vals = col.to_numpy(dtype=object)
        return pd.Series([fn(v) for v in vals], index=col.index, dtype=object)
    table = np.empty(len(uniq) + 1, dtype=object)
    table[:-1] = [fn(x) for x in np.asarray(uniq, dtype=object)]
    table[-1] = fn(None)
    return pd.Series(table[np.where(codes < 0, len(uniq), codes)], index=col.index, dtype=object)


def _has_lists(col) -> bool:
    import pandas as pd

    if pd.api.types.is_numeric_dtype(col) or pd.api.types.is_bool_dtype(col):
        return False  # object, or pandas 3's str: look at the values
    try:
        vals = pd.unique(col)
    except TypeError:  # unhashable: lists
        return True
    return any(as_list(v) is not None for v in np.asarray(vals, dtype=object))


# ------------------------------------------------------------------ column mapping


def is_osmnx_layout(columns) -> bool:
    """Whether an edges table is an osmnx export (``u``, ``v``, ``key``, ``osmid``):
    a directed graph listing every direction of travel as its own row."""
    return {"u", "v", "key", "osmid"} <= set(columns)


def normalize_edges(df, source: str):
    """Map an edges table onto the import columns; name the columns left unused.

    Parameters
    ----------
    df
        pandas DataFrame with ``u``, ``v``, ``geometry`` and any attributes.
    source
        Name for messages.

    Returns
    -------
    df : pandas.DataFrame
        ``osmid`` → ``osm_way_id`` (first of a list), ``length`` → ``length_m``,
        ``maxspeed`` (OSM strings such as ``"30 mph"``; of a list, the lowest) →
        ``maxspeed_kmh``, where the target column is absent; ``highway`` and ``name``
        lists → their first value, ``oneway`` lists → true if any is.
    unused : list of str
        The columns the import does not use, sorted.
    """
    import pandas as pd

    df = df.copy()
    renames = {"osmid": "osm_way_id", "length": "length_m", "maxspeed": "maxspeed_kmh"}
    used_src = set()
    for src, dst in renames.items():
        if src in df.columns and dst not in df.columns:
            used_src.add(src)
            if dst == "maxspeed_kmh":
                df[dst] = _map(df[src], _lowest_kmh).astype(float)
            elif dst == "osm_way_id":
                df[dst] = _map(df[src], lambda v, c=src: _int_or_none(first_value(v), source, c))
            else:
                df[dst] = _map(df[src], first_value)
    if "maxspeed_kmh" in df.columns and not pd.api.types.is_numeric_dtype(df["maxspeed_kmh"]):
        df["maxspeed_kmh"] = _map(df["maxspeed_kmh"], _lowest_kmh).astype(float)
    for col in ("highway", "name", "osm_way_id", "edge_id", "length_m"):
        if col in df.columns and _has_lists(df[col]):
            df[col] = _map(df[col], first_value)
    if "oneway" in df.columns and _has_lists(df["oneway"]):
        df["oneway"] = _map(df["oneway"], _any_true)
    unused = [c for c in df.columns if c not in EDGE_COLUMNS and c not in used_src]
    unused = sorted(str(c) for c in unused if c not in renames.values())
    keep = [c for c in df.columns if c in EDGE_COLUMNS]
    return df[keep], unused


def _int_or_none(v: Any, source: str, col: str):
    if _is_missing(v):
        return None
    try:
        return int(v)
    except (TypeError, ValueError):
        raise EdgesFileError(f"{source}: column {col!r}: not an integer id: {v!r}") from None


def _node_flags(hw: Any, cr: Any) -> int:
    from mapfeat.graph.osm import node_flags

    his = as_list(hw) or [hw]
    crs = as_list(cr) or [cr]
    f = 0
    for h in his:
        for c in crs:
            tags = {}
            if isinstance(h, str):
                tags["highway"] = h
            if isinstance(c, str):
                tags["crossing"] = c
            f |= node_flags(tags)
    return f


def normalize_nodes(ndf, source: str, need_id: bool = True):
    """Map a nodes table (ours or osmnx's) onto ``node_id``, ``lon``, ``lat`` and tags.

    Parameters
    ----------
    ndf
        pandas DataFrame: ``node_id`` or ``osmid``; a point ``geometry``, else
        ``lon``/``lat``, else ``x``/``y``; the tag booleans, or the OSM tags ``highway``
        (``traffic_signals``, ``crossing``, ``give_way``, ``stop``) and ``crossing``.
    source
        Name for messages.
    need_id
        False where the edges have no ``u``/``v`` (nodes are then matched by position):
        a table without ids gets ``node_id`` −1.

    Returns
    -------
    df : pandas.DataFrame
        ``node_id``, ``geometry`` (or ``lon``, ``lat``) and the four tag booleans.
    unused : list of str
        The columns not used (osmnx's ``street_count``: ``road_count`` is computed from
        the edges).
    """
    import pandas as pd

    idcol = next((c for c in ("node_id", "osmid") if c in ndf.columns), None)
    if idcol is None and need_id:
        raise EdgesFileError(f"{source}: nodes need a 'node_id' (or osmnx 'osmid') column")
    ids = ndf[idcol].to_numpy() if idcol else np.full(len(ndf), -1, dtype=np.int64)
    out = pd.DataFrame({"node_id": ids})
    used = {idcol}
    # the geometry is in the layer's CRS for sure; x/y of an osmnx GeoDataFrame stay
    # lon/lat after a to_crs, so they come second
    if "geometry" in ndf.columns:
        out["geometry"] = ndf["geometry"].to_numpy(dtype=object)
    elif "lon" in ndf.columns and "lat" in ndf.columns:
        out["lon"], out["lat"] = ndf["lon"].to_numpy(float), ndf["lat"].to_numpy(float)
    elif "x" in ndf.columns and "y" in ndf.columns:
        out["lon"], out["lat"] = ndf["x"].to_numpy(float), ndf["y"].to_numpy(float)
    else:
        raise EdgesFileError(f"{source}: nodes need lon/lat, x/y or a point geometry")
    used |= {"geometry", "lon", "lat", "x", "y"}  # one is the position, the rest repeat it
    given = [t for t in _NODE_TAGS if t in ndf.columns]
    if given:
        for t in given:
            out[t] = ndf[t].to_numpy()
        used |= set(given)
    elif "highway" in ndf.columns or "crossing" in ndf.columns:
        hw = ndf["highway"] if "highway" in ndf.columns else pd.Series([None] * len(ndf))
        cr = ndf["crossing"] if "crossing" in ndf.columns else pd.Series([None] * len(ndf))
        flags = np.array(
            [
                _node_flags(h, c)
                for h, c in zip(hw.to_numpy(object), cr.to_numpy(object), strict=True)
            ],
            dtype=np.int64,
        )
        for bit, t in enumerate(_NODE_TAGS):
            out[t] = (flags >> bit) & 1 > 0
        used |= {"highway", "crossing"} & set(ndf.columns)
    unused = sorted(str(c) for c in ndf.columns if c not in used)
    return out, unused


# ------------------------------------------------------------------ CRS


def crs_of(crs: Any, source: str):
    """A pyproj CRS, or None for WGS84 lon/lat (and for no CRS: GeoJSON/GeoParquet default).

    Raises
    ------
    EdgesFileError
        A CRS description pyproj does not understand.
    """
    if crs is None or (isinstance(crs, str) and not crs.strip()):
        return None
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    try:
        c = CRS.from_user_input(crs)
    except CRSError:
        raise EdgesFileError(f"{source}: unknown CRS {str(crs)[:80]!r}") from None
    if c.equals(CRS.from_epsg(4326), ignore_axis_order=True):
        return None
    return c


def crs_name(c) -> str:
    """Short name of a CRS for messages: ``EPSG:32633`` or its name."""
    auth = c.to_authority()
    return f"{auth[0]}:{auth[1]}" if auth else c.name


def to_wgs84(c, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates in CRS ``c`` -> WGS84 lon, lat."""
    from pyproj import Transformer

    t = Transformer.from_crs(c, "EPSG:4326", always_xy=True)
    lon, lat = t.transform(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
    return np.asarray(lon), np.asarray(lat)


def geoms_to_wgs84(c, geoms: np.ndarray) -> np.ndarray:
    """Shapely geometries in CRS ``c`` -> the same geometries in WGS84 lon/lat."""
    import shapely

    def fn(xy: np.ndarray) -> np.ndarray:
        lon, lat = to_wgs84(c, xy[:, 0], xy[:, 1])
        return np.column_stack([lon, lat])

    return shapely.transform(np.asarray(geoms, dtype=object), fn)


# ------------------------------------------------------------------ pyogrio


def read_vector(path: Path, layer: str | None, geom_type: str):
    """A layer of a GIS file (shapefile, GeoPackage, FlatGeobuf, ...) via pyogrio.

    Parameters
    ----------
    path
        The file.
    layer
        Layer name; None: a layer called ``edges`` (``nodes`` for points) if there is
        one, else the only layer with ``geom_type`` geometries.
    geom_type
        ``"LineString"`` or ``"Point"``.

    Returns
    -------
    df : pandas.DataFrame
        Attributes and ``geometry`` (WKB bytes).
    crs : str or None
        The layer's CRS as GDAL gives it.
    layer : str
        The layer read.
    """
    import pyogrio
    from pyogrio.errors import DataLayerError, DataSourceError

    try:
        layers = pyogrio.list_layers(path)
    except (DataSourceError, OSError) as exc:
        raise EdgesFileError(f"{path}: not a file GDAL reads ({_one_line(exc)})") from None
    names = [str(n) for n, _ in layers]
    if layer is None:
        layer = _pick_layer(path, layers, geom_type)
    elif layer not in names:
        raise EdgesFileError(f"{path}: no layer {layer!r} (layers: {', '.join(names)})")
    try:
        meta, table = pyogrio.read_arrow(path, layer=layer)
    except (DataSourceError, DataLayerError, OSError, ValueError) as exc:
        raise EdgesFileError(f"{path}: layer {layer!r}: unreadable ({_one_line(exc)})") from None
    gcol = meta.get("geometry_name") or "wkb_geometry"
    if gcol not in table.column_names:
        raise EdgesFileError(f"{path}: layer {layer!r} has no geometry")
    df = table.drop_columns([gcol]).to_pandas()
    df["geometry"] = np.asarray(table.column(gcol).to_pylist(), dtype=object)
    return df, meta.get("crs"), layer


def _pick_layer(path: Path, layers, geom_type: str) -> str:
    want = "nodes" if geom_type == "Point" else "edges"
    names = [str(n) for n, _ in layers]
    if want in names:
        return want
    fits = [str(n) for n, t in layers if t and str(t).replace("Multi", "").startswith(geom_type)]
    if len(fits) == 1:
        return fits[0]
    if len(names) == 1:
        return names[0]
    raise EdgesFileError(
        f"{path}: {len(names)} layers ({', '.join(names)}); name the {want} layer with "
        f"{'--nodes-layer' if geom_type == 'Point' else '--layer'}"
    )


def _one_line(exc: Exception) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


# ------------------------------------------------------------------ GraphML


def _typed(text: str | None, kind: str) -> Any:
    if text is None:
        return None
    if kind in ("int", "long"):
        try:
            return int(text)
        except ValueError:
            return text
    if kind in ("float", "double"):
        try:
            return float(text)
        except ValueError:
            return text
    if kind == "boolean":
        return text.strip().lower() in ("true", "1")
    return text


_XML_HEAD = 1 << 16


def _check_xml_head(path: Path) -> None:
    """Refuse XML with a DOCTYPE or entity declaration before parsing it.

    A DOCTYPE can only stand before the root element, so the head of the file (past the
    XML declaration and comments) shows it; entity expansion attacks need one.
    """
    import re

    try:
        with open(path, "rb") as fh:
            head = fh.read(_XML_HEAD)
    except OSError as exc:
        raise EdgesFileError(f"{path}: cannot read ({_one_line(exc)})") from None
    if b"<!DOCTYPE" in head.upper() or b"<!ENTITY" in head.upper():
        raise EdgesFileError(
            f"{path}: XML with a DOCTYPE or entity declaration is refused (unsafe)"
        )
    body = re.sub(rb"<\?.*?\?>|<!--.*?-->", b"", head, flags=re.DOTALL).lstrip(
        b"\xef\xbb\xbf \t\r\n"
    )
    if body.startswith(b"<!--") or not body:
        raise EdgesFileError(
            f"{path}: no root element in the first {_XML_HEAD // 1024} KiB (comment too long?)"
        )
    m = re.match(rb"<([A-Za-z_][\w.:-]*)", body)
    root = m.group(1).decode(errors="replace") if m else "?"
    if root.split(":")[-1] != "graphml":
        raise EdgesFileError(f"{path}: not GraphML (root element <{root}>)")


def read_graphml(path: Path):
    """Edges and nodes of a GraphML file (osmnx ``save_graphml`` layout).

    Parameters
    ----------
    path
        The ``.graphml`` file.

    Returns
    -------
    edges : pandas.DataFrame
        ``u``, ``v``, ``key`` (the ``id`` of each ``<edge>``), every edge attribute,
        ``geometry`` (shapely; straight from ``u`` to ``v`` where the file has none).
    nodes : pandas.DataFrame
        ``node_id`` and every node attribute (osmnx: ``x``, ``y``, ``street_count``,
        ``highway``, ...).
    graph : dict
        The graph attributes (osmnx: ``crs``, ``created_with``, ``simplified``) and
        ``directed`` (``edgedefault``).

    Raises
    ------
    EdgesFileError
        Missing, unsafe (DOCTYPE/entities), malformed or non-GraphML file; a node id that
        is not an integer; an edge naming a node the file lacks.
    """
    import xml.etree.ElementTree as ET

    import pandas as pd

    if not path.is_file():
        raise EdgesFileError(f"{path}: no such file")
    _check_xml_head(path)
    keys: dict[str, tuple[str, str, str, Any]] = {}
    graph: dict[str, Any] = {}
    node_rows: list[dict] = []
    edge_rows: list[dict] = []
    defaults: dict[str, dict] = {}

    def dflt(what: str) -> dict:
        if what not in defaults:  # every <key> precedes the graph's elements
            defaults[what] = {
                n: d for f, n, _, d in keys.values() if f in (what, "all") and d is not None
            }
        return defaults[what]

    try:
        # the C parser, element by element as each ends (a city's GraphML: 100 MB+)
        for _, el in ET.iterparse(str(path), events=("end",)):
            tag = el.tag.rpartition("}")[2]
            if tag == "edge":
                row = _graphml_data(el, keys, dflt("edge"))
                row["u"] = _graphml_id(el.get("source"), path, "edge source")
                row["v"] = _graphml_id(el.get("target"), path, "edge target")
                row["key"] = el.get("id")
                edge_rows.append(row)
                el.clear()
            elif tag == "node":
                row = _graphml_data(el, keys, dflt("node"))
                row["node_id"] = _graphml_id(el.get("id"), path, "node")
                node_rows.append(row)
                el.clear()
            elif tag == "key":
                kind = el.get("attr.type", "string")
                d = next((c for c in el if c.tag.rpartition("}")[2] == "default"), None)
                keys[el.get("id")] = (
                    el.get("for", "all"),
                    el.get("attr.name", el.get("id")),
                    kind,
                    None if d is None else _typed(d.text, kind),
                )
            elif tag == "graph" and "directed" not in graph:
                graph.update(_graphml_data(el, keys, dflt("graph")))
                graph["directed"] = el.get("edgedefault", "directed") == "directed"
                el.clear()
    except ET.ParseError as exc:
        raise EdgesFileError(f"{path}: not well-formed XML ({_one_line(exc)})") from None
    except OSError as exc:
        raise EdgesFileError(f"{path}: cannot read ({_one_line(exc)})") from None
    if "directed" not in graph:
        raise EdgesFileError(f"{path}: GraphML without a <graph>")
    nodes = pd.DataFrame(node_rows)
    edges = pd.DataFrame(edge_rows)
    if not len(edges):
        return edges, nodes, graph
    edges["geometry"] = _graphml_geometry(path, edges, nodes)
    return edges, nodes, graph


def _graphml_data(el, keys: dict, defaults: dict) -> dict:
    """The ``<data>`` children of an element, by attribute name, over the key defaults."""
    out = dict(defaults)
    for d in el:
        if d.tag.rpartition("}")[2] != "data":
            continue
        spec = keys.get(d.get("key"))
        name, kind = (spec[1], spec[2]) if spec else (d.get("key"), "string")
        out[name] = _typed(d.text, kind)
    return out


def _graphml_geometry(path: Path, edges, nodes) -> np.ndarray:
    """WKT where an edge has one, else the straight line between its nodes (osmnx)."""
    import shapely

    if not len(nodes) or "x" not in nodes.columns or "y" not in nodes.columns:
        raise EdgesFileError(f"{path}: GraphML nodes need x and y attributes (osmnx layout)")
    try:
        xy = np.column_stack([nodes["x"].to_numpy(dtype=float), nodes["y"].to_numpy(dtype=float)])
    except (TypeError, ValueError):
        raise EdgesFileError(f"{path}: node x/y must be numbers") from None
    ids = nodes["node_id"].to_numpy(dtype=np.int64)
    order = np.argsort(ids)
    sid = ids[order]
    u = edges["u"].to_numpy(dtype=np.int64)
    v = edges["v"].to_numpy(dtype=np.int64)
    pu = np.clip(np.searchsorted(sid, u), 0, sid.size - 1)
    pv = np.clip(np.searchsorted(sid, v), 0, sid.size - 1)
    bad = np.flatnonzero((sid[pu] != u) | (sid[pv] != v))
    if bad.size:
        i = int(bad[0])
        raise EdgesFileError(f"{path}: edge {i} ({u[i]} -> {v[i]}) names a node the file lacks")
    n = len(edges)
    geoms = np.empty(n, dtype=object)
    wkt = edges["geometry"].to_numpy(dtype=object) if "geometry" in edges.columns else None
    has = np.zeros(n, dtype=bool)
    if wkt is not None:
        has = np.array([isinstance(w, str) and bool(w.strip()) for w in wkt], dtype=bool)
    if has.any():
        try:
            geoms[has] = shapely.from_wkt(wkt[has])
        except shapely.errors.GEOSException as exc:
            raise EdgesFileError(
                f"{path}: an edge has bad geometry WKT ({_one_line(exc)})"
            ) from None
    straight = np.flatnonzero(~has)  # osmnx leaves straight edges without geometry
    if straight.size:
        pts = np.stack([xy[order[pu[straight]]], xy[order[pv[straight]]]], axis=1)
        geoms[straight] = shapely.linestrings(pts)
    return geoms


def _graphml_id(text: str | None, path: Path, what: str) -> int:
    try:
        return int(text)
    except (TypeError, ValueError):
        raise EdgesFileError(
            f"{path}: {what} id {text!r} is not an integer (OSM node id)"
        ) from None
