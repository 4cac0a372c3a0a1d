"""DuckDB views over the store (docs/store.md): ``open_store(root)``.

Every table is a view over ``read_parquet`` of its partition files, read with
``hive_partitioning=true``, explicit hive types (``drive_id VARCHAR``, so ``00000042`` stays
a string) and ``union_by_name=true`` where the files' schemas differ (older files that lack
a newer nullable column read as NULL). A table without data yet is an empty view with its
schema's columns and types.

``features`` reads the point-in-time (causal) feature version, ``features_offline`` the
offline one; ``samples`` is ``features`` ASOF-joined per drive with the latest CAN sample at or before
``ts`` (``steering_deg``, ``speed_kmh``, ``can_ts``; NULL when that sample is older than
``can_tolerance_s``, default 0.2 s) and with the latest camera frame at or before ``ts``
(``frame_ts``; NULL when older than ``frame_tolerance_s``, default 1.0 s). The scenario
views ``scenario_a|b|c`` filter ``samples``.

A partition that cannot be read (truncated), that is quarantined in ``errors`` (found
damaged by ``mapfeat verify``), or whose recorded input partitions are gone, is left out
of the views with one warning line on stderr; a damaged one also shows as an ``errors``
row (stage ``quarantine_<table>``). One bad file never stops the rest of the store from
being read.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from pathlib import Path, PurePosixPath

import pyarrow.fs as pafs

from mapfeat.errors import StoreError
from mapfeat.store._remote import RemoteRoot, is_uri
from mapfeat.store.layout import DATA_FILE, table_dir, table_glob
from mapfeat.store.schemas import TABLES, duckdb_type, load_schema

__all__ = [
    "open_store",
    "create_views",
    "samples_sql",
    "VIEWS",
    "SCENARIOS",
    "CAN_TOLERANCE_S",
    "FRAME_TOLERANCE_S",
]

#: Default ASOF tolerance of the CAN join in ``samples`` (seconds).
CAN_TOLERANCE_S = 0.2
#: Default ASOF tolerance of the frame join in ``samples`` (seconds).
FRAME_TOLERANCE_S = 1.0

#: The scenario subsets (docs/evaluate.md), as SQL conditions over ``samples``.
SCENARIOS: dict[str, str] = {
    "scenario_a": "(dist_traffic_light_m < 40 OR dist_pedestrian_crossing_m < 40)"
    " AND speed_limit_kmh <= 50",
    "scenario_b": "curvature_1pm > 0.01 AND speed_limit_kmh = 80"
    " AND (dist_intersection_m > 100 OR dist_intersection_m IS NULL)",
    "scenario_c": "dist_intersection_m < 20",
}

#: Feature versions beside ``features`` with a view of their own (same schema).
FEATURE_VERSION_VIEWS: tuple[str, ...] = ("features_offline",)
#: Every view ``open_store`` creates.
VIEWS: tuple[str, ...] = (*TABLES, *FEATURE_VERSION_VIEWS, "samples", *SCENARIOS)


def _q(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


def _lit(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def _partitions(root: Path | RemoteRoot, table: str) -> list[tuple[str, str]]:
    """``(drive_id, path DuckDB reads)`` of every data file of ``table``, sorted."""
    if isinstance(root, RemoteRoot):
        key = table_dir(PurePosixPath(), table).as_posix()
        depth = 2 if table == "errors" else 1
        out = [
            (PurePosixPath(k).parent.name.removeprefix("drive_id="), root.engine_path(k))
            for k in root.data_files(key, depth, DATA_FILE)
        ]
        return sorted(out, key=lambda r: r[1])
    tdir = table_dir(root, table)
    if not tdir.is_dir():
        return []
    pattern = "*/*/part-0.parquet" if table == "errors" else "*/part-0.parquet"
    return sorted((p.parent.name.removeprefix("drive_id="), str(p)) for p in tdir.glob(pattern))


def _tail_problem(path: str) -> str | None:
    """Why a local file cannot be Parquet (truncated: no footer magic), else ``None``.

    Eight bytes per file: enough to catch a truncated or overwritten file before DuckDB
    fails every query that touches its table."""
    try:
        with open(path, "rb") as fh:
            size = fh.seek(0, os.SEEK_END)
            if size < 12:
                return f"truncated ({size} bytes)"
            fh.seek(-8, os.SEEK_END)
            tail = fh.read(8)
    except OSError as exc:
        return f"cannot read: {exc.strerror or exc}"
    if tail[4:] != b"PAR1":
        return "truncated or not Parquet (no footer magic at the end)"
    if int.from_bytes(tail[:4], "little") + 12 > size:
        return "truncated (footer longer than the file)"
    return None


def _escape_glob(path: str) -> str:
    """Make DuckDB read glob characters in a store's own path literally (``[*]`` etc.),
    so that a store named ``st*re`` never reads its sibling folders."""
    return "".join(f"[{c}]" if c in "*?[" else c for c in path)


def _glob(root: Path | RemoteRoot, table: str) -> str:
    """The ``read_parquet`` argument (SQL literal) that reads every partition of ``table``."""
    if isinstance(root, RemoteRoot):
        return _lit(root.engine_path(table_glob(PurePosixPath(), table)))
    tdir = str(table_dir(root, table))
    return _lit(_escape_glob(tdir) + table_glob(root, table).removeprefix(tdir))


def _file_list(root: Path | RemoteRoot, paths: list[str]) -> str:
    """A ``read_parquet`` list argument of exactly these files."""
    if isinstance(root, RemoteRoot):
        return "[" + ", ".join(_lit(p) for p in paths) + "]"
    return "[" + ", ".join(_lit(_escape_glob(p)) for p in paths) + "]"


def _bad_footers(con, root, paths: list[str]) -> dict[str, str]:
    """The files among ``paths`` whose footer DuckDB cannot read (one probe each; only
    run when reading them all at once failed)."""
    import duckdb

    bad = {}
    for p in paths:
        try:
            con.execute(f"SELECT count(*) FROM parquet_schema({_file_list(root, [p])})")
        except duckdb.Error as exc:
            bad[p] = str(exc).strip().splitlines()[0] if str(exc).strip() else "unreadable"
    return bad


def _table_sql(con, root: Path | RemoteRoot, table: str, files: list[str] | None) -> str:
    """SQL of one table's view over ``files`` (``None``: every partition, by glob)."""
    schema = load_schema(table)
    if files is not None and not files:
        cols = ", ".join(f"CAST(NULL AS {duckdb_type(f.type)}) AS {_q(f.name)}" for f in schema)
        return f"SELECT {cols} WHERE false"
    glob = _glob(root, table) if files is None else _file_list(root, files)
    hive = (
        "{'stage': VARCHAR, 'drive_id': VARCHAR}" if table == "errors" else "{'drive_id': VARCHAR}"
    )
    # One pass over the footers (cached for the connection): do all files share a schema?
    # Then each bind of the view reads one footer (union_by_name binds read them all, at
    # every query that uses the view).
    schemas = con.execute(
        f"""SELECT s, min(file_name) FROM (
                SELECT file_name, list(name || ':' || coalesce(type, '') ORDER BY name) AS s
                FROM parquet_schema({glob}) GROUP BY file_name)
            GROUP BY s"""
    ).fetchall()
    union = "true" if len(schemas) > 1 else "false"
    src = (
        f"read_parquet({glob}, hive_partitioning = true, hive_types = {hive}, "
        f"union_by_name = {union})"
    )
    present = [r[0] for r in con.execute(f"DESCRIBE SELECT * FROM {src}").fetchall()]
    if set(schema.names) <= set(present):
        return f"SELECT * FROM {src}"
    cols = []
    for f in schema:
        if f.name in present:
            cols.append(_q(f.name))
        else:  # no file has this column yet
            cols.append(f"CAST(NULL AS {duckdb_type(f.type)}) AS {_q(f.name)}")
    known = {f.name for f in schema}
    cols += [_q(c) for c in present if c not in known]  # newer nullable columns
    return f"SELECT {', '.join(cols)} FROM {src}"


