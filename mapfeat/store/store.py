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

The root may also be a URI that pyarrow's filesystems understand (``file:///…``,
``s3://bucket/prefix``): then every read, listing and write goes through the
:mod:`pyarrow.fs` filesystem of :func:`pyarrow.fs.FileSystem.from_uri` (see
:mod:`mapfeat.store._remote` for how writes stay atomic on object stores), ``root`` and
:meth:`Store.path` are URI strings, and a local path keeps exactly the behaviour above.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import functools
import hashlib
import json
import os
import shutil
import socket
import time
import uuid
from collections.abc import Mapping
from pathlib import Path, PurePosixPath
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.fs as pafs
import pyarrow.parquet as pq

import mapfeat
from mapfeat.errors import SchemaError, StoreError
from mapfeat.store._remote import RemoteRoot, is_uri
from mapfeat.store.layout import (
    DATA_FILE,
    MANIFEST_FILE,
    partition_dir,
    table_dir,
    validate_drive_id,
    validate_stage,
)
from mapfeat.store.schemas import conform, load_schema, schema_version

__all__ = [
    "Store",
    "fingerprint",
    "file_info",
    "code_version",
    "MANIFEST_KEY",
    "CONTENT_KEY",
    "QUARANTINE_PREFIX",
]

#: Parquet footer key holding a partition's manifest (JSON).
MANIFEST_KEY = b"mapfeat.manifest"
#: Key of the sidecar manifest holding the data file's ``{"sha256", "size"}`` (the footer
#: cannot hold a hash of the file it is part of, so only the sidecar has it).
CONTENT_KEY = "content"
#: ``errors`` stage of a quarantined (damaged) partition: ``quarantine_<table>``.
QUARANTINE_PREFIX = "quarantine_"
#: Relative root: layout helpers applied to it give a partition's key inside the store.
_REL = PurePosixPath()

