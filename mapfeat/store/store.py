"""The Parquet feature store: one file per table per drive, written atomically.

Every partition ``<table>/drive_id=<id>/`` holds exactly one data file ``part-0.parquet``
(zstd, sorted by ``ts``, the checked-in schema embedded in its metadata) and a sidecar
``_manifest.json``. The manifest is also embedded in the Parquet footer under the key
``mapfeat.manifest``; the footer copy is authoritative (it is renamed into place in the
same atomic step as the data), the sidecar is for people and tools.

A write goes to a hidden temporary file in the partition folder, is flushed and fsynced,
then renamed over the old file (``os.replace``, atomic on POSIX). A job killed at any
point leaves either the old partition or the new one, never a half-written file that a
reader would see (readers glob ``part-0.parquet`` only).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import functools
import hashlib
import json
import os
import time
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

import mapfeat
from mapfeat.errors import StoreError
from mapfeat.store.layout import (
    DATA_FILE,
    MANIFEST_FILE,
    partition_dir,
    table_dir,
    validate_drive_id,
    validate_stage,
)
from mapfeat.store.schemas import conform, load_schema, schema_version

__all__ = ["Store", "fingerprint", "file_info", "code_version", "MANIFEST_KEY"]

#: Parquet footer key holding a partition's manifest (JSON).
MANIFEST_KEY = b"mapfeat.manifest"

_SORT_KEYS: dict[str, list[str]] = {
    "gps": ["ts"],
    "can": ["ts"],
    "frames": ["ts", "camera"],
    "matched": ["ts"],
    "route": ["segment", "seq"],
    "features": ["ts"],
    "errors": ["ts"],
}
_NULLABLE_INT = {
    pa.int64(): pd.Int64Dtype(),
    pa.int32(): pd.Int32Dtype(),
    pa.int16(): pd.Int16Dtype(),
    pa.int8(): pd.Int8Dtype(),
}


def _json_default(obj: Any) -> Any:
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {"__type__": type(obj).__name__, **dataclasses.asdict(obj)}
    if isinstance(obj, set | frozenset):
        return sorted(obj, key=repr)
    if isinstance(obj, bytes):
        return obj.hex()
    if isinstance(obj, dt.datetime | dt.date | pd.Timestamp):
        return obj.isoformat()
    if hasattr(obj, "item") and callable(obj.item):  # numpy scalars
        return obj.item()
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"cannot fingerprint a {type(obj).__name__}")


def fingerprint(inputs: Mapping[str, Any]) -> str:
    """Stable hash of a job's inputs (what decides whether a partition is current).

    Parameters
    ----------
    inputs
        JSON-like mapping: input file digests (see :func:`file_info`), upstream
        fingerprints, parameters (dataclasses are expanded), versions. Key order does not
        matter.

    Returns
    -------
    str
        ``"sha256:<hex>"`` of the canonical JSON of ``inputs``.
    """
    try:
        text = json.dumps(
            inputs, sort_keys=True, default=_json_default, separators=(",", ":"), allow_nan=True
        )
    except (TypeError, ValueError) as exc:
        raise StoreError(f"cannot fingerprint inputs: {exc}") from None
    return "sha256:" + hashlib.sha256(text.encode("utf-8")).hexdigest()


def file_info(path: str | os.PathLike[str], *, base: str | os.PathLike[str] | None = None) -> dict:
    """Lineage record of one input file: ``{"path", "size", "sha256"}``.

    Parameters
    ----------
    path
        The file.
    base
        If given, ``path`` is recorded relative to it.

    Returns
    -------
    dict
        Path (as a string), size in bytes and SHA-256 hex digest of the content.
    """
    p = Path(path)
    h = hashlib.sha256()
    try:
        with open(p, "rb") as fh:
            for block in iter(functools.partial(fh.read, 1 << 20), b""):
                h.update(block)
        size = p.stat().st_size
    except OSError as exc:
        raise StoreError(f"{p}: cannot read input: {exc.strerror or exc}") from None
    shown = os.path.relpath(p, base) if base is not None else os.fspath(p)
    return {"path": shown, "size": size, "sha256": h.hexdigest()}


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """``mapfeat`` version, plus ``+g<commit>`` when running from a git checkout."""
    version = mapfeat.__version__
    git = Path(mapfeat.__file__).resolve().parents[1] / ".git"
    try:
        head = (git / "HEAD").read_text().strip()
        if head.startswith("ref: "):
            ref = head[5:]
            ref_file = git / ref
            if ref_file.is_file():
                head = ref_file.read_text().strip()
            else:
                head = ""
                for line in (git / "packed-refs").read_text().splitlines():
                    if line.endswith(" " + ref):
                        head = line.split()[0]
        if head:
            version += f"+g{head[:12]}"
    except OSError:
        pass
    return version


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class Store:
    """A feature store rooted at a directory (created on first write).

    Parameters
    ----------
    root
        Store directory.

    Examples
    --------
    >>> store = Store("/tmp/store")                                   # doctest: +SKIP
    >>> fp = store.fingerprint({"gps": store.manifest("gps", "0042")["fingerprint"]})
    >>> if not store.is_current("matched", "0042", fp):              # doctest: +SKIP
    ...     store.write("matched", "0042", matched_df, {"fingerprint": fp})
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise StoreError(f"{self.root}: store path exists and is not a directory")

    def __repr__(self) -> str:
        return f"Store({os.fspath(self.root)!r})"

    # ----------------------------------------------------------------------------- paths
    def path(self, table: str, drive_id: str) -> Path:
        """Data file of one drive's partition (it may not exist yet)."""
        return partition_dir(self.root, table, drive_id) / DATA_FILE

    def drive_ids(self, table: str) -> list[str]:
        """Drives that have a partition in ``table`` (sorted; strings, never ints).

        For ``errors``, the drives with at least one recorded error.
        """
        tdir = table_dir(self.root, table)
        if table == "errors":
            ids: set[str] = set()
            if tdir.is_dir():
                for stage in os.scandir(tdir):
                    if stage.is_dir() and stage.name.startswith("stage="):
                        ids.update(self._ids_in(Path(stage.path)))
            return sorted(ids)
        return sorted(self._ids_in(tdir))

    @staticmethod
    def _ids_in(tdir: Path) -> list[str]:
        if not tdir.is_dir():
            return []
        out = []
        for entry in os.scandir(tdir):
            if entry.name.startswith("drive_id=") and os.path.isfile(
                os.path.join(entry.path, DATA_FILE)
            ):
                out.append(entry.name[len("drive_id=") :])
        return out

    # ------------------------------------------------------------------------------ read
    def read(self, table: str, drive_id: str, columns: list[str] | None = None) -> pd.DataFrame:
        """Read one drive's partition of ``table``.

        Parameters
        ----------
        table
            Table name (SPEC §5).
        drive_id
            The drive.
        columns
            Subset of columns to read; all by default.

        Returns
        -------
        pandas.DataFrame
            ``ts`` as ``datetime64[us, UTC]``, ``drive_id`` a string, nullable integer
            columns as pandas nullable integers (``Int64``, ...), rows sorted by ``ts``.
        """
        path = self.path(table, drive_id)
        if not path.is_file():
            raise StoreError(f"{table}/drive_id={drive_id}: no such partition in {self.root}")
        try:
            tbl = pq.read_table(path, columns=columns)
        except (OSError, pa.ArrowException) as exc:
            raise StoreError(f"{path}: unreadable partition: {exc}") from None
        schema = load_schema(table)
        for field in schema:  # a file older than a newly added nullable column
            if field.name not in tbl.column_names and (columns is None or field.name in columns):
                tbl = tbl.append_column(field, pa.nulls(tbl.num_rows, type=field.type))
        return _to_pandas(tbl, schema)

    def manifest(self, table: str, drive_id: str) -> dict | None:
        """Manifest of one partition (from the Parquet footer), or ``None`` if absent."""
        path = self.path(table, drive_id)
        try:
            meta = pq.read_schema(path).metadata or {}
        except FileNotFoundError:
            return None
        except (OSError, pa.ArrowException) as exc:
            raise StoreError(f"{path}: unreadable partition: {exc}") from None
        raw = meta.get(MANIFEST_KEY)
        return json.loads(raw) if raw else {}

    # ----------------------------------------------------------------------------- write
    def write(
        self,
        table: str,
        drive_id: str,
        df: pd.DataFrame | pa.Table,
        manifest: Mapping[str, Any] | None = None,
    ) -> Path:
        """Validate ``df`` against the table's schema and replace the drive's partition.

        Parameters
        ----------
        table
            Table name (not ``errors``: use :meth:`record_error`).
        drive_id
            The drive; a ``drive_id`` column in ``df``, if any, must equal it.
        df
            The rows (any order: they are sorted by ``ts``, or ``segment, seq`` for
            ``route``).
        manifest
            Lineage of the partition: at least ``fingerprint`` (see :meth:`fingerprint`),
            typically ``inputs``, ``params`` and ``graph``. ``table``, ``drive_id``,
            ``rows``, ``schema_version``, ``code_version`` and ``written_at`` are added.

        Returns
        -------
        pathlib.Path
            The written data file.
        """
        if table == "errors":
            raise StoreError("write errors with Store.record_error")
        validate_drive_id(drive_id)
        where = f"{table}/drive_id={drive_id}"
        tbl = self._with_drive_id(df, drive_id, where)
        tbl = conform(table, tbl, where=where)
        tbl = _sorted(tbl, _SORT_KEYS[table])
        full = dict(manifest or {})
        full.update(
            table=table,
            drive_id=drive_id,
            rows=tbl.num_rows,
            schema_version=schema_version(table),
            code_version=code_version(),
            written_at=dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        )
        full.setdefault("fingerprint", None)
        try:
            text = json.dumps(full, sort_keys=True, default=_json_default, indent=1)
        except (TypeError, ValueError) as exc:
            raise StoreError(f"{where}: manifest is not JSON-serialisable: {exc}") from None
        tbl = tbl.replace_schema_metadata({**tbl.schema.metadata, MANIFEST_KEY: text})
        pdir = partition_dir(self.root, table, drive_id)
        final = pdir / DATA_FILE
        self._atomic_parquet(tbl, final)
        try:
            _atomic_text(text + "\n", pdir / MANIFEST_FILE)
        except OSError:
            pass  # the footer copy is authoritative; the sidecar is a convenience
        return final

    @staticmethod
    def _with_drive_id(df: pd.DataFrame | pa.Table, drive_id: str, where: str) -> pa.Table:
        if isinstance(df, pa.Table):
            tbl = df
        else:
            if not isinstance(df, pd.DataFrame):
                raise StoreError(f"{where}: expected a DataFrame, got {type(df).__name__}")
            tbl = None
        names = tbl.column_names if tbl is not None else list(df.columns)
        if "drive_id" in names:
            col = tbl.column("drive_id") if tbl is not None else pa.array(df["drive_id"])
            if not pa.types.is_string(col.type) and not pa.types.is_large_string(col.type):
                raise StoreError(f"{where}: column 'drive_id' must hold strings, got {col.type}")
            if pc.any(pc.not_equal(col, drive_id)).as_py() or col.null_count:
                raise StoreError(f"{where}: column 'drive_id' holds ids other than {drive_id!r}")
            if tbl is None:
                return _pandas_to_arrow(df, where)
            return tbl
        if tbl is None:
            df = df.copy(deep=False)
            df.insert(0, "drive_id", pd.Series([drive_id] * len(df), index=df.index, dtype=object))
            return _pandas_to_arrow(df, where)
        return tbl.add_column(0, "drive_id", pa.array([drive_id] * tbl.num_rows, pa.string()))

    def _atomic_parquet(self, tbl: pa.Table, final: Path) -> None:
        """Write ``tbl`` to ``final`` via a hidden temp file; undo created dirs on failure."""
        created: list[Path] = []
        d = final.parent
        while not d.exists():
            created.append(d)
            d = d.parent
        tmp = final.parent / f".{final.name}.{uuid.uuid4().hex}.tmp"
        if not created:
            _remove_stale_temp(final.parent)
        try:
            final.parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, "wb") as fh:
                pq.write_table(
                    tbl,
                    fh,
                    compression="zstd",
                    store_schema=True,
                    write_statistics=True,
                )
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, final)
            _fsync_dir(final.parent)
        except BaseException as exc:
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass
            for c in created:  # innermost first
                try:
                    c.rmdir()
                except OSError:
                    break
            if isinstance(exc, OSError):
                raise StoreError(f"{final}: write failed: {exc.strerror or exc}") from None
            raise

    # --------------------------------------------------------------------------- lineage
    @staticmethod
    def fingerprint(inputs: Mapping[str, Any]) -> str:
        """Stable hash of a job's inputs; see :func:`fingerprint`."""
        return fingerprint(inputs)

    def is_current(self, table: str, drive_id: str, fingerprint: str) -> bool:
        """Whether the drive's partition exists and was written from ``fingerprint``."""
        man = self.manifest(table, drive_id)
        return bool(man) and fingerprint is not None and man.get("fingerprint") == fingerprint

    # ---------------------------------------------------------------------------- errors
    def _error_path(self, stage: str, drive_id: str) -> Path:
        validate_stage(stage)
        validate_drive_id(drive_id)
        return (
            table_dir(self.root, "errors") / f"stage={stage}" / f"drive_id={drive_id}" / DATA_FILE
        )

    def record_error(self, stage: str, drive_id: str, reason: str) -> None:
        """Record (replace) the failure of ``stage`` for one drive in the ``errors`` table."""
        path = self._error_path(stage, drive_id)
        reason = " ".join(str(reason).split()) or "unknown error"
        df = pd.DataFrame(
            {
                "stage": [stage],
                "drive_id": [drive_id],
                "reason": [reason],
                "ts": pd.Series([pd.Timestamp.now(tz="UTC")]).astype("datetime64[us, UTC]"),
            }
        )
        tbl = conform("errors", _pandas_to_arrow(df, "errors"), where=f"errors/{stage}/{drive_id}")
        self._atomic_parquet(tbl, path)

    def clear_error(self, stage: str, drive_id: str) -> None:
        """Remove the recorded failure of ``stage`` for one drive (no-op when none)."""
        path = self._error_path(stage, drive_id)
        try:
            path.unlink()
        except FileNotFoundError:
            return
        for d in (path.parent, path.parent.parent):
            try:
                d.rmdir()
            except OSError:
                break

    def errors(self, stage: str | None = None) -> pd.DataFrame:
        """All recorded errors (optionally of one stage) as a DataFrame."""
        root = table_dir(self.root, "errors")
        files = sorted(root.glob(f"stage={validate_stage(stage) if stage else '*'}/*/{DATA_FILE}"))
        schema = load_schema("errors")
        if not files:
            return _to_pandas(schema.empty_table(), schema)
        tbl = pa.concat_tables([pq.read_table(f, schema=schema) for f in files])
        return _to_pandas(tbl, schema)