#: Tables whose partitions record the partitions they were computed from (manifest
#: ``inputs``): a drive whose recorded input is gone or left out is left out of the
#: derived view too, so ``samples`` never shows a drive without its inputs.
_DERIVED = ("matched", "route", "features", "features_offline")


def _recorded_inputs(con, root, files: list[str]) -> dict[str, list[str]]:
    """Per file, the tables its manifest records as inputs (non-NULL ``inputs`` keys)."""
    import json

    if not files:
        return {}
    rows = con.execute(
        f"SELECT file_name, value FROM parquet_kv_metadata({_file_list(root, files)}) "
        "WHERE decode(key) = 'mapfeat.manifest'"
    ).fetchall()
    out = {}
    for name, value in rows:
        try:
            inputs = json.loads(bytes(value).decode()).get("inputs")
        except (ValueError, AttributeError, UnicodeDecodeError):
            continue
        if isinstance(inputs, dict):
            out[name] = [t for t, v in inputs.items() if v is not None and t in TABLES]
    return out


def _quarantined(root: Path | RemoteRoot) -> dict[tuple[str, str], str]:
    from mapfeat.store.store import Store

    try:
        return Store(root.uri if isinstance(root, RemoteRoot) else root).quarantined()
    except Exception:  # noqa: BLE001 - an unreadable errors table must not close the store
        return {}


