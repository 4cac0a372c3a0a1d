"""The in-memory road graph: flat numpy arrays, CSR adjacency, a nearest-edge query.

Nodes and edges are addressed by **index** (``0..N-1``, ``0..E-1``); the persistent ids
(``node_id``, ``edge_id``) are arrays beside them. Edge geometry is kept flattened, in
WGS84 and in a local transverse Mercator projection centred on the data (metres), with
the cumulative distance of every vertex along its edge. See ``docs/graph.md`` and the
``RoadGraph`` contract in ``docs/architecture.md``.
"""

from __future__ import annotations

import functools
import json
import math
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from mapfeat.errors import EdgesFileError, EmptyGraphError, InputError
from mapfeat.graph import _nearest
from mapfeat.graph.config import GraphConfig

__all__ = ["RoadGraph", "Candidates", "local_crs", "FORMAT_VERSION"]

#: Version of the graph folder layout (``meta.json`` ``version``).
FORMAT_VERSION = 1

_NODE_TAGS = ("traffic_signals", "crossing", "give_way", "stop")
_INT32_MAX = np.iinfo(np.int32).max


#: Cells of a grid up to which the compiled query looks its cells up in a dense table
#: (8 bytes a cell) instead of a binary search of the occupied ones.
_DENSE_MAX_CELLS = 1 << 23


def _dense_starts(grid: dict[str, Any]) -> np.ndarray:
    """First entry of every cell ``key`` in ``grid``, and the end (``n_cells + 1``
    values; empty where the grid has more than ``_DENSE_MAX_CELLS`` cells)."""
    n_cells = int(grid["nx"]) * int(grid["ny"])
    if n_cells > _DENSE_MAX_CELLS:
        return np.empty(0, np.int64)
    starts = grid["starts"]
    count = np.zeros(n_cells, np.int64)
    count[grid["keys"]] = np.diff(starts)
    return np.concatenate([[0], np.cumsum(count)]).astype(np.int64)


class Candidates(NamedTuple):
    """Edges near query points: equal-length arrays, sorted by point then distance.

    Attributes
    ----------
    point
        Index of the query point (sorted ascending).
    edge
        Edge index.
    dist
        Distance (m, local projection) from the point to the edge.
    offset
        Distance (m) along the edge's projected polyline (``edge_len_xy``) from ``u`` to
        the projection point.
    px, py
        The projection point (m, local projection).
    """

    point: np.ndarray
    edge: np.ndarray
    dist: np.ndarray
    offset: np.ndarray
    px: np.ndarray
    py: np.ndarray


def local_crs(lon0: float, lat0: float) -> str:
    """PROJ string of the transverse Mercator projection centred on ``(lon0, lat0)``.

    Parameters
    ----------
    lon0, lat0
        Centre in WGS84 degrees (rounded to 1e-6 degrees for reproducibility).

    Returns
    -------
    str
        ``+proj=tmerc +lat_0=.. +lon_0=.. +k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs``.
    """
    return (
        f"+proj=tmerc +lat_0={round(float(lat0), 6)} +lon_0={round(float(lon0), 6)} "
        "+k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"
    )


#: The exact string :func:`local_crs` writes, with its two parameters captured.
_LOCAL_CRS = re.compile(
    r"\+proj=tmerc \+lat_0=(\S+) \+lon_0=(\S+) \+k=1 \+x_0=0 \+y_0=0 \+ellps=WGS84 "
    r"\+units=m \+no_defs"
)


def _wgs84_transformers(crs: str):
    """``(WGS84 -> crs, crs -> WGS84)`` pyproj transformers, lon/lat order.

    ``Transformer.from_crs`` searches PROJ's database for the operation (~20 ms per
    transformer, paid per graph and so per matched trace); for the projection
    :func:`local_crs` writes, the operation it finds is known: degrees to radians and
    the transverse Mercator, here built directly from that pipeline (~0.2 ms, the same
    numbers). Any other CRS goes through ``from_crs``."""
    from pyproj import Transformer

    m = _LOCAL_CRS.fullmatch(crs.strip()) if isinstance(crs, str) else None
    if m is None:
        return (
            Transformer.from_crs("EPSG:4326", crs, always_xy=True),
            Transformer.from_crs(crs, "EPSG:4326", always_xy=True),
        )
    tm = f"+proj=tmerc +lat_0={m[1]} +lon_0={m[2]} +k=1 +x_0=0 +y_0=0 +ellps=WGS84"
    return (
        Transformer.from_pipeline(
            f"+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad +step {tm}"
        ),
        Transformer.from_pipeline(
            f"+proj=pipeline +step +inv {tm} +step +proj=unitconvert +xy_in=rad +xy_out=deg"
        ),
    )


def _geod():
    from pyproj import Geod

    return Geod(ellps="WGS84")


def _as_pandas(table: Any, what: str):
    import pandas as pd

    if table is None:
        return None
    if isinstance(table, pd.DataFrame):
        return table
    if hasattr(table, "to_pandas"):  # pyarrow.Table / RecordBatch
        return table.to_pandas()
    raise InputError(f"{what}: expected a pandas DataFrame or pyarrow Table, got {type(table)}")


def _to_shapely(values: Any, what: str) -> np.ndarray:
    """Geometry column (shapely objects, WKB bytes or WKT strings) -> shapely array."""
    import shapely

    arr = np.asarray(values, dtype=object)
    if arr.size == 0:
        return arr
    first = next((g for g in arr if g is not None), None)
    try:
        if isinstance(first, bytearray | memoryview):
            arr = np.array([None if g is None else bytes(g) for g in arr], dtype=object)
            first = b""
        if isinstance(first, bytes):
            return shapely.from_wkb(arr)
        if isinstance(first, str):
            return shapely.from_wkt(arr)
        return arr
    except Exception as exc:  # shapely.errors.GEOSException and friends
        raise EdgesFileError(f"{what}: unreadable geometry ({exc})") from None


