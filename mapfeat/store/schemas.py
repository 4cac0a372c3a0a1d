"""The Arrow schemas of the store's tables (``mapfeat/schemas/<table>.json``, bundled).

A schema file is JSON::

    {"table": "gps", "version": 1,
     "fields": [{"name": "ts", "type": "timestamp[us, tz=UTC]", "nullable": false,
                 "description": "..."}, ...]}

Types: ``int64``, ``int32``, ``int16``, ``float64``, ``float32``, ``bool``, ``string``,
``binary``, ``timestamp[us, tz=UTC]`` and ``list<T>`` of any of the scalar types. The
graph stage writes ``edges.json`` / ``nodes.json`` in the same format.

:func:`conform` turns a DataFrame into a :class:`pyarrow.Table` of exactly the schema
(column order, types, nullability) or raises :class:`~mapfeat.errors.SchemaError`.
"""

from __future__ import annotations

import functools
import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

import mapfeat
from mapfeat.errors import SchemaError

__all__ = [
    "SCHEMA_DIR",
    "TABLES",
    "schema_path",
    "load_schema",
    "schema_version",
    "parse_type",
    "duckdb_type",
    "conform",
]


def _schema_dir() -> Path:
    # Bundled in the package, so a wheel works; the repository's data/schemas/ is the
    # user-facing copy, kept identical by a test.
    return Path(mapfeat.__file__).resolve().parent / "schemas"


#: Folder of the schema files bundled with the package (``mapfeat/schemas/``).
SCHEMA_DIR: Path = _schema_dir()

#: The store's tables, in the order views are created.
TABLES: tuple[str, ...] = ("gps", "can", "frames", "matched", "route", "features", "errors")

_SCALARS: dict[str, pa.DataType] = {
    "int64": pa.int64(),
    "int32": pa.int32(),
    "int16": pa.int16(),
    "int8": pa.int8(),
    "float64": pa.float64(),
    "float32": pa.float32(),
    "bool": pa.bool_(),
    "string": pa.string(),
    "binary": pa.binary(),
    "timestamp[us, tz=UTC]": pa.timestamp("us", tz="UTC"),
}
_DUCK: dict[str, str] = {
    "int64": "BIGINT",
    "int32": "INTEGER",
    "int16": "SMALLINT",
    "int8": "TINYINT",
    "double": "DOUBLE",
    "float": "FLOAT",
    "bool": "BOOLEAN",
    "string": "VARCHAR",
    "binary": "BLOB",
}
_LIST = re.compile(r"^list<\s*(.+?)\s*>$")


def parse_type(text: str) -> pa.DataType:
    """Parse a schema-file type name into an Arrow type.

    Parameters
    ----------
    text
        A type name of the schema format, e.g. ``"float32"`` or ``"list<float32>"``.

    Returns
    -------
    pyarrow.DataType
        The Arrow type.
    """
    key = " ".join(text.strip().split())
    key = key.replace("timestamp[us,tz=UTC]", "timestamp[us, tz=UTC]")
    if key in _SCALARS:
        return _SCALARS[key]
    m = _LIST.match(key)
    if m:
        return pa.list_(parse_type(m.group(1)))
    raise SchemaError(f"unknown schema type {text!r}")


def duckdb_type(dtype: pa.DataType) -> str:
    """DuckDB SQL type name of an Arrow type used by the schemas."""
    if pa.types.is_timestamp(dtype):
        return "TIMESTAMP WITH TIME ZONE" if dtype.tz else "TIMESTAMP"
    if pa.types.is_list(dtype):
        return duckdb_type(dtype.value_type) + "[]"
    name = str(dtype)
    if name not in _DUCK:
        raise SchemaError(f"no DuckDB type for Arrow type {dtype}")
    return _DUCK[name]


def schema_path(table: str) -> Path:
    """Path of the schema file of ``table``."""
    if not re.fullmatch(r"[a-z][a-z0-9_]*", table or ""):
        raise SchemaError(f"invalid table name {table!r}")
    if table == "features_offline":  # a feature version of its own, same schema
        table = "features"
    return SCHEMA_DIR / f"{table}.json"