def _view_sqls(
    con, root: Path | RemoteRoot, verify: bool = False
) -> tuple[dict[str, str], dict[str, bool], list]:
    """SQL of every table's view, which tables have data, and what was left out:
    ``[(table, drive_id, why, damaged)]``."""
    import duckdb

    from mapfeat.store.store import Store

    store = Store(root.uri if isinstance(root, RemoteRoot) else root) if verify else None
    quarantined = _quarantined(root)
    kept: dict[str, set[str]] = {}
    sqls: dict[str, str] = {}
    left_out: list[tuple[str, str, str, bool]] = []
    for table in (*TABLES, *FEATURE_VERSION_VIEWS):
        parts = _partitions(root, table)
        drop: dict[str, tuple[str, str, bool]] = {}  # path -> (drive, why, damaged)
        for drive, path in parts:
            why = quarantined.get((table, drive)) if table != "errors" else None
            if why is not None:
                drop[path] = (drive, f"quarantined: {why}", False)
                continue
            why = None if isinstance(root, RemoteRoot) else _tail_problem(path)
            if why is None and store is not None and table != "errors":
                why = store.check(table, drive)  # content hash (or page CRCs): reads it all
            if why is not None:
                drop[path] = (drive, why, True)
        names = dict((p, d) for d, p in parts)
        if table in _DERIVED:
            files = [p for _, p in parts if p not in drop]
            while True:
                try:
                    recorded = _recorded_inputs(con, root, files)
                    break
                except duckdb.Error:
                    bad = _bad_footers(con, root, files)
                    if not bad:
                        raise
                    drop.update({p: (names[p], f"unreadable: {w}", True) for p, w in bad.items()})
                    files = [p for p in files if p not in bad]
            for path in files:
                gone = [t for t in recorded.get(path, []) if names[path] not in kept[t]]
                if gone:
                    why = f"its {' and '.join(gone)} partition is gone or left out"
                    drop[path] = (names[path], why, False)
        while True:
            files = [p for _, p in parts if p not in drop]
            try:
                sqls[table] = _table_sql(con, root, table, files if drop or not files else None)
                break
            except duckdb.Error:
                bad = _bad_footers(con, root, files)
                if not bad:
                    raise
                drop.update({p: (names[p], f"unreadable: {why}", True) for p, why in bad.items()})
        kept[table] = {d for d, p in parts if p not in drop}
        left_out += [(table, d, why, dmg) for d, why, dmg in drop.values()]
    have = {t: bool(kept[t]) for t in TABLES}
    return sqls, have, left_out