_SORT_KEYS: dict[str, list[str]] = {
    "gps": ["ts"],
    "can": ["ts"],
    "frames": ["ts", "camera"],
    "matched": ["ts"],
    "route": ["segment", "seq"],
    "features": ["ts"],
    "features_offline": ["ts"],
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
        Store directory, or a URI (``file:///…``, ``s3://bucket/prefix``).

    Attributes
    ----------
    root
        A :class:`~pathlib.Path` for a local store; the URI string for a URI.
    remote
        The :class:`~mapfeat.store._remote.RemoteRoot` of a URI store, else ``None``.

    Examples
    --------
    >>> store = Store("/tmp/store")                                   # doctest: +SKIP
    >>> fp = store.fingerprint({"gps": store.manifest("gps", "0042")["fingerprint"]})
    >>> if not store.is_current("matched", "0042", fp):              # doctest: +SKIP
    ...     store.write("matched", "0042", matched_df, {"fingerprint": fp})
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        #: The filesystem of a store given as a URI (``None`` for a local path).
        self.remote: RemoteRoot | None = None
        if is_uri(root):
            self.remote = RemoteRoot(str(root))
            self.root: Path | str = self.remote.uri
            if self.remote.kind("") == pafs.FileType.File:
                raise StoreError(f"{self.root}: store path exists and is not a directory")
            return
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise StoreError(f"{self.root}: store path exists and is not a directory")

    def __repr__(self) -> str:
        return f"Store({os.fspath(self.root)!r})"

    @property
    def uri(self) -> str:
        """The store root as a URI (``file:///abs/path`` for a local folder)."""
        if self.remote is not None:
            return self.remote.uri
        return Path(os.path.abspath(self.root)).as_uri()

    def exists(self) -> bool:
        """Whether the store root exists (a folder; for object stores, any key under it)."""
        if self.remote is not None:
            return self.remote.exists()
        return self.root.is_dir()

    # ----------------------------------------------------------------------------- paths
    def _key(self, table: str, drive_id: str) -> str:
        return (partition_dir(_REL, table, drive_id) / DATA_FILE).as_posix()

    def path(self, table: str, drive_id: str) -> Path | str:
        """Data file of one drive's partition (it may not exist yet).

        A :class:`~pathlib.Path` for a local store, a URI string for a store given as a URI.
        """
        if self.remote is not None:
            return self.remote.uri_of(self._key(table, drive_id))
        return partition_dir(self.root, table, drive_id) / DATA_FILE

    def sweep_temp(self, table: str, drive_id: str) -> None:
        """Clear what dead writers left in one drive's partition.

        A worker killed mid-write (out of memory, or a sibling whose death broke the
        process pool) leaves its hidden temp file; readers never see it, and the next
        write of the partition removes it. A worker killed between renaming the data
        file into place and writing the sidecar leaves the sidecar missing or describing
        the previous write; it is written again from the data file's footer (the
        authoritative copy) with the file's content hash, but only when the file reads
        back cleanly (page checksums), so that a damaged file is never blessed with a
        fresh hash. Batch jobs call this for every drive when all their workers are
        gone, so that a finished job leaves neither behind, even for a drive that was
        not written again (current, or failed).
        """
        key = self._key(table, drive_id)
        if self.remote is not None:
            self._remote._remove_stale_temp(str(PurePosixPath(key).parent))
        else:
            _remove_stale_temp(partition_dir(self.root, table, drive_id))
        try:
            raw = self._footer_manifest(table, drive_id)
        except (OSError, pa.ArrowException):
            return  # no data file (or not readable: readers will say so)
        if not raw:
            return
        side = self.sidecar(table, drive_id)
        if side is not None and CONTENT_KEY in side and _without_content(side) == json.loads(raw):
            return  # describes this write (whether the bytes still match is verify's job)
        try:
            data = self._read_bytes(table, drive_id)
            pq.read_table(pa.BufferReader(data), page_checksum_verification=True)
        except (OSError, pa.ArrowException):
            return  # damaged: leave it to verify / a rewrite, never hash it as good
        self._write_sidecar(table, drive_id, _sidecar_text(raw.decode(), data))

    def drive_ids(self, table: str) -> list[str]:
        """Drives that have a partition in ``table`` (sorted; strings, never ints).

        For ``errors``, the drives with at least one recorded error.
        """
        if self.remote is not None:
            key = table_dir(_REL, table).as_posix()
            depth = 2 if table == "errors" else 1
            ids = {
                PurePosixPath(k).parent.name[len("drive_id=") :]
                for k in self.remote.data_files(key, depth, DATA_FILE)
                if PurePosixPath(k).parent.name.startswith("drive_id=")
                and (depth == 1 or PurePosixPath(k).parent.parent.name.startswith("stage="))
            }
            return sorted(ids)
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
            Table name (one of ``mapfeat.store.TABLES``).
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
        if self.remote is not None:
            key = self._key(table, drive_id)
            if not self.remote.is_file(key):
                raise StoreError(f"{table}/drive_id={drive_id}: no such partition in {self.root}")
        elif not path.is_file():
            raise StoreError(f"{table}/drive_id={drive_id}: no such partition in {self.root}")
        try:
            if self.remote is not None:
                with self.remote.open_input(key) as fh:
                    tbl = pq.read_table(fh, columns=columns, page_checksum_verification=True)
            else:
                tbl = pq.read_table(path, columns=columns, page_checksum_verification=True)
        except (OSError, pa.ArrowException) as exc:
            raise StoreError(f"{path}: unreadable partition: {exc}") from None
        schema = load_schema(table)
        _check_version(path, table, tbl.schema)
        for field in schema:  # a file older than a newly added nullable column
            if field.name not in tbl.column_names and (columns is None or field.name in columns):
                tbl = tbl.append_column(field, pa.nulls(tbl.num_rows, type=field.type))
        return _to_pandas(tbl, schema)

    def manifest(self, table: str, drive_id: str) -> dict | None:
        """Manifest of one partition (from the Parquet footer), or ``None`` if absent."""
        try:
            raw = self._footer_manifest(table, drive_id)
        except FileNotFoundError:
            return None
        except (OSError, pa.ArrowException) as exc:
            path = self.path(table, drive_id)
            raise StoreError(f"{path}: unreadable partition: {exc}") from None
        return json.loads(raw) if raw else {}

    def sidecar(self, table: str, drive_id: str) -> dict | None:
        """The partition's ``_manifest.json``: the footer's manifest plus ``content``
        (``sha256`` and ``size`` of the data file); ``None`` when missing or unreadable."""
        try:
            if self.remote is not None:
                man = str(PurePosixPath(self._key(table, drive_id)).with_name(MANIFEST_FILE))
                with self.remote.open_input(man) as fh:
                    text = fh.read().decode()
            else:
                text = (partition_dir(self.root, table, drive_id) / MANIFEST_FILE).read_text()
            out = json.loads(text)
        except (OSError, UnicodeDecodeError, ValueError):
            return None
        return out if isinstance(out, dict) else None

    def _read_bytes(self, table: str, drive_id: str) -> bytes:
        if self.remote is not None:
            with self.remote.open_input(self._key(table, drive_id)) as fh:
                return fh.read()
        return Path(self.path(table, drive_id)).read_bytes()

    def _inspect(self, table: str, drive_id: str, deep: bool) -> tuple[str | None, str]:
        """``(problem or None, sha256 of the file)`` of an existing partition."""
        try:
            data = self._read_bytes(table, drive_id)
        except OSError as exc:
            return f"cannot read: {exc.strerror or exc}", ""
        digest = hashlib.sha256(data).hexdigest()
        try:
            meta = pq.read_metadata(pa.BufferReader(data))
            raw = (meta.schema.to_arrow_schema().metadata or {}).get(MANIFEST_KEY)
            footer = json.loads(raw) if raw else {}
        except (OSError, pa.ArrowException, ValueError) as exc:
            return f"unreadable footer: {_first_line(exc)}", digest
        if footer.get("rows") is not None and footer["rows"] != meta.num_rows:
            return f"{meta.num_rows} rows, its manifest says {footer['rows']}", digest
        side = self.sidecar(table, drive_id)
        hashed = side is not None and CONTENT_KEY in side and _without_content(side) == footer
        if hashed:
            want = side[CONTENT_KEY]
            if want.get("sha256") != digest or want.get("size") != len(data):
                return (
                    f"content hash mismatch (sha256 {digest[:12]}…, manifest says "
                    f"{str(want.get('sha256'))[:12]}…)",
                    digest,
                )
        if deep or not hashed:  # no trusted hash: decode every page against its CRC
            try:
                pq.read_table(pa.BufferReader(data), page_checksum_verification=True)
            except (OSError, pa.ArrowException) as exc:
                return f"bad data page: {_first_line(exc)}", digest
        return None, digest

    def check(self, table: str, drive_id: str, *, deep: bool = False) -> str | None:
        """What is wrong with one partition's data file, or ``None`` when it is whole.

        Parameters
        ----------
        table, drive_id
            The partition (it must exist).
        deep
            Also decode every page against its CRC-32 even when the sidecar holds a
            content hash (the default then only compares the file's SHA-256 with it).

        Returns
        -------
        str or None
            A one-line cause: unreadable footer (truncated), row count differing from
            the manifest, content hash mismatch, or a data page failing its checksum.
        """
        return self._inspect(table, drive_id, deep)[0]

    def input_fingerprint(self, table: str, drive_id: str) -> str | None:
        """What a derived partition records of this input partition (``None``: absent).

        The manifest's fingerprint; for a partition written without one (by another
        tool), ``content:sha256:<hex>`` of its bytes, so that any rewrite changes it.

        Raises
        ------
        StoreError
            The partition is damaged (see :meth:`check`): nothing may be derived from it.
        """
        try:
            man = self.manifest(table, drive_id)
        except StoreError as exc:
            raise StoreError(f"{table}/drive_id={drive_id}: damaged partition: {exc}") from None
        if man is None:
            return None
        problem, digest = self._inspect(table, drive_id, deep=False)
        if problem:
            raise StoreError(
                f"{table}/drive_id={drive_id}: damaged partition: {problem} "
                "(`mapfeat verify` lists it; `mapfeat ingest --force` rewrites inputs)"
            )
        return man.get("fingerprint") or f"content:sha256:{digest}"

    def stale_inputs(self, table: str, drive_id: str) -> list[str]:
        """Input tables of a derived partition that are gone, damaged or changed since it
        was written (its manifest's ``inputs`` that name a table, compared with
        :meth:`input_fingerprint`); empty when it is up to date with its inputs."""
        try:
            man = self.manifest(table, drive_id) or {}
        except StoreError:
            return []  # the partition itself is damaged: check() says so
        inputs = man.get("inputs")
        if not isinstance(inputs, dict):
            return []
        out = []
        for up, recorded in sorted(inputs.items()):
            if up not in _SORT_KEYS or up == "errors" or recorded is None:
                continue  # not a table, or not read (e.g. CAN without odometry)
            try:
                now = self.input_fingerprint(up, drive_id)
            except StoreError:
                out.append(f"{up} (damaged)")
                continue
            if now is None:
                out.append(f"{up} (gone)")
            elif now != recorded:
                out.append(f"{up} (changed)")
        return out

    def remove(self, table: str, drive_id: str) -> bool:
        """Delete one drive's partition of ``table`` (data file first, so readers see
        the drive gone at once); ``True`` when there was one."""
        key = self._key(table, drive_id)
        if self.remote is not None:
            had = self._remote.delete(key)
            self._remote.delete(str(PurePosixPath(key).with_name(MANIFEST_FILE)))
            self._remote.rmdir_if_empty(str(PurePosixPath(key).parent))
            return had
        pdir = partition_dir(self.root, table, drive_id)
        try:
            (pdir / DATA_FILE).unlink()
            had = True
        except FileNotFoundError:
            had = False
        shutil.rmtree(pdir, ignore_errors=True)
        return had

    def quarantine(self, table: str, drive_id: str, reason: str) -> None:
        """Record a damaged partition in ``errors`` (stage ``quarantine_<table>``): the
        views leave it out until it is written again (which lifts the quarantine)."""
        self.record_error(QUARANTINE_PREFIX + table, drive_id, reason)

    def quarantined(self) -> dict[tuple[str, str], str]:
        """Quarantined partitions: ``{(table, drive_id): reason}``."""
        errs = self.errors()
        out = {}
        for stage, drive, reason in zip(
            errs["stage"], errs["drive_id"], errs["reason"], strict=True
        ):
            if stage.startswith(QUARANTINE_PREFIX):
                out[(stage[len(QUARANTINE_PREFIX) :], drive)] = reason
        return out

    def _footer_manifest(self, table: str, drive_id: str) -> bytes | None:
        """The manifest text in the data file's footer (``None``: none there); raises
        ``FileNotFoundError`` without a data file."""
        if self.remote is not None:
            meta = self._remote_schema(self._key(table, drive_id)).metadata or {}
        else:
            meta = pq.read_schema(self.path(table, drive_id)).metadata or {}
        return meta.get(MANIFEST_KEY)

    def _write_sidecar(self, table: str, drive_id: str, text: str) -> None:
        """Write the partition's ``_manifest.json`` (atomically)."""
        if self.remote is not None:
            man = str(PurePosixPath(self._key(table, drive_id)).with_name(MANIFEST_FILE))
            self._remote.write_atomic(man, lambda out: out.write(text.encode()))
        else:
            _atomic_text(text, partition_dir(self.root, table, drive_id) / MANIFEST_FILE)

    def _remote_schema(self, key: str) -> pa.Schema:
        assert self.remote is not None
        try:
            fh = self.remote.open_input(key)
        except FileNotFoundError:
            raise
        except OSError:
            if self.remote.kind(key) == pafs.FileType.NotFound:
                raise FileNotFoundError(key) from None
            raise
        with fh:
            return pq.read_schema(fh)

    # ----------------------------------------------------------------------------- write
    def write(
        self,
        table: str,
        drive_id: str,
        df: pd.DataFrame | pa.Table,
        manifest: Mapping[str, Any] | None = None,
    ) -> Path | str:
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
        pathlib.Path or str
            The written data file (a URI string for a store given as a URI).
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
            # pairs the sidecar with exactly this file (two writes in one second differ)
            write_id=uuid.uuid4().hex,
        )
        full.setdefault("fingerprint", None)
        try:
            text = json.dumps(full, sort_keys=True, default=_json_default, indent=1)
        except (TypeError, ValueError) as exc:
            raise StoreError(f"{where}: manifest is not JSON-serialisable: {exc}") from None
        tbl = tbl.replace_schema_metadata({**tbl.schema.metadata, MANIFEST_KEY: text})
        try:
            data = _parquet_bytes(tbl)
        except OSError as exc:
            raise StoreError(f"{where}: write failed: {exc.strerror or exc}") from None
        if self.remote is not None:
            key = self._key(table, drive_id)
            self._remote.write_atomic(key, lambda out: out.write(data))
            final = self.remote.uri_of(key)
        else:
            final = partition_dir(self.root, table, drive_id) / DATA_FILE
            self._atomic_parquet(data, final)
        try:
            self._write_sidecar(table, drive_id, _sidecar_text(text, data))
        except (OSError, StoreError):
            pass  # the footer is authoritative; without a sidecar, verify reads the pages
        self.clear_error(QUARANTINE_PREFIX + table, drive_id)  # a fresh write is whole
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

    def _atomic_parquet(self, data: bytes, final: Path) -> None:
        """Write ``data`` to ``final`` via a hidden temp file; undo created dirs on failure."""
        created: list[Path] = []
        d = final.parent
        while not d.exists():
            created.append(d)
            d = d.parent
        tmp = final.parent / _temp_name(final)
        if not created:
            _remove_stale_temp(final.parent)
        try:
            final.parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, "wb") as fh:
                fh.write(data)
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
        """Whether the drive's partition exists, was written from ``fingerprint`` and is
        whole (:meth:`check`): a damaged partition is never current, so the job that
        wrote it writes it again."""
        try:
            man = self.manifest(table, drive_id)
        except StoreError:
            return False  # unreadable (truncated): rewrite it
        if not (man and fingerprint is not None and man.get("fingerprint") == fingerprint):
            return False
        return self.check(table, drive_id) is None

    # ---------------------------------------------------------------------------- errors
    def _error_path(self, stage: str, drive_id: str, root: Path | None = None) -> Path:
        validate_stage(stage)
        validate_drive_id(drive_id)
        base = self.root if root is None else root
        return table_dir(base, "errors") / f"stage={stage}" / f"drive_id={drive_id}" / DATA_FILE

    @property
    def _remote(self) -> RemoteRoot:
        assert self.remote is not None
        return self.remote

    def record_error(self, stage: str, drive_id: str, reason: str) -> None:
        """Record (replace) the failure of ``stage`` for one drive in the ``errors`` table."""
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
        if self.remote is not None:
            key = self._error_path(stage, drive_id, _REL).as_posix()
            data = _parquet_bytes(tbl)
            self._remote.write_atomic(key, lambda out: out.write(data))
            return
        self._atomic_parquet(_parquet_bytes(tbl), self._error_path(stage, drive_id))

    def clear_error(self, stage: str, drive_id: str) -> None:
        """Remove the recorded failure of ``stage`` for one drive (no-op when none)."""
        if self.remote is not None:
            key = self._error_path(stage, drive_id, _REL)
            if self._remote.delete(key.as_posix()):
                for d in (key.parent, key.parent.parent):
                    if not self._remote.rmdir_if_empty(d.as_posix()):
                        break
            return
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
        schema = load_schema("errors")
        if self.remote is not None:
            want = f"stage={validate_stage(stage)}" if stage else None
            tbls = []
            for key in self._remote.data_files(table_dir(_REL, "errors").as_posix(), 2, DATA_FILE):
                parts = PurePosixPath(key).parts
                if not parts[-3].startswith("stage=") or (want and parts[-3] != want):
                    continue
                try:
                    with self._remote.open_input(key) as fh:
                        tbls.append(pq.read_table(fh, schema=schema))
                except (OSError, pa.ArrowException):
                    continue  # a damaged error record must not hide the others
            if not tbls:
                return _to_pandas(schema.empty_table(), schema)
            return _to_pandas(pa.concat_tables(tbls), schema)
        root = table_dir(self.root, "errors")
        files = sorted(root.glob(f"stage={validate_stage(stage) if stage else '*'}/*/{DATA_FILE}"))
        if not files:
            return _to_pandas(schema.empty_table(), schema)
        tbls = []
        for f in files:
            try:
                tbls.append(pq.read_table(f, schema=schema))
            except (OSError, pa.ArrowException):
                continue  # a damaged error record must not hide the others
        if not tbls:
            return _to_pandas(schema.empty_table(), schema)
        return _to_pandas(pa.concat_tables(tbls), schema)