@functools.lru_cache(maxsize=64)
def load_schema(table: str) -> pa.Schema:
    """Load ``data/schemas/<table>.json`` as an Arrow schema.

    The schema carries the file's JSON under the metadata key ``mapfeat.schema`` and each
    field's description under ``description``, so that the written Parquet files embed them.

    Parameters
    ----------
    table
        Table name (``gps``, ``can``, ``frames``, ``matched``, ``route``, ``features``,
        ``errors``, or any other checked-in schema such as ``edges``).

    Returns
    -------
    pyarrow.Schema
        The schema, fields in file order.
    """
    path = schema_path(table)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SchemaError(f"{path}: no schema for table {table!r}") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise SchemaError(f"{path}: unreadable schema: {exc}") from None
    try:
        fields = []
        for i, spec in enumerate(doc["fields"]):
            try:
                fields.append(
                    pa.field(
                        spec["name"],
                        parse_type(spec["type"]),
                        nullable=bool(spec.get("nullable", True)),
                        metadata={"description": spec.get("description", "")},
                    )
                )
            except SchemaError as exc:
                raise SchemaError(f"{path}: field {i}: {exc}") from None
        version = int(doc["version"])
    except (KeyError, TypeError, ValueError) as exc:
        raise SchemaError(f"{path}: malformed schema file: {exc!r}") from None
    meta = {
        "mapfeat.table": doc.get("table", table),
        "mapfeat.schema_version": str(version),
        "mapfeat.schema": json.dumps(doc, ensure_ascii=False, separators=(",", ":")),
    }
    return pa.schema(fields, metadata=meta)


def schema_version(table: str) -> int:
    """Version number of the checked-in schema of ``table``."""
    return int(load_schema(table).metadata[b"mapfeat.schema_version"])


def _to_utc_us(values: pd.Series | np.ndarray, where: str) -> pa.Array:
    s = pd.Series(values) if not isinstance(values, pd.Series) else values
    if isinstance(s.dtype, pd.DatetimeTZDtype):
        s = s.dt.tz_convert("UTC")
    elif pd.api.types.is_datetime64_dtype(s.dtype):
        s = s.dt.tz_localize("UTC")  # naive datetimes in the store's API are UTC
    else:
        raise SchemaError(f"{where}: expected datetime64 timestamps, got {s.dtype}")
    if s.dt.unit == "ns":
        s = s.dt.round("us")  # round, not truncate: 0.30000000000000004 s is 300000 us
    return pa.array(s.astype("datetime64[us, UTC]"), type=pa.timestamp("us", tz="UTC"))


def conform(table: str, df: pd.DataFrame | pa.Table, *, where: str = "") -> pa.Table:
    """Check and cast ``df`` to the checked-in schema of ``table``.

    Missing nullable columns are added as NULL; a missing non-nullable column, an unknown
    column, a NULL in a non-nullable column or a value that cannot be cast safely raises.

    Parameters
    ----------
    table
        Table name.
    df
        The rows, as a pandas DataFrame or an Arrow table.
    where
        Prefix of error messages (e.g. ``"matched/drive_id=0042"``).

    Returns
    -------
    pyarrow.Table
        A table with exactly the schema's fields, in order (schema metadata attached).
    """
    schema = load_schema(table)
    where = where or table
    cols = list(df.column_names) if isinstance(df, pa.Table) else [str(c) for c in df.columns]
    unknown = [c for c in cols if schema.get_field_index(c) < 0]
    if unknown:
        raise SchemaError(
            f"{where}: columns not in schema {table} v{schema_version(table)}: {', '.join(unknown)}"
        )
    n = df.num_rows if isinstance(df, pa.Table) else len(df)
    arrays = []
    for field in schema:
        if field.name not in cols:
            if not field.nullable:
                raise SchemaError(f"{where}: missing required column {field.name!r}")
            arrays.append(pa.nulls(n, type=field.type))
            continue
        if isinstance(df, pa.Table):
            arr = df.column(field.name).combine_chunks()
            if pa.types.is_timestamp(field.type) and pa.types.is_timestamp(arr.type):
                if arr.type.tz is None:
                    arr = pc.assume_timezone(arr, "UTC")
                if arr.type.unit == "ns":
                    arr = pc.round_temporal(arr, 1, "microsecond")
        else:
            col = df[field.name]
            if pa.types.is_timestamp(field.type):
                arr = _to_utc_us(col, f"{where}: column {field.name!r}")
            else:
                try:
                    arr = pa.array(col, from_pandas=True)
                except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
                    raise SchemaError(f"{where}: column {field.name!r}: {exc}") from None
        if pa.types.is_timestamp(field.type) and not pa.types.is_timestamp(arr.type):
            raise SchemaError(
                f"{where}: column {field.name!r}: expected timestamps, got {arr.type}"
            )
        if not arr.type.equals(field.type):
            try:
                lossy_ok = pa.types.is_floating(field.type) or pa.types.is_timestamp(field.type)
                arr = arr.cast(field.type, safe=not lossy_ok)
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError) as exc:
                raise SchemaError(
                    f"{where}: column {field.name!r}: cannot cast {arr.type} to {field.type}: "
                    f"{str(exc).splitlines()[0]}"
                ) from None
        if not field.nullable and arr.null_count:
            bad = int(np.flatnonzero(arr.is_null().to_numpy(zero_copy_only=False))[0])
            raise SchemaError(f"{where}: row {bad}: NULL in non-nullable column {field.name!r}")
        arrays.append(arr)
    return pa.Table.from_arrays(arrays, schema=schema)