def _errors_sql(base: str, left_out: list, quarantined_stages: set[tuple[str, str]]) -> str:
    """``errors`` plus one row per partition found damaged now (not yet quarantined)."""
    rows = [
        f"({_lit('quarantine_' + t)}, {_lit(d)}, {_lit(why)})"
        for t, d, why, damaged in left_out
        if damaged and t != "errors" and ("quarantine_" + t, d) not in quarantined_stages
    ]
    if not rows:
        return base
    return f"""SELECT * FROM ({base}) UNION ALL BY NAME
        SELECT stage, drive_id, reason, now()::TIMESTAMPTZ AS ts
        FROM (VALUES {", ".join(rows)}) v(stage, drive_id, reason)"""


def _warn(left_out: list) -> None:
    """One line on stderr naming what the views leave out (and why, for the first few)."""
    if not left_out:
        return
    shown = "; ".join(f"{t}/drive_id={d} ({why})" for t, d, why, _ in left_out[:3])
    more = f"; and {len(left_out) - 3} more" if len(left_out) > 3 else ""
    print(
        f"mapfeat: warning: {len(left_out)} partition(s) left out of the views: {shown}{more}"
        " (see the errors table; `mapfeat verify` checks every partition)",
        file=sys.stderr,
    )


def create_views(
    con,
    root: str | os.PathLike[str],
    *,
    can_tolerance_s: float = CAN_TOLERANCE_S,
    frame_tolerance_s: float = FRAME_TOLERANCE_S,
    warn: bool = True,
    verify: bool = False,
) -> list[tuple[str, str, str]]:
    """(Re)create every view of the store ``root`` on the DuckDB connection ``con``.

    A partition that cannot be read (truncated: no Parquet footer), that is quarantined
    in ``errors`` (``mapfeat verify`` found it damaged), or whose inputs are gone or left
    out (``matched``/``route`` without ``gps``; ``features`` without ``matched`` and
    ``route``) is left out of the views; damaged ones also show in the ``errors`` view
    (stage ``quarantine_<table>``). Tables with nothing left out read their partitions
    by glob, so partitions written later are seen; others read the listed files.

    Parameters
    ----------
    con
        A ``duckdb.DuckDBPyConnection``.
    root
        Store directory or URI (``file:///…``, ``s3://…``).
    can_tolerance_s
        Oldest CAN sample (seconds before ``ts``) that ``samples`` still joins.
    frame_tolerance_s
        Oldest frame (seconds before ``ts``) that ``samples`` still joins.
    warn
        Print one line on stderr when something is left out.
    verify
        Also check every partition's bytes (:meth:`~mapfeat.store.Store.check`: its
        SHA-256 against the sidecar) and leave out the damaged ones. DuckDB does not
        check Parquet page checksums, so without this (or a ``mapfeat verify`` run, which
        quarantines) a flipped bit in a data page can reach a query. Reads the whole store.

    Returns
    -------
    list of tuple
        ``(table, drive_id, why)`` of every partition left out.
    """
    if isinstance(root, RemoteRoot):
        pass
    elif is_uri(root):
        root = RemoteRoot(str(root))
    else:
        root = Path(root).resolve()
    sqls, have, left_out = _view_sqls(con, root, verify)
    quarantined = {("quarantine_" + t, d) for t, d in _quarantined(root)}
    sqls["errors"] = _errors_sql(sqls["errors"], left_out, quarantined)
    for table in (*TABLES, *FEATURE_VERSION_VIEWS):
        con.execute(f"CREATE OR REPLACE VIEW {table} AS {sqls[table]}")
    can_us = max(1, int(round(float(can_tolerance_s) * 1e6)))
    frame_us = max(1, int(round(float(frame_tolerance_s) * 1e6)))
    have = {"with_can": have["can"], "with_frames": have["frames"]}
    con.execute(f"CREATE OR REPLACE VIEW samples AS {samples_sql(None, can_us, frame_us, **have)}")
    for name, cond in SCENARIOS.items():
        sql = samples_sql(cond, can_us, frame_us, **have)
        con.execute(f"CREATE OR REPLACE VIEW {name} AS {sql}")
    if warn:
        _warn(left_out)
    return [(t, d, why) for t, d, why, _ in left_out]