def _pandas_to_arrow(df: pd.DataFrame, where: str) -> pa.Table:
    """pandas -> Arrow without the pandas index; timestamps kept for :func:`conform`."""
    try:
        return pa.Table.from_pandas(df, preserve_index=False)
    except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
        raise StoreError(f"{where}: cannot convert to Arrow: {str(exc).splitlines()[0]}") from None


def _sorted(tbl: pa.Table, keys: list[str]) -> pa.Table:
    if tbl.num_rows < 2:
        return tbl
    idx = pc.sort_indices(tbl, sort_keys=[(k, "ascending") for k in keys])
    return tbl.take(idx)


def _to_pandas(tbl: pa.Table, schema: pa.Schema) -> pd.DataFrame:
    df = tbl.to_pandas()
    for field in schema:
        if field.name in df.columns and field.nullable and field.type in _NULLABLE_INT:
            df[field.name] = tbl.column(field.name).to_pandas(types_mapper=_NULLABLE_INT.get)
    if "drive_id" in df.columns:
        df["drive_id"] = df["drive_id"].astype(str)
    return df


#: A hidden temp file older than this (seconds) is left over from a killed job.
STALE_TEMP_S = 3600.0


def _remove_stale_temp(folder: Path) -> None:
    """Delete temp files a killed writer left in ``folder`` (older than STALE_TEMP_S)."""
    now = time.time()
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return
    for e in entries:
        if e.name.startswith(".") and e.name.endswith(".tmp"):
            try:
                if now - e.stat().st_mtime > STALE_TEMP_S:
                    os.unlink(e.path)
            except OSError:
                pass


def _atomic_text(text: str, final: Path) -> None:
    tmp = final.parent / f".{final.name}.{uuid.uuid4().hex}.tmp"
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, final)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
