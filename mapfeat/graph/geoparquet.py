"""GeoParquet 1.1 writing and reading with pyarrow alone (no geopandas).

A GeoParquet file is a Parquet file whose geometry column holds WKB (``BYTE_ARRAY``) and
whose file metadata has a ``geo`` key: JSON with ``version``, ``primary_column`` and per
geometry column ``encoding`` (``"WKB"``), ``geometry_types``, ``crs`` (PROJJSON; absent
means OGC:CRS84), ``bbox`` and ``edges``. See https://geoparquet.org/releases/v1.1.0/.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from mapfeat.errors import InputError

__all__ = [
    "write_geoparquet",
    "read_geoparquet",
    "geo_metadata",
    "validate_geo_metadata",
    "GEOPARQUET_VERSION",
]

GEOPARQUET_VERSION = "1.1.0"

_GEOM_TYPES = {
    "Point",
    "LineString",
    "Polygon",
    "MultiPoint",
    "MultiLineString",
    "MultiPolygon",
    "GeometryCollection",
}


def _wgs84_projjson() -> dict:
    from pyproj import CRS

    return CRS.from_epsg(4326).to_json_dict()


def geo_metadata(
    table: Any, column: str = "geometry", geometry_types: list[str] | None = None
) -> dict:
    """The GeoParquet 1.1 ``geo`` metadata for ``table`` (WKB in EPSG:4326, lon/lat order).

    Parameters
    ----------
    table
        pyarrow Table with a binary WKB column ``column``.
    column
        Name of the geometry column (the primary one).
    geometry_types
        Geometry type names present (``[]`` when unknown).

    Returns
    -------
    dict
        The metadata, ready for ``json.dumps``.
    """
    import shapely

    wkb = table.column(column).to_numpy(zero_copy_only=False)
    bbox = None
    if len(wkb):
        b = shapely.total_bounds(shapely.from_wkb(wkb))
        if np.all(np.isfinite(b)):
            bbox = [float(v) for v in b]
    col: dict[str, Any] = {
        "encoding": "WKB",
        "geometry_types": list(geometry_types or []),
        "crs": _wgs84_projjson(),
        "edges": "planar",
    }
    if bbox is not None:
        col["bbox"] = bbox
    return {"version": GEOPARQUET_VERSION, "primary_column": column, "columns": {column: col}}


def validate_geo_metadata(geo: dict, schema: Any) -> None:
    """Check ``geo`` metadata against the GeoParquet 1.1 rules; raise ``InputError``.

    Parameters
    ----------
    geo
        The parsed ``geo`` metadata.
    schema
        The file's pyarrow schema.
    """
    import pyarrow as pa

    def bad(msg: str) -> None:
        raise InputError(f"GeoParquet metadata: {msg}")

    for key in ("version", "primary_column", "columns"):
        if key not in geo:
            bad(f"missing {key!r}")
    if not isinstance(geo["primary_column"], str) or not geo["primary_column"]:
        bad("primary_column must be a non-empty string")
    if not isinstance(geo["columns"], dict) or geo["primary_column"] not in geo["columns"]:
        bad("primary_column is not described in columns")
    for name, col in geo["columns"].items():
        if name not in schema.names:
            bad(f"column {name!r} not in the table")
        if col.get("encoding") != "WKB":
            bad(f"column {name!r}: encoding {col.get('encoding')!r}, expected 'WKB'")
        typ = schema.field(name).type
        if not (pa.types.is_binary(typ) or pa.types.is_large_binary(typ)):
            bad(f"column {name!r}: WKB must be stored as binary, found {typ}")
        gts = col.get("geometry_types")
        if not isinstance(gts, list):
            bad(f"column {name!r}: geometry_types must be a list")
        if len(set(gts)) != len(gts):
            bad(f"column {name!r}: geometry_types has duplicates")
        for gt in gts:
            base = gt[:-2] if gt.endswith(" Z") else gt
            if base not in _GEOM_TYPES:
                bad(f"column {name!r}: unknown geometry type {gt!r}")
        if "bbox" in col and (not isinstance(col["bbox"], list) or len(col["bbox"]) not in (4, 6)):
            bad(f"column {name!r}: bbox must have 4 or 6 numbers")
        if col.get("edges", "planar") not in ("planar", "spherical"):
            bad(f"column {name!r}: edges must be 'planar' or 'spherical'")


def write_geoparquet(
    table: Any, path: str | os.PathLike, geometry_types: list[str], column: str = "geometry"
) -> None:
    """Write ``table`` as GeoParquet 1.1 (zstd-compressed).

    Parameters
    ----------
    table
        pyarrow Table with a WKB ``column`` in WGS84 lon/lat.
    path
        Target file.
    geometry_types
        Geometry type names present in ``column``.
    column
        The geometry column.
    """
    import pyarrow.parquet as pq

    geo = geo_metadata(table, column, geometry_types)
    md = dict(table.schema.metadata or {})
    md[b"geo"] = json.dumps(geo).encode()
    pq.write_table(
        table.replace_schema_metadata(md), str(path), compression="zstd", row_group_size=256_000
    )


def read_geoparquet(path: str | os.PathLike, data: bytes | None = None):
    """Read a (Geo)Parquet file; the primary geometry column is returned as ``geometry``.

    Parameters
    ----------
    path
        The file (named in errors).
    data
        The file's bytes, already read (e.g. from a URI); then ``path`` is not opened.

    Returns
    -------
    pyarrow.Table
        The table (geometry still WKB). A plain Parquet file with a binary ``geometry``
        column is accepted too.

    Raises
    ------
    InputError
        The file is missing, not Parquet, or has invalid ``geo`` metadata.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    p = path if data is not None else Path(path)
    if data is None and not p.is_file():
        raise InputError(f"{p}: no such file")
    try:
        table = pq.read_table(pa.BufferReader(data) if data is not None else str(p))
    except (pa.ArrowException, OSError) as exc:
        raise InputError(
            f"{p}: not a readable Parquet file ({' '.join(str(exc).split())})"
        ) from None
    md = table.schema.metadata or {}
    if b"geo" in md:
        try:
            geo = json.loads(md[b"geo"])
        except ValueError:
            raise InputError(f"{p}: 'geo' metadata is not JSON") from None
        try:
            validate_geo_metadata(geo, table.schema)
        except InputError as exc:
            raise InputError(f"{p}: {exc}") from None
        prim = geo["primary_column"]
        if prim != "geometry":
            if "geometry" in table.column_names:
                table = table.drop_columns(["geometry"])
            table = table.rename_columns(
                ["geometry" if c == prim else c for c in table.column_names]
            )
    return table