def samples_sql(
    cond: str | None,
    can_us: int,
    frame_us: int,
    *,
    with_can: bool = True,
    with_frames: bool = True,
) -> str:
    """SQL of ``samples`` (``cond`` None) or of ``samples`` restricted to ``cond``.

    The ASOF joins are computed in a sub-query grouped by ``(drive_id, ts)`` and LEFT
    joined back, so a query that uses no CAN/frame column (``count(*)``) needs only the
    ``features`` scan: DuckDB drops a LEFT join on a unique key whose columns are unused.
    With a condition (the scenario views), CAN and frames are joined in two such
    sub-queries, each over the selected steps only: CAN by an equi-join of each step with
    the CAN samples of its tolerance bucket and the one before (``epoch_us // tolerance``),
    keeping the latest at or before the step (no sort, about twice as fast as an ASOF join
    here); frames (faster, several cameras) are cut to the same buckets by a hash
    semi-join and then ASOF-joined. The result is the same as ``SELECT * FROM samples
    WHERE cond``: every sample within the tolerance of a step lies in its bucket or the one
    before, and a sample farther away is NULLed by the tolerance test anyway. A table without data (``with_can`` /
    ``with_frames`` false) is not joined at all: its columns are NULL.
    """
    where = f"WHERE {cond}" if cond else ""
    null_ts = "CAST(NULL AS TIMESTAMP WITH TIME ZONE)"
    if not with_can and not with_frames:
        return f"""
        SELECT *, CAST(NULL AS DOUBLE) AS steering_deg, CAST(NULL AS DOUBLE) AS speed_kmh,
               {null_ts} AS can_ts, {null_ts} AS frame_ts
        FROM features {where}
    """
    if cond:
        return _scenario_sql(where, can_us, frame_us, with_can, with_frames)
    # Inlined, not a CTE: a CTE (materialised) would stop DuckDB dropping the unused join.
    g = "(SELECT drive_id, ts FROM features)"
    can_src = "(SELECT drive_id, ts AS can_ts, steering_deg, speed_kmh FROM can)"
    frame_src = "(SELECT DISTINCT drive_id, ts AS frame_ts FROM frames)"
    can_ok = f"epoch_us(g.ts) - epoch_us(c.can_ts) <= {can_us}"
    frame_ok = f"epoch_us(g.ts) - epoch_us(r.frame_ts) <= {frame_us}"
    joins = []
    if with_can:
        cols = f"""any_value(CASE WHEN {can_ok} THEN c.steering_deg END) AS steering_deg,
                   any_value(CASE WHEN {can_ok} THEN c.speed_kmh END) AS speed_kmh,
                   any_value(CASE WHEN {can_ok} THEN c.can_ts END) AS can_ts,"""
        joins.append(f"ASOF LEFT JOIN {can_src} c ON g.drive_id = c.drive_id AND g.ts >= c.can_ts")
    else:
        cols = f"""CAST(NULL AS DOUBLE) AS steering_deg, CAST(NULL AS DOUBLE) AS speed_kmh,
                   {null_ts} AS can_ts,"""
    if with_frames:
        cols += f"""
                   any_value(CASE WHEN {frame_ok} THEN r.frame_ts END) AS frame_ts"""
        joins.append(
            f"ASOF LEFT JOIN {frame_src} r ON g.drive_id = r.drive_id AND g.ts >= r.frame_ts"
        )
    else:
        cols += f"\n                   {null_ts} AS frame_ts"
    join_sql = "\n            ".join(joins)
    return f"""
        SELECT f.*, a.steering_deg, a.speed_kmh, a.can_ts, a.frame_ts
        FROM features f
        LEFT JOIN (
            SELECT g.drive_id, g.ts,
                   {cols}
            FROM {g} g
            {join_sql}
            GROUP BY g.drive_id, g.ts
        ) a ON f.drive_id = a.drive_id AND f.ts = a.ts
    """