def _parquet_bytes(tbl: pa.Table) -> bytes:
    """The Parquet file of ``tbl``: zstd, statistics, and a CRC-32 on every page, so that
    a flipped bit in a data page fails :meth:`Store.read` (pyarrow checks them; DuckDB
    does not, which is why ``mapfeat verify`` quarantines what it finds)."""
    buf = pa.BufferOutputStream()
    pq.write_table(
        tbl,
        buf,
        compression="zstd",
        store_schema=True,
        write_statistics=True,
        write_page_checksum=True,
    )
    return buf.getvalue().to_pybytes()


def _first_line(exc: BaseException) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


def _content(data: bytes) -> dict:
    return {"sha256": hashlib.sha256(data).hexdigest(), "size": len(data)}


def _sidecar_text(footer_text: str, data: bytes) -> str:
    """The sidecar: the footer's manifest plus the data file's content hash."""
    man = json.loads(footer_text)
    man[CONTENT_KEY] = _content(data)
    return json.dumps(man, sort_keys=True, indent=1) + "\n"


def _without_content(man: dict) -> dict:
    return {k: v for k, v in man.items() if k != CONTENT_KEY}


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


_HOST = socket.gethostname().replace(".", "_")


def _temp_name(final: Path) -> str:
    """Hidden temp file name for ``final`` that says which process on which host writes it."""
    return f".{final.name}.{_HOST}.{os.getpid()}.{uuid.uuid4().hex}.tmp"


