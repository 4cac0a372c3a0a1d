"""``mapfeat query --store STORE "SQL"``: read-only SQL over the store's views."""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
import uuid
from pathlib import Path

from mapfeat.errors import QueryError

__all__ = ["HELP", "add_arguments", "run", "check_read_only", "run_query"]

HELP = "run read-only SQL over the store's views (gps, can, ..., samples, scenario_a|b|c)"

# PRAGMAs that only show things.
_SHOW_PRAGMAS = {
    "table_info",
    "show",
    "show_tables",
    "show_tables_expanded",
    "show_databases",
    "database_list",
    "version",
    "platform",
    "functions",
    "storage_info",
    "database_size",
}
# EXPLAIN [ANALYZE], each word possibly after comments (DuckDB keeps them in the text)
_COMMENTS = r"(?:\s|--[^\n]*(?:\n|$)|/\*.*?\*/)*"
_EXPLAIN = re.compile(
    rf"^{_COMMENTS}explain\b{_COMMENTS}(?:analy[sz]e\b{_COMMENTS})?", re.IGNORECASE | re.DOTALL
)
_PRAGMA = re.compile(r"^\s*pragma\s+([a-z_]+)", re.IGNORECASE)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--store", required=True, help="store folder or URI (file:///..., s3://bucket/prefix)"
    )
    parser.add_argument("sql", help="one SQL query (SELECT, WITH, DESCRIBE, SHOW, EXPLAIN)")
    parser.add_argument(
        "--format", choices=("table", "csv", "parquet"), default=None, help="output format"
    )
    parser.add_argument("--out", default=None, help="output file (with --format csv|parquet)")
    parser.add_argument(
        "--max-rows", type=int, default=40, help="rows shown in the printed table (default 40)"
    )


def check_read_only(sql: str) -> str:
    """Return the single statement of ``sql`` if it only reads, else raise QueryError."""
    import duckdb

    try:
        stmts = duckdb.extract_statements(sql)
    except duckdb.Error as exc:
        raise QueryError(_one_line(exc)) from None
    if len(stmts) != 1:
        raise QueryError(f"expected exactly one SQL statement, got {len(stmts)}")
    stmt = stmts[0]
    kind = stmt.type.name
    text = stmt.query
    if kind == "EXPLAIN":
        inner, n = _EXPLAIN.subn("", text, count=1)
        if n == 0 or inner == text:  # else the same text again: endless recursion
            raise QueryError("cannot tell which statement EXPLAIN explains; write EXPLAIN first")
        check_read_only(inner)
        return text
    if kind == "PRAGMA":
        m = _PRAGMA.match(text)
        if m and m.group(1).lower() in _SHOW_PRAGMAS:
            return text
        raise QueryError("only PRAGMAs that show things are allowed (e.g. PRAGMA table_info)")
    if kind != "SELECT":
        raise QueryError(
            f"read-only store: {kind} statements are not allowed; "
            "use SELECT, WITH, DESCRIBE, SHOW or EXPLAIN"
        )
    return text


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def run_query(store: str | os.PathLike[str], sql: str):
    """Run read-only ``sql`` on the store's views; return the result as an Arrow table."""
    import duckdb

    from mapfeat.store.views import open_store

    text = check_read_only(sql)
    with tempfile.TemporaryDirectory(prefix="mapfeat-query-") as spill:
        con = open_store(store, sandbox=True, temp_directory=spill)
        try:
            rel = con.sql(text)
            if rel is None:  # a statement without a result set
                import pyarrow as pa

                return pa.table({})
            fetch = getattr(rel, "to_arrow_table", None) or rel.arrow
            return fetch()
        except duckdb.Error as exc:
            raise QueryError(_one_line(exc)) from None
        finally:
            con.close()


def _write(tbl, fmt: str, out: Path, store: Path | None) -> None:
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    out_abs = out.resolve()
    if store is not None and (out_abs == store.resolve() or store.resolve() in out_abs.parents):
        raise QueryError(f"{out}: --out must not be inside the store")
    if out_abs.is_dir():
        raise QueryError(f"{out}: is a folder; --out names the {fmt} file to write")
    if not out_abs.parent.is_dir():
        raise QueryError(f"{out}: folder {out_abs.parent} does not exist")
    tmp = out_abs.parent / f".{out_abs.name}.{uuid.uuid4().hex}.tmp"
    try:
        if fmt == "parquet":
            pq.write_table(tbl, tmp, compression="zstd")
        else:
            pacsv.write_csv(_csv_safe(tbl), tmp)
        os.replace(tmp, out_abs)
    except OSError as exc:  # unwritable folder, full disk (pyarrow's IO errors are OSErrors)
        tmp.unlink(missing_ok=True)
        raise QueryError(f"{out}: cannot write: {_one_line(exc)}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _csv_safe(tbl):
    """CSV cannot hold lists or bytes: lists as JSON-like text, bytes as their length tag."""
    import pyarrow as pa
    import pyarrow.compute as pc

    cols = []
    for col in tbl.columns:
        t = col.type
        if pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_struct(t):
            col = pa.array([None if v is None else str(v) for v in col.to_pylist()], pa.string())
        elif pa.types.is_binary(t) or pa.types.is_large_binary(t):
            col = pc.binary_length(col).cast(pa.string())
            col = pc.binary_join_element_wise("<", col, " bytes>", "")
        cols.append(col)
    return pa.table(cols, names=tbl.column_names)


def _print_table(tbl, max_rows: int) -> None:
    import pandas as pd

    n = tbl.num_rows
    if tbl.column_names == ["explain_key", "explain_value"]:
        for value in tbl.column("explain_value").to_pylist():
            print(value)
        return
    df = tbl.slice(0, max_rows).to_pandas()
    for c in df.columns:
        if df[c].dtype == object:
            df[c] = df[c].map(lambda v: f"<{len(v)} bytes>" if isinstance(v, bytes) else v)
    with pd.option_context(
        "display.max_columns", None, "display.width", 200, "display.max_colwidth", 40
    ):
        print(df.to_string(index=False) if len(df.columns) else "(no columns)")
    more = f", showing the first {max_rows}" if n > max_rows else ""
    print(f"({n} row{'s' if n != 1 else ''}{more})")


def _local_root(store: str) -> Path | None:
    """The local folder of ``store`` (a path or a ``file://`` URI); None for other URIs."""
    from mapfeat.store._remote import RemoteRoot, is_uri

    if not is_uri(store):
        return Path(store)
    remote = RemoteRoot(store)
    return Path(remote.base) if remote.is_local else None


def run(args: argparse.Namespace) -> int:
    from mapfeat.errors import StoreError
    from mapfeat.store.store import Store

    try:
        exists = Store(args.store).exists()
    except StoreError as exc:
        raise QueryError(str(exc)) from None
    if not exists:
        raise QueryError(f"{args.store}: store folder not found")
    store = args.store
    fmt = args.format or (
        "table" if args.out is None else Path(args.out).suffix.lstrip(".").lower()
    )
    if fmt not in ("table", "csv", "parquet"):
        raise QueryError(f"cannot tell the output format from {args.out!r}: give --format")
    if fmt == "table" and args.out:
        raise QueryError("--out needs --format csv or parquet (or a .csv/.parquet name)")
    if fmt != "table" and not args.out:
        raise QueryError(f"--format {fmt} needs --out FILE")
    tbl = run_query(store, args.sql)
    if fmt == "table":
        _print_table(tbl, max(1, args.max_rows))
    else:
        _write(tbl, fmt, Path(args.out), _local_root(store))
        print(f"query: {tbl.num_rows} rows -> {args.out}", file=sys.stderr)
    return 0