def _scenario_sql(where: str, can_us: int, frame_us: int, with_can: bool, with_frames: bool):
    """``samples`` restricted by ``where`` (see :func:`samples_sql`)."""
    null_ts = "CAST(NULL AS TIMESTAMP WITH TIME ZONE)"
    g = f"(SELECT drive_id, ts FROM features {where})"
    joins, out = [], []
    if with_can:
        # the candidates of a step: CAN samples at or before it in its tolerance bucket or
        # the one before (an equi-join on (drive_id, bucket)); the latest wins. arg_max_null
        # keeps a NULL value of the latest sample (as the ASOF join does).
        bucket = f"epoch_us(ts) // {can_us}"
        joins.append(f"""LEFT JOIN (
            SELECT g.drive_id, g.ts,
                   arg_max_null(c.steering_deg, c.ts) AS steering_deg,
                   arg_max_null(c.speed_kmh, c.ts) AS speed_kmh,
                   max(c.ts) AS can_ts
            FROM (SELECT drive_id, ts, unnest([{bucket}, {bucket} - 1]) AS k FROM {g}) g
            JOIN (SELECT drive_id, ts, steering_deg, speed_kmh, {bucket} AS k FROM can) c
              ON c.drive_id = g.drive_id AND c.k = g.k
             AND c.ts <= g.ts AND epoch_us(g.ts) - epoch_us(c.ts) <= {can_us}
            GROUP BY g.drive_id, g.ts
        ) a ON f.drive_id = a.drive_id AND f.ts = a.ts""")
        out.append("a.steering_deg, a.speed_kmh, a.can_ts")
    else:
        out.append(
            f"CAST(NULL AS DOUBLE) AS steering_deg, CAST(NULL AS DOUBLE) AS speed_kmh, "
            f"{null_ts} AS can_ts"
        )
    if with_frames:
        # frames come faster and per camera: cut them to the tolerance buckets of the
        # selected steps (a hash semi-join), then ASOF join
        frame_src = f"""(SELECT DISTINCT r.drive_id, r.ts AS frame_ts FROM frames r
            SEMI JOIN (SELECT drive_id, unnest([b, b - 1]) AS k
                       FROM (SELECT drive_id, epoch_us(ts) // {frame_us} AS b FROM {g})) kf
            ON r.drive_id = kf.drive_id AND epoch_us(r.ts) // {frame_us} = kf.k)"""
        frame_ok = f"epoch_us(g.ts) - epoch_us(r.frame_ts) <= {frame_us}"
        joins.append(f"""LEFT JOIN (
            SELECT g.drive_id, g.ts,
                   any_value(CASE WHEN {frame_ok} THEN r.frame_ts END) AS frame_ts
            FROM {g} g
            ASOF LEFT JOIN {frame_src} r ON g.drive_id = r.drive_id AND g.ts >= r.frame_ts
            GROUP BY g.drive_id, g.ts
        ) b ON f.drive_id = b.drive_id AND f.ts = b.ts""")
        out.append("b.frame_ts")
    else:
        out.append(f"{null_ts} AS frame_ts")
    join_sql = "\n        ".join(joins)
    return f"""
        SELECT f.*, {", ".join(out)}
        FROM (SELECT * FROM features {where}) f
        {join_sql}
    """