def _writer_gone(name: str) -> bool:
    """True when a temp file's writer ran on this host and that process no longer exists."""
    parts = name.split(".")
    # .<file name with dots>.<host>.<pid>.<uuid>.tmp
    if len(parts) < 6 or parts[-4] != _HOST or not parts[-3].isdigit():
        return False
    pid = int(parts[-3])
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, owned by someone else
        return False
    return False


def _remove_stale_temp(folder: Path) -> None:
    """Delete temp files a killed writer left in ``folder``: those of a dead process on
    this host, and any older than STALE_TEMP_S (another host's, or an old naming)."""
    now = time.time()
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return
    for e in entries:
        if e.name.startswith(".") and e.name.endswith(".tmp"):
            try:
                if _writer_gone(e.name) or now - e.stat().st_mtime > STALE_TEMP_S:
                    os.unlink(e.path)
            except OSError:
                pass


def _atomic_text(text: str, final: Path) -> None:
    tmp = final.parent / _temp_name(final)
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, final)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _check_version(path, table: str, file_schema: pa.Schema) -> None:
    """Refuse a partition written by a newer schema version than this mapfeat knows."""
    raw = (file_schema.metadata or {}).get(b"mapfeat.schema_version")
    if raw is None:
        return
    found, known = int(raw), schema_version(table)
    if found > known:
        raise SchemaError(
            f"{path}: written by schema {table} v{found}, this mapfeat reads up to v{known}: "
            "upgrade mapfeat"
        )