def _wkb_buffers(values: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """(bytes as uint8, offsets int64[n+1]) of a WKB column, or None if not plain bytes."""
    import pyarrow as pa

    if isinstance(values, pa.ChunkedArray):
        values = values.combine_chunks()
    if isinstance(values, pa.Array):
        if values.null_count or not (
            pa.types.is_binary(values.type) or pa.types.is_large_binary(values.type)
        ):
            return None
        _, obuf, dbuf = values.buffers()
        odt = np.int32 if pa.types.is_binary(values.type) else np.int64
        offs = np.frombuffer(obuf, dtype=odt)[values.offset : values.offset + len(values) + 1]
        data = np.frombuffer(dbuf, dtype=np.uint8) if dbuf is not None else np.empty(0, np.uint8)
        return data, offs.astype(np.int64)
    vals = np.asarray(values, dtype=object)
    if vals.size == 0 or not all(type(v) is bytes for v in vals):
        return None
    lens = np.fromiter(map(len, vals), dtype=np.int64, count=vals.size)
    offs = np.zeros(vals.size + 1, dtype=np.int64)
    np.cumsum(lens, out=offs[1:])
    return np.frombuffer(b"".join(vals), dtype=np.uint8), offs


def _fast_wkb_lines(values: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """Coordinates and vertex counts of little-endian 2-D WKB LineStrings, in numpy.

    Returns None for anything else (nulls, other types, Z/M, big-endian), so that the
    caller falls back to shapely and its precise error messages.
    """
    bufs = _wkb_buffers(values)
    if bufs is None:
        return None
    data, offs = bufs
    n = offs.size - 1
    starts = offs[:-1]
    lens = np.diff(offs)
    if n == 0 or np.any(lens < 9):
        return None
    if np.any(data[starts] != 1):
        return None
    hdr = data[starts[:, None] + np.arange(1, 9)]
    gtype = hdr[:, :4].copy().view("<u4").ravel()
    npts = hdr[:, 4:].copy().view("<u4").ravel().astype(np.int64)
    if np.any(gtype != 2) or np.any(lens != 9 + 16 * npts):
        return None
    # drop the 9 header bytes of every geometry: what is left are the coordinates, in order
    keep = np.ones(data.size, dtype=bool)
    keep[(starts[:, None] + np.arange(9)).ravel()] = False
    keep[offs[-1] :] = False
    keep[: offs[0]] = False
    out = data[keep].view("<f8")
    return out.reshape(-1, 2), npts


def _shapely_lines(values: Any, source: str, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coordinates, vertex counts and row index of a LineString column, via shapely."""
    import shapely

    if hasattr(values, "to_pylist"):
        values = values.to_pylist()
    geoms = _to_shapely(np.asarray(values, dtype=object), source)
    missing = np.flatnonzero(shapely.is_missing(geoms))
    if missing.size:
        raise EdgesFileError(f"{source}: row {int(missing[0])}: no geometry")
    types = shapely.get_type_id(geoms)
    bad = np.flatnonzero(types != 1)
    if bad.size:
        gt = int(types[bad[0]])
        name = {
            0: "Point",
            2: "LinearRing",
            3: "Polygon",
            4: "MultiPoint",
            5: "MultiLineString",
        }.get(gt, f"geometry of type {gt}")
        raise EdgesFileError(f"{source}: row {int(bad[0])}: geometry is a {name}, not a LineString")
    coords, cidx = shapely.get_coordinates(geoms, return_index=True)
    counts = np.bincount(cidx, minlength=n)
    return coords, counts, cidx


def _nullable_int(df, name: str, source: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(int64 values, present mask) of a nullable integer column, or None if absent."""
    import pandas as pd

    if name not in df.columns:
        return None
    try:
        col = pd.array(df[name], dtype="Int64")
    except (TypeError, ValueError):
        raise EdgesFileError(f"{source}: column {name!r} must hold integers") from None
    mask = ~np.asarray(col.isna())
    return np.asarray(col.to_numpy(dtype=np.int64, na_value=0)), mask


def _check_twins(
    rev: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    coords: np.ndarray,
    offsets: np.ndarray,
    source: str,
) -> None:
    """Raise unless every given twin pair is mutual with swapped ends and reversed vertices."""
    i = np.flatnonzero(rev >= 0)
    r = rev[i]
    counts = np.diff(offsets)
    bad = (rev[r] != i) | (u[i] != v[r]) | (v[i] != u[r]) | (counts[i] != counts[r])
    if not bad.any():
        c = counts[i]
        loc = np.arange(c.sum()) - np.repeat(np.cumsum(c) - c, c)
        p1 = np.repeat(offsets[i], c) + loc
        p2 = np.repeat(offsets[r] + c - 1, c) - loc
        neq = ~np.all(coords[p1] == coords[p2], axis=1)
        bad = np.bincount(np.repeat(np.arange(i.size), c), weights=neq, minlength=i.size) > 0
    if bad.any():
        row = int(i[np.flatnonzero(bad)[0]])
        raise EdgesFileError(
            f"{source}: row {row}: reverse_edge_id names an edge that is not this one reversed "
            "(swapped u/v, reversed vertices, naming it back)"
        )


def _bool_column(df, name: str, default: bool, what: str) -> np.ndarray:
    if name not in df.columns:
        return np.full(len(df), default, dtype=bool)
    import pandas as pd

    col = df[name]
    if col.dtype == bool:
        return col.to_numpy()
    if col.dtype.name == "boolean":  # nullable pandas booleans
        return col.fillna(default).to_numpy(dtype=bool)
    vals = col.to_numpy(dtype=object)
    out = np.empty(len(vals), dtype=bool)
    for i, v in enumerate(vals):
        if not isinstance(v, str) and pd.isna(v):
            out[i] = default
        elif isinstance(v, bool | np.bool_) or (
            isinstance(v, int | np.integer | float | np.floating) and v in (0, 1)
        ):
            out[i] = bool(v)
        elif isinstance(v, str) and v.strip().lower() in ("yes", "true", "1"):
            out[i] = True
        elif isinstance(v, str) and v.strip().lower() in ("no", "false", "0", ""):
            out[i] = False
        else:
            raise EdgesFileError(f"{what}: row {i}: column {name!r}: not a boolean: {v!r}")
    return out


def _int_ids(df, name: str, what: str) -> np.ndarray:
    import pandas as pd

    col = df[name]
    if col.isna().any():
        row = int(np.flatnonzero(col.isna().to_numpy())[0])
        raise EdgesFileError(f"{what}: row {row}: column {name!r} is missing")
    try:
        num = pd.to_numeric(col, errors="raise")
    except (ValueError, TypeError):
        raise EdgesFileError(f"{what}: column {name!r} must hold integer ids") from None
    vals = num.to_numpy()
    if vals.dtype.kind == "f":
        if not np.all(np.isfinite(vals)) or np.any(vals != np.round(vals)):
            raise EdgesFileError(f"{what}: column {name!r} must hold integer ids")
    return vals.astype(np.int64)


def _nullable_float(df, name: str) -> np.ndarray | None:
    import pandas as pd

    if name not in df.columns:
        return None
    return pd.to_numeric(df[name], errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)


def _object_column(df, name: str) -> np.ndarray | None:
    import pandas as pd

    if name not in df.columns:
        return None
    try:
        codes, uniques = pd.factorize(df[name], use_na_sentinel=True)
    except TypeError:  # list values (osmnx merged ways): the first, as the importers do
        from mapfeat.graph.formats import first_value

        col = pd.Series([first_value(v) for v in df[name].to_numpy(dtype=object)], dtype=object)
        codes, uniques = pd.factorize(col, use_na_sentinel=True)
    table = np.empty(len(uniques) + 1, dtype=object)  # last slot: None for missing
    table[:-1] = [str(u) for u in uniques]  # one object per distinct value (memory)
    table[-1] = None
    return table[np.where(codes < 0, len(uniques), codes)]


def _segments_of(offsets: np.ndarray) -> np.ndarray:
    """Global index of the first vertex of every segment (vertex j, j+1 in one edge)."""
    counts = np.diff(offsets) - 1
    starts = np.repeat(offsets[:-1] - np.cumsum(np.r_[0, counts[:-1]]), counts)
    return starts + np.arange(counts.sum(), dtype=np.int64)


class RoadGraph:
    """A directed road graph held as flat numpy arrays.

    Build one with :meth:`from_tables` (tables with the columns of a graph folder's ``edges.parquet`` / ``nodes.parquet``),
    :meth:`load` (a graph folder) or :func:`mapfeat.graph.build_graph` (OSM). All
    arrays are documented in ``docs/architecture.md`` (RoadGraph contract) and
    ``docs/graph.md``; treat them as read-only.
    """

    # ------------------------------------------------------------------ construction
    def __init__(self, **arrays: Any) -> None:
        for name, value in arrays.items():
            setattr(self, name, value)
        self._cache: dict[str, Any] = {}

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_cache"] = {}
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)

    def __repr__(self) -> str:
        return f"RoadGraph({self.n_nodes} nodes, {self.n_edges} edges, crs={self.crs!r})"

    @property
    def n_nodes(self) -> int:
        """Number of nodes N."""
        return int(self.node_id.shape[0])

    @property
    def n_edges(self) -> int:
        """Number of directed edges E."""
        return int(self.edge_id.shape[0])

    @classmethod
    def from_tables(
        cls,
        edges: Any,
        nodes: Any = None,
        meta: dict | None = None,
        *,
        config: GraphConfig | None = None,
        add_reverse: bool = True,
        split_loops: bool = True,
        source: str = "edges table",
    ) -> RoadGraph:
        """Build a graph from an edges table and an optional nodes table.

        Parameters
        ----------
        edges
            pandas DataFrame or pyarrow Table, one row per edge: ``u``, ``v`` (node ids)
            and ``geometry`` (LineStrings in WGS84 lon/lat as shapely objects, WKB bytes
            or WKT), optionally ``edge_id``, ``oneway`` (default false), ``highway``,
            ``maxspeed_kmh``, ``speed_limit_kmh``, ``name``, ``osm_way_id``,
            ``length_m`` and ``reverse_edge_id``.
        nodes
            Optional table with ``node_id`` and either ``lon``/``lat`` or a point
            ``geometry``, and the boolean tags ``traffic_signals``, ``crossing``,
            ``give_way``, ``stop`` (false where absent). Nodes referenced by edges but
            missing here take the edge's end vertex as their position.
        meta
            Extra metadata; a ``projection.proj`` entry fixes the local projection
            (otherwise a transverse Mercator centred on the nodes' bounding box).
        config
            Speed-limit defaults for edges without ``speed_limit_kmh``.
        add_reverse
            Two-way rule: every row with ``oneway`` false whose reverse twin (``u`` and
            ``v`` swapped, the same vertices reversed, or named by ``reverse_edge_id``)
            is not in the table gets a reverse edge, appended after all given rows with
            new ids ``max(edge_id) + 1, + 2, ...`` in row order. Given ids are kept
            exactly. A one-row-per-road table and a table that already lists both
            directions therefore give the same graph. False: take rows as they are.
        split_loops
            Cut every edge from a node to itself into three and every road parallel to
            another (same two end nodes) into two (:mod:`mapfeat.graph.topology`): the
            first piece keeps the row's ``edge_id``, the others get new ids after every
            other id, in row order; cut vertices become nodes with new ids below every
            id in use; the pieces' ``length_m`` is computed. False: take the edges as
            they are (``load``: a saved graph is already cut).
        source
            Name used in error messages.

        Returns
        -------
        RoadGraph
            The graph; missing ``length_m`` is computed (WGS84 geodesic), missing
            ``edge_id`` assigned (row number), ``edge_reverse`` pairs twins.

        Raises
        ------
        EdgesFileError
            Missing ``u``/``v``/``geometry``, geometry that is not a LineString with at
            least two points, duplicate edge ids, bad values.
        EmptyGraphError
            No edge at all.
        """
        import shapely

        config = config or GraphConfig()
        meta = dict(meta or {})
        geom_col = None
        if hasattr(edges, "column_names") and "geometry" in edges.column_names:
            geom_col = edges.column("geometry")  # pyarrow: parse WKB without pandas
            edges = edges.drop_columns(["geometry"])
        df = _as_pandas(edges, source)
        if geom_col is None and "geometry" in df.columns:
            geom_col = df["geometry"].to_numpy(dtype=object)
        for col in ("u", "v"):
            if col not in df.columns:
                raise EdgesFileError(f"{source}: missing required column {col!r}")
        if geom_col is None:
            raise EdgesFileError(f"{source}: missing required column 'geometry'")
        if len(df) == 0:
            raise EmptyGraphError(f"{source}: no edges")
        df = df.reset_index(drop=True)
        u_id = _int_ids(df, "u", source)
        v_id = _int_ids(df, "v", source)
        fast = _fast_wkb_lines(geom_col)
        if fast is not None:
            coords, counts = fast
            cidx = np.repeat(np.arange(len(df)), counts)
        else:
            coords, counts, cidx = _shapely_lines(geom_col, source, len(df))
        del geom_col, fast, edges  # free the WKB buffers early (load of big graphs)
        short = np.flatnonzero(counts < 2)
        if short.size:
            raise EdgesFileError(
                f"{source}: row {int(short[0])}: LineString has fewer than 2 points"
            )
        if not np.all(np.isfinite(coords)):
            row = int(cidx[np.flatnonzero(~np.isfinite(coords).all(axis=1))[0]])
            raise EdgesFileError(f"{source}: row {row}: non-finite coordinate")
        if np.any(np.abs(coords[:, 0]) > 180) or np.any(np.abs(coords[:, 1]) > 90):
            row = int(
                cidx[np.flatnonzero((np.abs(coords[:, 0]) > 180) | (np.abs(coords[:, 1]) > 90))[0]]
            )
            raise EdgesFileError(f"{source}: row {row}: coordinates are not WGS84 lon/lat degrees")
        offsets = np.zeros(len(df) + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])

        if "edge_id" in df.columns:
            edge_id = _int_ids(df, "edge_id", source)
        else:
            edge_id = np.arange(len(df), dtype=np.int64)
        uniq, first = np.unique(edge_id, return_index=True)
        if uniq.size != edge_id.size:
            dup_mask = np.ones(edge_id.size, dtype=bool)
            dup_mask[first] = False
            row = int(np.flatnonzero(dup_mask)[0])
            raise EdgesFileError(f"{source}: row {row}: duplicate edge_id {int(edge_id[row])}")
        oneway = _bool_column(df, "oneway", False, source)
        highway = _object_column(df, "highway")
        if highway is None:
            highway = np.full(len(df), None, dtype=object)
        name = _object_column(df, "name")
        if name is None:
            name = np.full(len(df), None, dtype=object)
        maxspeed = _nullable_float(df, "maxspeed_kmh")
        if maxspeed is None:
            maxspeed = np.full(len(df), np.nan)
        speed_limit = _nullable_float(df, "speed_limit_kmh")
        length = _nullable_float(df, "length_m")
        way = _nullable_int(df, "osm_way_id", source)
        way = np.full(len(df), -1, dtype=np.int64) if way is None else np.where(way[1], way[0], -1)
        rev_given = _nullable_int(df, "reverse_edge_id", source)

        # ---- reverse twins among the given rows
        rev = np.full(len(df), -1, dtype=np.int64)
        if rev_given is not None:
            vals, ok = rev_given
            pos = np.clip(np.searchsorted(uniq, vals[ok]), 0, uniq.size - 1)
            hit = uniq[pos] == vals[ok]
            idx = np.flatnonzero(ok)
            if not hit.all():
                row = int(idx[~hit][0])
                raise EdgesFileError(
                    f"{source}: row {row}: reverse_edge_id {int(vals[row])} is not an edge_id"
                )
            rev[idx] = first[pos]
            _check_twins(rev, u_id, v_id, coords, offsets, source)
        else:
            rev = _find_twins(u_id, v_id, coords, offsets)

        # ---- two-way rule: add the missing reverse edges
        if add_reverse:
            need = np.flatnonzero(~oneway & (rev < 0))
        else:
            need = np.empty(0, dtype=np.int64)
        if need.size:
            n0 = len(df)
            new_ids = int(edge_id.max()) + 1 + np.arange(need.size, dtype=np.int64)
            # reversed geometry of the rows in `need`
            cnt = counts[need]
            starts = offsets[need]
            local = np.arange(cnt.sum(), dtype=np.int64) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            src = np.repeat(starts + cnt - 1, cnt) - local
            coords = np.concatenate([coords, coords[src]])
            counts = np.concatenate([counts, cnt])
            offsets = np.zeros(counts.size + 1, dtype=np.int64)
            np.cumsum(counts, out=offsets[1:])
            u_id, v_id = np.concatenate([u_id, v_id[need]]), np.concatenate([v_id, u_id[need]])
            edge_id = np.concatenate([edge_id, new_ids])
            oneway = np.concatenate([oneway, oneway[need]])
            highway = np.concatenate([highway, highway[need]])
            name = np.concatenate([name, name[need]])
            maxspeed = np.concatenate([maxspeed, maxspeed[need]])
            if speed_limit is not None:
                speed_limit = np.concatenate([speed_limit, speed_limit[need]])
            if length is not None:
                length = np.concatenate([length, length[need]])
            way = np.concatenate([way, way[need]])
            rev = np.concatenate([rev, need])
            rev[need] = n0 + np.arange(need.size)

        # ---- nodes
        ndf = _as_pandas(nodes, "nodes table")
        if split_loops:
            used = None
            if ndf is not None and "node_id" in ndf.columns and len(ndf):
                used = _int_ids(ndf, "node_id", "nodes table")
            cut = _split_loops(
                u_id, v_id, coords, offsets, rev, used, edge_id,
                {
                    "oneway": oneway, "highway": highway, "name": name,
                    "maxspeed": maxspeed, "speed_limit": speed_limit, "way": way,
                    "length": length,
                },
            )  # fmt: skip
            if cut is not None:
                u_id, v_id, coords, offsets, rev, edge_id, cols, loop_counts = cut
                oneway, highway, name = cols["oneway"], cols["highway"], cols["name"]
                maxspeed, speed_limit, way = cols["maxspeed"], cols["speed_limit"], cols["way"]
                length = cols["length"]
                meta["counts"] = {**(meta.get("counts") or {}), **loop_counts}
        end_ids = np.concatenate([u_id, v_id])
        end_ll = np.concatenate([coords[offsets[:-1]], coords[offsets[1:] - 1]])
        tag_vals = {}
        if ndf is not None and len(ndf):
            if "node_id" not in ndf.columns:
                raise EdgesFileError("nodes table: missing required column 'node_id'")
            nid = _int_ids(ndf, "node_id", "nodes table")
            if "lon" in ndf.columns and "lat" in ndf.columns:
                nll = np.column_stack(
                    [ndf["lon"].to_numpy(dtype=np.float64), ndf["lat"].to_numpy(dtype=np.float64)]
                )
            elif "geometry" in ndf.columns:
                pts = _to_shapely(ndf["geometry"].to_numpy(dtype=object), "nodes table")
                nll = shapely.get_coordinates(pts)
                if nll.shape[0] != len(ndf):
                    raise EdgesFileError("nodes table: geometry must be one Point per row")
            else:
                raise EdgesFileError("nodes table: needs lon/lat columns or a point geometry")
            for t in _NODE_TAGS:
                tag_vals[t] = _bool_column(ndf, t, False, "nodes table")
            all_ids = np.concatenate([nid, end_ids])
            all_ll = np.concatenate([nll, end_ll])
        else:
            nid = np.empty(0, dtype=np.int64)
            all_ids, all_ll = end_ids, end_ll
        node_id, first_pos = np.unique(all_ids, return_index=True)
        node_lonlat = all_ll[first_pos]
        tags = {}
        for t in _NODE_TAGS:
            tags[t] = np.zeros(node_id.size, dtype=bool)
            if t in tag_vals and nid.size:
                tags[t][np.searchsorted(node_id, nid)] = tag_vals[t]
        if node_id.size > _INT32_MAX or edge_id.size > _INT32_MAX:
            raise InputError(f"{source}: graph too large for int32 indices")
        edge_u = np.searchsorted(node_id, u_id).astype(np.int32)
        edge_v = np.searchsorted(node_id, v_id).astype(np.int32)

        # ---- projection, geometry cleanup
        crs = (meta.get("projection") or {}).get("proj")
        if not crs:
            lo = node_lonlat.min(axis=0)
            hi = node_lonlat.max(axis=0)
            crs = local_crs((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2)
        coords, offsets = _drop_repeats(coords, offsets)
        if length is None or np.isnan(length).any():
            glen = _geodesic_lengths(coords, offsets)
            length = glen if length is None else np.where(np.isnan(length), glen, length)
        if speed_limit is None or np.isnan(speed_limit).any():
            defaults = config.speed_defaults()
            dflt = np.array(
                [
                    defaults.get(h, config.fallback_speed_kmh) if h else config.fallback_speed_kmh
                    for h in highway
                ],
                dtype=np.float64,
            )
            fill = np.where(np.isinf(maxspeed), config.no_limit_kmh, maxspeed)
            fill = np.where(np.isnan(fill), dflt, fill)
            speed_limit = (
                fill if speed_limit is None else np.where(np.isnan(speed_limit), fill, speed_limit)
            )

        g = cls._assemble(
            node_id=node_id,
            node_lonlat=node_lonlat,
            tags=tags,
            edge_id=edge_id,
            edge_u=edge_u,
            edge_v=edge_v,
            length=length,
            highway=highway,
            oneway=oneway,
            maxspeed=maxspeed,
            speed_limit=speed_limit,
            way=way,
            name=name,
            rev=rev,
            coords=coords,
            offsets=offsets,
            crs=crs,
            meta=meta,
        )
        return g

    @classmethod
    def _assemble(
        cls,
        *,
        node_id,
        node_lonlat,
        tags,
        edge_id,
        edge_u,
        edge_v,
        length,
        highway,
        oneway,
        maxspeed,
        speed_limit,
        way,
        name,
        rev,
        coords,
        offsets,
        crs,
        meta,
    ) -> RoadGraph:
        fwd = _wgs84_transformers(crs)[0]
        nx, ny = fwd.transform(node_lonlat[:, 0], node_lonlat[:, 1])
        gx, gy = fwd.transform(coords[:, 0], coords[:, 1])
        geom_xy = np.column_stack([gx, gy])
        seglen = np.hypot(np.diff(gx), np.diff(gy))
        seglen[offsets[1:-1] - 1] = 0.0  # no segment between the end of e and start of e+1
        cs = np.zeros(coords.shape[0], dtype=np.float64)
        np.cumsum(seglen, out=cs[1:])
        geom_cum = cs - np.repeat(cs[offsets[:-1]], np.diff(offsets))
        len_xy = geom_cum[offsets[1:] - 1].copy()

        n = node_id.size
        e = edge_id.size
        out_order = np.argsort(edge_u, kind="stable").astype(np.int32)
        in_order = np.argsort(edge_v, kind="stable").astype(np.int32)
        out_offsets = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(np.bincount(edge_u, minlength=n), out=out_offsets[1:])
        in_offsets = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(np.bincount(edge_v, minlength=n), out=in_offsets[1:])

        # distinct undirected roads per node: a road is an edge or a twin pair
        # one road per twin pair (its lower index); a loop road counts once at its node
        canon = (rev < 0) | (np.arange(e) < rev)
        cu = edge_u[canon]
        cv = edge_v[canon]
        road_count = (np.bincount(cu, minlength=n) + np.bincount(cv[cv != cu], minlength=n)).astype(
            np.int16
        )

        meta = dict(meta)
        meta.setdefault("version", FORMAT_VERSION)
        meta["projection"] = {"proj": crs, "kind": "transverse Mercator centred on the data"}
        meta["counts"] = {
            **(meta.get("counts") or {}),
            "nodes": int(n),
            "edges": int(e),
            "traffic_signals": int(tags["traffic_signals"].sum()),
            "crossing": int(tags["crossing"].sum()),
            "give_way": int(tags["give_way"].sum()),
            "stop": int(tags["stop"].sum()),
            "intersections": int((road_count >= 3).sum()),
            "road_km": round(float(_road_km(length, rev)), 3),
        }
        return cls(
            node_id=node_id.astype(np.int64),
            node_lonlat=np.ascontiguousarray(node_lonlat, dtype=np.float64),
            node_xy=np.column_stack([nx, ny]),
            node_traffic_signals=tags["traffic_signals"],
            node_crossing=tags["crossing"],
            node_give_way=tags["give_way"],
            node_stop=tags["stop"],
            node_road_count=road_count,
            edge_id=edge_id.astype(np.int64),
            edge_u=edge_u.astype(np.int32),
            edge_v=edge_v.astype(np.int32),
            edge_length=np.asarray(length, dtype=np.float64),
            edge_len_xy=len_xy,
            edge_highway=np.asarray(highway, dtype=object),
            edge_oneway=np.asarray(oneway, dtype=bool),
            edge_maxspeed=np.asarray(maxspeed, dtype=np.float32),
            edge_speed_limit=np.asarray(speed_limit, dtype=np.float32),
            edge_osm_way_id=np.asarray(way, dtype=np.int64),
            edge_name=np.asarray(name, dtype=object),
            edge_reverse=rev.astype(np.int32),
            geom_offsets=offsets.astype(np.int64),
            geom_xy=geom_xy,
            geom_cum=geom_cum,
            geom_lonlat=np.ascontiguousarray(coords, dtype=np.float64),
            out_offsets=out_offsets,
            out_edges=out_order,
            in_offsets=in_offsets,
            in_edges=in_order,
            crs=crs,
            meta=meta,
        )

    # ------------------------------------------------------------------ persistence
    @classmethod
    def load(cls, path: str | os.PathLike) -> RoadGraph:
        """Load a graph folder (``edges.parquet``, ``nodes.parquet``, ``meta.json``).

        Parameters
        ----------
        path
            The folder written by :meth:`save` or ``mapfeat graph``: a local path, or a
            URI that pyarrow's filesystems open (``file:///…``, ``s3://…``).

        Returns
        -------
        RoadGraph
            The graph, in the projection recorded in ``meta.json``.

        Raises
        ------
        InputError
            The folder or one of its files is missing or unreadable.
        """
        from mapfeat.graph.folder import check_graph_folder, is_uri, read_graph_file
        from mapfeat.graph.geoparquet import read_geoparquet

        check_graph_folder(path)
        remote = is_uri(path)
        root = str(path).rstrip("/") if remote else Path(path)
        try:
            meta = json.loads(read_graph_file(path, "meta.json"))
        except ValueError as exc:
            raise InputError(f"{root}/meta.json: unreadable ({exc})") from None
        if int(meta.get("version", 0)) > FORMAT_VERSION:
            raise InputError(
                f"{root}: graph format version {meta.get('version')} is newer than this "
                f"mapfeat reads ({FORMAT_VERSION})"
            )

        def table(name: str):
            if remote:  # a URI: read the bytes once, parse from memory
                return read_geoparquet(f"{root}/{name}", read_graph_file(path, name))
            return read_geoparquet(root / name)

        nodes = table("nodes.parquet").drop_columns(["geometry"])  # has lon/lat
        return cls.from_tables(
            table("edges.parquet"),
            nodes,
            meta=meta,
            add_reverse=False,
            split_loops=False,
            source=f"{root}/edges.parquet",
        )

    def edges_table(self):
        """The edges as a pyarrow Table (``data/schemas/edges.json``), geometry as WKB."""
        import pyarrow as pa
        import shapely

        e = self.n_edges
        counts = np.diff(self.geom_offsets)
        lines = shapely.linestrings(self.geom_lonlat, indices=np.repeat(np.arange(e), counts))
        wkb = shapely.to_wkb(lines, byte_order=1, flavor="iso")
        rev = self.edge_reverse
        rev_id = pa.array(
            np.where(rev >= 0, self.edge_id[np.maximum(rev, 0)], 0), mask=rev < 0, type=pa.int64()
        )
        ms = self.edge_maxspeed
        way = self.edge_osm_way_id
        return pa.table(
            {
                "edge_id": pa.array(self.edge_id, pa.int64()),
                "u": pa.array(self.node_id[self.edge_u], pa.int64()),
                "v": pa.array(self.node_id[self.edge_v], pa.int64()),
                "length_m": pa.array(self.edge_length, pa.float64()),
                "highway": pa.array(list(self.edge_highway), pa.string()),
                "oneway": pa.array(self.edge_oneway, pa.bool_()),
                "maxspeed_kmh": pa.array(ms, pa.float32(), mask=np.isnan(ms)),
                "speed_limit_kmh": pa.array(self.edge_speed_limit, pa.float32()),
                "osm_way_id": pa.array(way, pa.int64(), mask=way < 0),
                "name": pa.array(list(self.edge_name), pa.string()),
                "reverse_edge_id": rev_id,
                "geometry": pa.array(list(wkb), pa.binary()),
            }
        )

    def nodes_table(self):
        """The nodes as a pyarrow Table (``data/schemas/nodes.json``), geometry as WKB."""
        import pyarrow as pa
        import shapely

        pts = shapely.points(self.node_lonlat)
        wkb = shapely.to_wkb(pts, byte_order=1, flavor="iso")
        return pa.table(
            {
                "node_id": pa.array(self.node_id, pa.int64()),
                "lon": pa.array(self.node_lonlat[:, 0], pa.float64()),
                "lat": pa.array(self.node_lonlat[:, 1], pa.float64()),
                "traffic_signals": pa.array(self.node_traffic_signals, pa.bool_()),
                "crossing": pa.array(self.node_crossing, pa.bool_()),
                "give_way": pa.array(self.node_give_way, pa.bool_()),
                "stop": pa.array(self.node_stop, pa.bool_()),
                "road_count": pa.array(self.node_road_count, pa.int16()),
                "geometry": pa.array(list(wkb), pa.binary()),
            }
        )

    def save(self, path: str | os.PathLike) -> Path:
        """Write the graph folder atomically (a temp folder beside it, then a rename).

        Parameters
        ----------
        path
            Target folder. An existing graph folder there (one carrying the marker
            ``.mapfeat-output.json`` of an earlier save, and nothing else) or an empty
            folder is replaced; any other existing path is refused.

        Returns
        -------
        pathlib.Path
            The folder written.
        """
        from mapfeat._outdir import check_output_dir, replace_output_dir
        from mapfeat.graph.geoparquet import write_geoparquet

        root = Path(path)
        # only an empty folder or an earlier graph carrying our marker is ever replaced
        check_output_dir(root, "graph", what="graph folder")
        created = [a for a in [root.parent, *root.parent.parents] if not a.exists()]
        root.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.tmp-", dir=root.parent))
        try:
            write_geoparquet(
                self.edges_table(), tmp / "edges.parquet", geometry_types=["LineString"]
            )
            write_geoparquet(self.nodes_table(), tmp / "nodes.parquet", geometry_types=["Point"])
            (tmp / "meta.json").write_text(
                json.dumps(self.meta, indent=2, sort_keys=True, default=str)
            )
            replace_output_dir(tmp, root, "graph", what="graph folder")
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            for d in created:  # deepest first; only the (now empty) folders made here
                try:
                    d.rmdir()
                except OSError:
                    break
            raise
        return root

    # ------------------------------------------------------------------ projection
    def _transformers(self):
        tr = self._cache.get("tr")
        if tr is None:
            tr = _wgs84_transformers(self.crs)
            self._cache["tr"] = tr
        return tr

    def to_xy(self, lon: Any, lat: Any) -> tuple[np.ndarray, np.ndarray]:
        """WGS84 degrees -> local projection metres (vectorised).

        Parameters
        ----------
        lon, lat
            Arrays (or scalars) of longitude and latitude in degrees.

        Returns
        -------
        tuple of numpy.ndarray
            ``(x, y)`` in metres, float64, the shape of the input.
        """
        x, y = self._transformers()[0].transform(
            np.asarray(lon, np.float64), np.asarray(lat, np.float64)
        )
        return np.asarray(x, np.float64), np.asarray(y, np.float64)

    def to_lonlat(self, x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
        """Local projection metres -> WGS84 degrees (vectorised).

        Parameters
        ----------
        x, y
            Arrays (or scalars) in metres.

        Returns
        -------
        tuple of numpy.ndarray
            ``(lon, lat)`` in degrees, float64.
        """
        lon, lat = self._transformers()[1].transform(
            np.asarray(x, np.float64), np.asarray(y, np.float64)
        )
        return np.asarray(lon, np.float64), np.asarray(lat, np.float64)

    # ------------------------------------------------------------------ lookups
    def edge_index(self, edge_ids: Any) -> np.ndarray:
        """Edge indices of persistent edge ids (−1 for unknown ids).

        Parameters
        ----------
        edge_ids
            Array-like of ids (any shape).

        Returns
        -------
        numpy.ndarray
            int64 indices, the shape of ``edge_ids``.
        """
        return self._id_index("edge", self.edge_id, edge_ids)

    def node_index(self, node_ids: Any) -> np.ndarray:
        """Node indices of persistent node ids (−1 for unknown ids).

        Parameters
        ----------
        node_ids
            Array-like of ids (any shape).

        Returns
        -------
        numpy.ndarray
            int64 indices, the shape of ``node_ids``.
        """
        return self._id_index("node", self.node_id, node_ids)

    def _id_index(self, key: str, ids: np.ndarray, query: Any) -> np.ndarray:
        cached = self._cache.get(key + "_sorted")
        if cached is None:
            order = np.argsort(ids, kind="stable")
            cached = (ids[order], order)
            self._cache[key + "_sorted"] = cached
        sids, order = cached
        q = np.asarray(query)
        if q.dtype.kind not in "iu":
            q = q.astype(np.int64)
        if sids.size == 0:
            return np.full(q.shape, -1, dtype=np.int64)
        pos = np.clip(np.searchsorted(sids, q), 0, sids.size - 1)
        return np.where(sids[pos] == q, order[pos], -1).astype(np.int64)

    def out_of(self, node: int) -> np.ndarray:
        """Indices of the edges leaving node index ``node``."""
        return self.out_edges[self.out_offsets[node] : self.out_offsets[node + 1]]

    def into(self, node: int) -> np.ndarray:
        """Indices of the edges entering node index ``node``."""
        return self.in_edges[self.in_offsets[node] : self.in_offsets[node + 1]]

    def edge_xy(self, edge: int) -> np.ndarray:
        """Projected vertices (m) of edge index ``edge``, from ``u`` to ``v``."""
        return self.geom_xy[self.geom_offsets[edge] : self.geom_offsets[edge + 1]]

    # ------------------------------------------------------------------ spatial query
    def _grid(self, cell: float) -> dict[str, Any]:
        """Uniform grid over the segments of one direction of every road (cached).

        Only one edge of every twin pair is indexed (the lower index); the twin's rows
        are added after the exact distance step, with the offset mirrored. A segment is
        entered in the cells its pieces of length <= ``cell`` overlap (not its whole
        bounding box), so long diagonal segments cost O(length / cell) entries.
        """
        key = f"grid{cell}"
        grid = self._cache.get(key)
        if grid is not None:
            return grid
        e_all = np.arange(self.n_edges, dtype=np.int64)
        canon = (self.edge_reverse < 0) | (e_all < self.edge_reverse)
        counts = np.diff(self.geom_offsets) - 1
        seg = _segments_of(self.geom_offsets)
        seg_edge = np.repeat(e_all, counts)
        keep = canon[seg_edge]
        seg, seg_edge = seg[keep], seg_edge[keep]
        gxy = self.geom_xy
        x0 = float(gxy[:, 0].min()) - cell
        y0 = float(gxy[:, 1].min()) - cell
        nx_total = int(np.floor((gxy[:, 0].max() - x0) / cell)) + 2
        ny_total = int(np.floor((gxy[:, 1].max() - y0) / cell)) + 2
        a = gxy[seg]
        d = gxy[seg + 1] - a
        pieces = np.maximum(1, np.ceil(np.hypot(d[:, 0], d[:, 1]) / cell)).astype(np.int64)
        sid = np.repeat(np.arange(seg.size), pieces)
        i = np.arange(sid.size, dtype=np.int64) - np.repeat(np.cumsum(pieces) - pieces, pieces)
        t0 = (i / pieces[sid])[:, None]
        t1 = ((i + 1) / pieces[sid])[:, None]
        p0 = a[sid] + t0 * d[sid]
        p1 = a[sid] + t1 * d[sid]
        lo = np.floor((np.minimum(p0, p1) - (x0, y0)) / cell).astype(np.int64)
        hi = np.floor((np.maximum(p0, p1) - (x0, y0)) / cell).astype(np.int64)
        del p0, p1, t0, t1, i
        nx = hi[:, 0] - lo[:, 0] + 1
        ny = hi[:, 1] - lo[:, 1] + 1
        cnt = nx * ny
        rep = np.repeat(np.arange(sid.size), cnt)
        t = np.arange(cnt.sum(), dtype=np.int64) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        nyr = ny[rep]
        cells = (lo[rep, 0] + t // nyr) * ny_total + (lo[rep, 1] + t % nyr)
        del t, nyr, lo, hi
        # unique (cell, segment) entries, sorted by cell
        entry = np.unique(cells * np.int64(seg.size) + sid[rep])
        del cells, rep
        cells = entry // seg.size
        which = entry % seg.size
        ukeys, starts = np.unique(cells, return_index=True)
        vdtype = np.int32 if gxy.shape[0] < _INT32_MAX else np.int64
        grid = {
            "cell": cell,
            "x0": x0,
            "y0": y0,
            "nx": nx_total,
            "ny": ny_total,
            "keys": ukeys,
            "starts": np.append(starts, cells.size).astype(np.int64),
            "seg": seg[which].astype(vdtype),  # first vertex of the segment
            "edge": seg_edge[which].astype(np.int32),
        }
        self._cache[key] = grid
        return grid

    def nearest_edges(self, x: Any, y: Any, radius: Any, k: int | None = None) -> Candidates:
        """Every edge within ``radius`` metres of each point, nearest first.

        Parameters
        ----------
        x, y
            Point coordinates in the local projection (m), 1-D arrays of length N.
        radius
            Search radius (m), a scalar or one per point.
        k
            At most this many edges per point (the nearest ones); ``None``: all.

        Returns
        -------
        Candidates
            One row per (point, edge) pair with the nearest point of the edge: sorted by
            point, then distance (ties by edge index). Points with no edge in range
            (or with a non-finite coordinate or radius) have no row.

        Notes
        -----
        Segments are bucketed in a uniform grid whose cell is the power of two at or
        above half the largest radius (built once per cell size and cached); each point
        visits the cells its search square overlaps and projects onto their segments
        exactly. The query runs in a compiled loop (:mod:`mapfeat.graph._nearest`, with
        numba: once loaded, or from 2000 points) or in numpy in chunks of points; the
        two give the same rows to the bit, ties included.
        """
        x = np.atleast_1d(np.asarray(x, dtype=np.float64)).ravel()
        y = np.atleast_1d(np.asarray(y, dtype=np.float64)).ravel()
        if x.shape != y.shape:
            raise InputError(f"nearest_edges: x and y differ in length ({x.size} vs {y.size})")
        r = np.broadcast_to(np.asarray(radius, dtype=np.float64), x.shape).astype(np.float64)
        n = x.size
        empty = Candidates(
            np.empty(0, np.int64),
            np.empty(0, np.int32),
            np.empty(0, np.float64),
            np.empty(0, np.float64),
            np.empty(0, np.float64),
            np.empty(0, np.float64),
        )
        if n == 0 or self.n_edges == 0:
            return empty
        ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(r) & (r >= 0)
        rmax = float(r[ok].max()) if ok.any() else 0.0
        cell = float(2 ** max(4, math.ceil(math.log2(max(rmax / 2, 1.0)))))
        grid = self._grid(cell)
        fast = _nearest.use(n)
        if fast is not None:
            c = self._query_compiled(fast, grid, x, y, r, ok, k)
            return c if c.point.size else empty
        per_point = (2 * rmax / cell + 2) ** 2 * max(
            1.0, grid["edge"].size / max(1, grid["keys"].size)
        )
        chunk = max(256, int(3_000_000 // max(1.0, per_point)))
        parts = []
        for s in range(0, n, chunk):
            sl = slice(s, min(n, s + chunk))
            c = self._query_chunk(grid, x[sl], y[sl], r[sl], ok[sl], k)
            if c is not None:
                parts.append(c._replace(point=c.point + s))
        if not parts:
            return empty
        return Candidates(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in Candidates._fields)
        )

    def _cell_ranges(self, grid, x, y, r, ok):
        """The grid cells (inclusive index ranges) each point's search square overlaps."""
        cell, x0, y0 = grid["cell"], grid["x0"], grid["y0"]
        nx_total, ny_total = grid["nx"], grid["ny"]
        x = np.where(ok, x, 0.0)
        y = np.where(ok, y, 0.0)
        r = np.where(ok, r, 0.0)
        ix0 = np.clip(np.floor((x - r - x0) / cell), -1, nx_total).astype(np.int64)
        ix1 = np.clip(np.floor((x + r - x0) / cell), -1, nx_total).astype(np.int64)
        iy0 = np.clip(np.floor((y - r - y0) / cell), -1, ny_total).astype(np.int64)
        iy1 = np.clip(np.floor((y + r - y0) / cell), -1, ny_total).astype(np.int64)
        return x, y, r, ix0, ix1, iy0, iy1

    def _query_compiled(self, fast, grid, x, y, r, ok, k) -> Candidates:
        """All points at once in the compiled loop (:mod:`mapfeat.graph._nearest`)."""
        x, y, r, ix0, ix1, iy0, iy1 = self._cell_ranges(grid, x, y, r, ok)
        if "seg64" not in grid:  # the compiled loop's index types, once per grid
            grid["seg64"] = grid["seg"].astype(np.int64)
            grid["keys64"] = np.ascontiguousarray(grid["keys"], dtype=np.int64)
            grid["dense"] = _dense_starts(grid)
        f8 = functools.partial(np.ascontiguousarray, dtype=np.float64)
        i4 = functools.partial(np.ascontiguousarray, dtype=np.int32)
        out = fast(
            f8(x), f8(y), f8(r), np.ascontiguousarray(ok, dtype=np.bool_),
            ix0, ix1, iy0, iy1, int(grid["ny"]), grid["keys64"], grid["starts"], grid["dense"],
            grid["seg64"], i4(grid["edge"]), f8(self.geom_xy), f8(self.geom_cum),
            i4(self.edge_reverse), f8(self.edge_len_xy),
            -1 if k is None else int(k), int(self.n_edges),
        )  # fmt: skip
        return Candidates(*out)

    def _query_chunk(self, grid, x, y, r, ok, k) -> Candidates | None:
        cell, x0, y0 = grid["cell"], grid["x0"], grid["y0"]
        nx_total, ny_total, ukeys, starts = grid["nx"], grid["ny"], grid["keys"], grid["starts"]
        x = np.where(ok, x, 0.0)
        y = np.where(ok, y, 0.0)
        r = np.where(ok, r, 0.0)
        ix0 = np.clip(np.floor((x - r - x0) / cell), -1, nx_total).astype(np.int64)
        ix1 = np.clip(np.floor((x + r - x0) / cell), -1, nx_total).astype(np.int64)
        iy0 = np.clip(np.floor((y - r - y0) / cell), -1, ny_total).astype(np.int64)
        iy1 = np.clip(np.floor((y + r - y0) / cell), -1, ny_total).astype(np.int64)
        nx = np.where(ok, ix1 - ix0 + 1, 0)
        ny = np.where(ok, iy1 - iy0 + 1, 0)
        cnt = nx * ny
        total = int(cnt.sum())
        if total == 0:
            return None
        pt = np.repeat(np.arange(x.size), cnt)
        t = np.arange(total, dtype=np.int64) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        nyp = ny[pt]
        keys = (ix0[pt] + t // nyp) * ny_total + (iy0[pt] + t % nyp)
        pos = np.minimum(np.searchsorted(ukeys, keys), ukeys.size - 1)
        found = ukeys[pos] == keys
        pt = pt[found]
        pos = pos[found]
        c0 = starts[pos]
        m = starts[pos + 1] - c0
        tot = int(m.sum())
        if tot == 0:
            return None
        pp = np.repeat(pt, m)
        j = np.repeat(c0 - (np.cumsum(m) - m), m) + np.arange(tot, dtype=np.int64)
        sg = grid["seg"][j]
        gxy = self.geom_xy
        ax, ay = gxy[sg, 0], gxy[sg, 1]
        dx, dy = gxy[sg + 1, 0] - ax, gxy[sg + 1, 1] - ay
        qx = x[pp] - ax
        qy = y[pp] - ay
        l2 = dx * dx + dy * dy
        with np.errstate(invalid="ignore", divide="ignore"):
            tt = (qx * dx + qy * dy) / l2
        tt[~(l2 > 0)] = 0.0
        np.clip(tt, 0.0, 1.0, out=tt)
        ex = qx - tt * dx
        ey = qy - tt * dy
        d = np.hypot(ex, ey)
        keep = np.flatnonzero(d <= r[pp])
        if keep.size == 0:
            return None
        pp, j, sg, tt, d = pp[keep], j[keep], sg[keep], tt[keep], d[keep]
        px = ax[keep] + tt * dx[keep]
        py = ay[keep] + tt * dy[keep]
        edge = grid["edge"][j]
        cum = self.geom_cum
        c0 = cum[sg]
        off = c0 + tt * (cum[sg + 1] - c0)
        # one row per (point, edge): its nearest segment
        o = np.lexsort((d, edge, pp))
        pp, edge, d = pp[o], edge[o], d[o]
        first = np.ones(pp.size, dtype=bool)
        first[1:] = (pp[1:] != pp[:-1]) | (edge[1:] != edge[:-1])
        o = o[first]
        pp, edge, d = pp[first], edge[first], d[first]
        px, py, off = px[o], py[o], off[o]
        # add the twin direction of every two-way road hit
        rev = self.edge_reverse[edge]
        tw = np.flatnonzero(rev >= 0)
        if tw.size:
            te = rev[tw]
            pp = np.concatenate([pp, pp[tw]])
            edge = np.concatenate([edge, te.astype(np.int32)])
            d = np.concatenate([d, d[tw]])
            px = np.concatenate([px, px[tw]])
            py = np.concatenate([py, py[tw]])
            off = np.concatenate([off, np.maximum(self.edge_len_xy[te] - off[tw], 0.0)])
        o = np.lexsort((edge, d, pp))
        if k is not None:
            ps = pp[o]
            gstart = np.ones(ps.size, dtype=bool)
            gstart[1:] = ps[1:] != ps[:-1]
            idx = np.arange(ps.size)
            rank = idx - np.maximum.accumulate(np.where(gstart, idx, 0))
            o = o[rank < int(k)]
        return Candidates(
            pp[o].astype(np.int64), edge[o].astype(np.int32), d[o], off[o], px[o], py[o]
        )

    # ------------------------------------------------------------------ along-edge positions
    def interpolate(self, edge: Any, offset: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position and heading at ``offset`` metres along ``edge`` (vectorised).

        Parameters
        ----------
        edge
            Edge indices (int array-like).
        offset
            Distances along ``edge_len_xy`` from ``u`` (m); clipped to ``[0, edge_len_xy]``.
            Broadcast against ``edge``.

        Returns
        -------
        tuple of numpy.ndarray
            ``(x, y, heading)``: the point in the local projection (m) and the heading of
            the edge there, radians counter-clockwise from east (the segment's direction;
            at a vertex, the segment after it, at ``v`` the last segment).
        """
        e, off = np.broadcast_arrays(
            np.asarray(edge, dtype=np.int64), np.asarray(offset, dtype=np.float64)
        )
        shape = e.shape
        e = e.ravel()
        off = np.clip(off.ravel(), 0.0, self.edge_len_xy[e])
        gcum = self._cache.get("gcum")
        if gcum is None:
            base = np.zeros(self.n_edges + 1, dtype=np.float64)
            np.cumsum(self.edge_len_xy + 1.0, out=base[1:])  # 1 m gap keeps edges apart
            gcum = self.geom_cum + np.repeat(base[:-1], np.diff(self.geom_offsets))
            self._cache["gcum"] = gcum
            self._cache["gbase"] = base
        base = self._cache["gbase"]
        lo = self.geom_offsets[e]
        hi = self.geom_offsets[e + 1] - 2
        j = np.searchsorted(gcum, base[e] + off, side="right") - 1
        j = np.clip(j, lo, hi)
        a = self.geom_xy[j]
        b = self.geom_xy[j + 1]
        seg = self.geom_cum[j + 1] - self.geom_cum[j]
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.where(seg > 0, (off - self.geom_cum[j]) / seg, 0.0)
        t = np.clip(t, 0.0, 1.0)
        xy = a + (b - a) * t[:, None]
        heading = np.arctan2(b[:, 1] - a[:, 1], b[:, 0] - a[:, 0])
        return xy[:, 0].reshape(shape), xy[:, 1].reshape(shape), heading.reshape(shape)

    # ------------------------------------------------------------------ export
    def to_networkx(self):
        """The graph as a ``networkx.MultiDiGraph`` keyed by ``node_id``, edges by ``edge_id``.

        Returns
        -------
        networkx.MultiDiGraph
            Node attributes ``lon``, ``lat``, ``x``, ``y``, the four tags and
            ``road_count``; edge attributes ``length_m``, ``len_xy``, ``highway``,
            ``oneway``, ``maxspeed_kmh``, ``speed_limit_kmh``, ``osm_way_id``, ``name``.
        """
        import networkx as nx

        g = nx.MultiDiGraph(crs=self.crs)
        for i in range(self.n_nodes):
            g.add_node(
                int(self.node_id[i]),
                lon=float(self.node_lonlat[i, 0]),
                lat=float(self.node_lonlat[i, 1]),
                x=float(self.node_xy[i, 0]),
                y=float(self.node_xy[i, 1]),
                traffic_signals=bool(self.node_traffic_signals[i]),
                crossing=bool(self.node_crossing[i]),
                give_way=bool(self.node_give_way[i]),
                stop=bool(self.node_stop[i]),
                road_count=int(self.node_road_count[i]),
            )
        uid = self.node_id[self.edge_u]
        vid = self.node_id[self.edge_v]
        for e in range(self.n_edges):
            ms = float(self.edge_maxspeed[e])
            g.add_edge(
                int(uid[e]),
                int(vid[e]),
                key=int(self.edge_id[e]),
                length_m=float(self.edge_length[e]),
                len_xy=float(self.edge_len_xy[e]),
                highway=self.edge_highway[e],
                oneway=bool(self.edge_oneway[e]),
                maxspeed_kmh=None if math.isnan(ms) else ms,
                speed_limit_kmh=float(self.edge_speed_limit[e]),
                osm_way_id=None if self.edge_osm_way_id[e] < 0 else int(self.edge_osm_way_id[e]),
                name=self.edge_name[e],
            )
        return g

    def nbytes(self, include_coordinates: bool = False) -> int:
        """Bytes held by the graph's arrays (object arrays: pointers plus their strings).

        Parameters
        ----------
        include_coordinates
            Also count ``node_lonlat``, ``node_xy``, ``geom_xy`` and ``geom_lonlat``.

        Returns
        -------
        int
            The total.
        """
        import sys

        coords = {"node_lonlat", "node_xy", "geom_xy", "geom_lonlat"}
        total = 0
        for name, val in vars(self).items():
            if not isinstance(val, np.ndarray) or (name in coords and not include_coordinates):
                continue
            total += val.nbytes
            if val.dtype == object:
                seen = {id(s): s for s in val if s is not None}
                total += sum(sys.getsizeof(s) for s in seen.values())
        return total


# ---------------------------------------------------------------------- helpers
def _drop_repeats(coords: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Remove consecutive repeated vertices inside every edge (at least 2 kept)."""
    n = coords.shape[0]
    keep = np.ones(n, dtype=bool)
    if n > 1:
        same = np.all(coords[1:] == coords[:-1], axis=1)
        keep[1:] = ~same
    keep[offsets[:-1]] = True
    if keep.all():
        return coords, offsets
    e = offsets.size - 1
    vedge = np.repeat(np.arange(e), np.diff(offsets))
    kept = np.bincount(vedge[keep], minlength=e)
    lone = np.flatnonzero(kept < 2)
    keep[offsets[1:][lone] - 1] = True  # a zero-length edge keeps both ends
    kept = np.bincount(vedge[keep], minlength=e)
    new_off = np.zeros(e + 1, dtype=np.int64)
    np.cumsum(kept, out=new_off[1:])
    return coords[keep], new_off


def _geodesic_lengths(coords: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """WGS84 geodesic length (m) of every edge polyline."""
    seg = _segments_of(offsets)
    if seg.size == 0:
        return np.zeros(offsets.size - 1)
    _, _, d = _geod().inv(coords[seg, 0], coords[seg, 1], coords[seg + 1, 0], coords[seg + 1, 1])
    d = np.asarray(d, dtype=np.float64)
    counts = np.diff(offsets) - 1
    out = np.zeros(offsets.size - 1)
    nz = counts > 0
    starts = np.cumsum(counts) - counts
    out[nz] = np.add.reduceat(d, starts[nz])
    return out


def _split_loops(u_id, v_id, coords, offsets, rev, used_ids, edge_id, cols):
    """Cut loops and parallel roads of an import; None where there is none.

    Returns the new ends, geometry, twins, edge ids (piece 0 keeps the id, later pieces
    get ``max(edge_id) + 1, ...`` in order), the per-edge columns gathered from their
    source rows (``length`` NaN for pieces, to be computed) and the counts for meta.
    """
    from mapfeat.graph.topology import split_loops

    s = split_loops(u_id, v_id, coords, offsets, rev, used_ids=used_ids)
    if s.src.size == u_id.size:
        return None
    later = s.piece > 0
    new_ids = edge_id[s.src].copy()
    new_ids[later] = int(edge_id.max()) + 1 + np.arange(int(later.sum()), dtype=np.int64)
    out = {k: (None if c is None else c[s.src]) for k, c in cols.items()}
    is_cut = s.n_pieces > 1
    if out["length"] is not None:
        out["length"] = np.where(is_cut, np.nan, out["length"])
    counts = {
        "loops_split": s.loops,
        "parallel_roads_split": s.parallel,
        "vertices_added": s.vertices_added,
        "edges_added_by_splits": int(later.sum()),
    }
    return s.u, s.v, s.coords, s.offsets, s.rev, new_ids, out, counts


def _road_km(length: np.ndarray, rev: np.ndarray) -> float:
    """km of road: a twin pair counts once."""
    idx = np.arange(length.size)
    single = (rev < 0) | (idx < rev)
    return float(np.asarray(length)[single].sum()) / 1000.0


def _find_twins(
    u: np.ndarray, v: np.ndarray, coords: np.ndarray, offsets: np.ndarray
) -> np.ndarray:
    """Pair each edge with its reverse twin (u/v swapped, vertices reversed), else −1.

    Edges are grouped by an order-independent signature (unordered end nodes, vertex
    count, exact sums of the rounded vertices); inside a group each edge is paired with
    the first unpaired edge whose vertices are its own reversed.
    """
    e = u.size
    rev = np.full(e, -1, dtype=np.int64)
    if e < 2:
        return rev
    counts = np.diff(offsets)
    q = np.round(coords * 1e7).astype(np.int64)
    vedge = np.repeat(np.arange(e), counts)
    sx = np.bincount(vedge, weights=q[:, 0] % 1_000_003, minlength=e).astype(np.int64)
    sy = np.bincount(vedge, weights=q[:, 1] % 1_000_003, minlength=e).astype(np.int64)
    a = np.minimum(u, v)
    b = np.maximum(u, v)
    order = np.lexsort((sy, sx, counts, b, a))
    keyrows = np.column_stack([a, b, counts, sx, sy])[order]
    same_next = np.all(keyrows[1:] == keyrows[:-1], axis=1)
    if not same_next.any():
        return rev
    # groups of size >= 2 (usually exactly 2): check them in Python (few per graph)
    starts = np.flatnonzero(np.r_[True, ~same_next])
    ends = np.r_[starts[1:], e]
    multi = np.flatnonzero(ends - starts >= 2)
    sizes = ends[multi] - starts[multi]
    # fast path for pairs: vectorised check of reversed geometry
    pairs = multi[sizes == 2]
    i1 = order[starts[pairs]]
    i2 = order[starts[pairs] + 1]
    okuv = (u[i1] == v[i2]) & (v[i1] == u[i2])
    i1, i2 = i1[okuv], i2[okuv]
    if i1.size:
        c = counts[i1]
        loc = np.arange(c.sum()) - np.repeat(np.cumsum(c) - c, c)
        p1 = np.repeat(offsets[i1], c) + loc
        p2 = np.repeat(offsets[i2] + c - 1, c) - loc
        eq = np.all(coords[p1] == coords[p2], axis=1)
        good = np.bincount(np.repeat(np.arange(i1.size), c), weights=~eq, minlength=i1.size) == 0
        rev[i1[good]] = i2[good]
        rev[i2[good]] = i1[good]
    for gi in multi[sizes > 2]:
        members = order[starts[gi] : ends[gi]]
        for m1 in members:
            if rev[m1] >= 0:
                continue
            g1 = coords[offsets[m1] : offsets[m1 + 1]]
            for m2 in members:
                if m2 == m1 or rev[m2] >= 0 or u[m1] != v[m2] or v[m1] != u[m2]:
                    continue
                if np.array_equal(g1, coords[offsets[m2] : offsets[m2 + 1]][::-1]):
                    rev[m1], rev[m2] = m2, m1
                    break
    return rev