def open_store(
    root: str | os.PathLike[str],
    *,
    sandbox: bool = False,
    can_tolerance_s: float = CAN_TOLERANCE_S,
    frame_tolerance_s: float = FRAME_TOLERANCE_S,
    threads: int | None = None,
    temp_directory: str | os.PathLike[str] | None = None,
    setup_sql: Sequence[str] = (),
    verify: bool = False,
):
    """Open an in-memory DuckDB connection with the store's views.

    Partitions that are truncated, quarantined (``mapfeat verify`` found them damaged) or
    whose recorded inputs are gone are left out of the views, with one warning line on
    stderr (see :func:`create_views`).

    Parameters
    ----------
    root
        Store directory (it may be empty or not exist yet: every view is then empty), or
        a URI that pyarrow's filesystems understand: ``file:///…`` (read as the local
        folder) or an object store (``s3://bucket/prefix``: the views read
        ``s3://bucket/prefix/<table>/*/part-0.parquet`` through DuckDB's ``httpfs``; see
        ``docs/store.md`` for credentials).
    sandbox
        Restrict the connection's file access to the store directory and lock its
        configuration (what ``mapfeat query`` uses for user SQL).
    can_tolerance_s, frame_tolerance_s
        ASOF tolerances of ``samples`` (seconds).
    threads
        DuckDB worker threads; DuckDB's default (all cores) when ``None``.
    temp_directory
        With ``sandbox``, the only other folder DuckDB may use (to spill big joins).
    setup_sql
        Statements run first (e.g. ``CREATE SECRET`` for an object store). For an
        object-store root the ``httpfs`` extension is loaded and, when no S3 secret
        exists yet, one is created from the AWS credential chain (best effort).
    verify
        Check every partition's content hash first and leave out damaged ones (reads the
        whole store; see :func:`create_views`).

    Returns
    -------
    duckdb.DuckDBPyConnection
        Connection with the views ``gps``, ``can``, ``frames``, ``matched``, ``route``,
        ``features`` (the point-in-time version), ``features_offline`` (the offline
        version), ``errors``, ``samples``, ``scenario_a``, ``scenario_b``,
        ``scenario_c``; session time zone UTC.
    """
    import duckdb

    remote = RemoteRoot(str(root)) if is_uri(root) else None
    if remote is not None:
        rootp = remote
        if remote.kind("") == pafs.FileType.File:
            raise StoreError(f"{remote.uri}: store path is not a directory")
    else:
        rootp = Path(root)
        if rootp.exists() and not rootp.is_dir():
            raise StoreError(f"{rootp}: store path is not a directory")
    con = duckdb.connect(":memory:")
    try:
        con.execute("SET TimeZone = 'UTC'")
        for stmt in setup_sql:
            con.execute(stmt)
        if remote is not None and not remote.is_local:
            _object_store_setup(con, remote)
        # read each footer once per connection (views bind the same files several times);
        # DuckDB re-reads a footer whose file changed
        con.execute("SET parquet_metadata_cache = true")
        if threads is not None:
            con.execute(f"SET threads = {int(threads)}")
        create_views(
            con,
            rootp,
            can_tolerance_s=can_tolerance_s,
            frame_tolerance_s=frame_tolerance_s,
            verify=verify,
        )
        if sandbox:
            if remote is not None:
                allowed = remote.engine_path("").rstrip("/") + "/"
            else:
                allowed = str(rootp.resolve()).rstrip("/") + "/"
            dirs = [_lit(allowed)]
            if temp_directory is not None:  # where DuckDB may spill big joins
                spill = str(Path(temp_directory).resolve())
                con.execute(f"SET temp_directory = {_lit(spill)}")
                dirs.append(_lit(spill.rstrip("/") + "/"))
            con.execute(f"SET allowed_directories = [{', '.join(dirs)}]")
            con.execute("SET enable_external_access = false")
            con.execute("SET lock_configuration = true")
    except duckdb.Error as exc:
        con.close()
        where = remote.uri if remote is not None else rootp
        raise StoreError(f"{where}: cannot open store views: {str(exc).splitlines()[0]}") from None
    return con


def _object_store_setup(con, remote: RemoteRoot) -> None:
    """Load ``httpfs``; for S3 without a secret, try one from the AWS credential chain."""
    import duckdb

    try:
        con.execute("LOAD httpfs")
    except duckdb.Error:
        try:
            con.execute("INSTALL httpfs")
            con.execute("LOAD httpfs")
        except duckdb.Error as exc:
            raise StoreError(
                f"{remote.uri}: DuckDB's httpfs extension is needed to query an object store "
                f"(run INSTALL httpfs once where there is internet access): "
                f"{str(exc).splitlines()[0]}"
            ) from None
    if remote.fs.type_name != "s3":
        return
    have = con.execute("SELECT count(*) FROM duckdb_secrets() WHERE type = 's3'").fetchone()[0]
    if have:
        return
    region = getattr(remote.fs, "region", None)
    extra = f", REGION {_lit(region)}" if region else ""
    try:
        con.execute(f"CREATE SECRET mapfeat_s3 (TYPE s3, PROVIDER credential_chain{extra})")
    except Exception:  # noqa: BLE001 - no aws extension / credentials: DuckDB's defaults
        pass
