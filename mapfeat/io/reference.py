"""Reference feature versions: features from another source, stored beside mapfeat's own.

A drive folder of the ingest layout may hold ``reference/<name>.parquet`` (``mapfeat
import drive360`` writes ``reference/drive360.parquet``): per-step features computed by
someone else, under mapfeat's feature column names. ``ingest`` copies each into the store
as its own feature version, ``STORE/features/<name>/drive_id=<id>/part-0.parquet``, beside
mapfeat's ``features/v2/`` and never mixed with it (the ``features`` view reads only
``v1``). Read one with DuckDB::

    SELECT * FROM read_parquet('STORE/features/drive360/*/part-0.parquet')

The file holds ``drive_id``, ``ts``, ``lat``, ``lon``, the feature columns that the source
provides (types of the ``features`` schema) and any further numeric columns under their own
names. A reference is rewritten when its file changes (SHA-256), or with ``--force``.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from mapfeat.errors import DriveLogError

__all__ = ["plan_references", "write_references", "reference_key", "reference_schema", "FOLDER"]

#: Sub-folder of a drive folder holding reference feature files.
FOLDER = "reference"
_NAME = re.compile(r"[a-z][a-z0-9_]{0,31}")
_MANIFEST_KEY = b"mapfeat.manifest"
_FORMAT = "mapfeat.reference/1"


def _check_name(name: str, path: Path) -> str:
    # v<N> is mapfeat's own feature versions' namespace
    if not _NAME.fullmatch(name) or re.fullmatch(r"v\d+", name):
        raise DriveLogError(
            f"{path}: reference name {name!r}: use lower-case letters, digits and '_', "
            "not v<N> (mapfeat's own versions)"
        )
    return name


def reference_key(name: str, drive_id: str) -> str:
    """Key of a reference partition inside the store: ``features/<name>/drive_id=<id>/…``."""
    from mapfeat.store.layout import DATA_FILE, validate_drive_id

    return f"features/{name}/drive_id={validate_drive_id(drive_id)}/{DATA_FILE}"


def reference_schema(table: pa.Table) -> pa.Schema:
    """The stored schema: fixed leading columns, feature columns typed as in ``features``."""
    from mapfeat.store.schemas import load_schema

    feats = load_schema("features")
    fields = [
        pa.field("drive_id", pa.string(), nullable=False),
        pa.field("ts", pa.timestamp("us", tz="UTC"), nullable=False),
        pa.field("lat", pa.float64()),
        pa.field("lon", pa.float64()),
    ]
    fixed = {f.name for f in fields}
    for name in table.column_names:
        if name in fixed:
            continue
        i = feats.get_field_index(name)
        fields.append(
            feats.field(i).with_nullable(True) if i >= 0 else pa.field(name, pa.float64())
        )
    return pa.schema(fields)


def _load(path: Path, drive_id: str) -> pa.Table:
    import pandas as pd

    from mapfeat.io._clean import parse_timestamps

    try:
        df = pq.read_table(path).to_pandas()
    except (OSError, pa.ArrowException) as exc:
        raise DriveLogError(f"{path}: unreadable: {' '.join(str(exc).split())}") from None
    if "ts" not in df.columns:
        raise DriveLogError(f"{path}: missing column ts")
    ts, _ = parse_timestamps(df["ts"])
    if ts.isna().any():
        raise DriveLogError(f"{path}: row {int(ts.isna().to_numpy().argmax()) + 1}: bad ts")
    df["ts"] = ts
    df = df.drop(columns=[c for c in ("drive_id",) if c in df.columns])
    df.insert(0, "drive_id", pd.Series([drive_id] * len(df), dtype=object).values)
    for c in ("lat", "lon"):
        if c not in df.columns:
            df[c] = float("nan")
    tbl = pa.Table.from_pandas(df.sort_values("ts", kind="stable"), preserve_index=False)
    schema = reference_schema(tbl)
    try:
        return pa.table([tbl.column(f.name).cast(f.type) for f in schema], schema=schema)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
        raise DriveLogError(f"{path}: {' '.join(str(exc).split())}") from None


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _current(store, key: str) -> str | None:
    try:
        if store.remote is not None:
            with store.remote.open_input(key) as fh:
                meta = pq.read_schema(fh).metadata or {}
        else:
            meta = pq.read_schema(Path(store.root) / key).metadata or {}
        return json.loads(meta.get(_MANIFEST_KEY, b"{}")).get("fingerprint")
    except (OSError, ValueError, pa.ArrowException):
        return None


def plan_references(store, drive_dir: Path, drive_id: str, force: bool = False) -> list[tuple]:
    """Read and check the drive's reference files that need writing.

    Returns
    -------
    list of tuple
        ``(name, key, table)`` for each reference whose file changed (or all, ``force``).

    Raises
    ------
    DriveLogError
        A reference file is unreadable, has a bad name, no ``ts`` or a bad time.
    """
    folder = Path(drive_dir) / FOLDER
    if not folder.is_dir():
        return []
    todo = []
    for path in sorted(folder.glob("*.parquet")):
        name = _check_name(path.stem, path)
        key = reference_key(name, drive_id)
        fp = f"{_FORMAT}:{_sha256(path)}"
        if not force and _current(store, key) == fp:
            continue
        tbl = _load(path, drive_id)
        manifest = {"fingerprint": fp, "source": f"{FOLDER}/{path.name}", "rows": tbl.num_rows}
        meta = {**(tbl.schema.metadata or {}), _MANIFEST_KEY: json.dumps(manifest).encode()}
        todo.append((name, key, tbl.replace_schema_metadata(meta)))
    return todo


def write_references(store, planned: list[tuple]) -> dict[str, int]:
    """Write planned references atomically; returns ``{"features/<name>": rows}``."""
    from mapfeat.store._remote import RemoteRoot

    def writer(tbl):
        return lambda sink: pq.write_table(tbl, sink, compression="zstd", write_page_checksum=True)

    out = {}
    for name, key, tbl in planned:
        if store.remote is not None:
            store.remote.write_atomic(key, writer(tbl))
        else:
            # the same temp-file-and-rename write as a file:// store
            RemoteRoot(Path(store.root).absolute().as_uri()).write_atomic(key, writer(tbl))
        out[f"features/{name}"] = tbl.num_rows
    return out
