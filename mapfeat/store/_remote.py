"""A store rooted at a URI (``file:///…``, ``s3://…``): every read and write goes through
the :mod:`pyarrow.fs` filesystem that :func:`pyarrow.fs.FileSystem.from_uri` returns.

Keys are ``/``-separated paths relative to the store root (``gps/drive_id=7/part-0.parquet``).

Writes:

- on a filesystem with an atomic rename (``file://``, HDFS) a file is written to a hidden
  temporary name ``.<name>.<uuid>.tmp`` in its folder, then moved over the final name;
- on an object store (S3, GCS, Azure) there is no atomic rename (a move is a copy then a
  delete), but an object becomes visible only once its upload completes. The file is
  therefore serialised completely in memory first, then uploaded to its final key in one
  call: a killed writer leaves the old object (an unfinished multipart upload is invisible;
  a bucket lifecycle rule "abort incomplete multipart uploads" removes its parts).

Readers only ever look at ``part-0.parquet`` keys, so any ``*.tmp`` key is invisible.
"""

from __future__ import annotations

import os
import re
import time
import uuid
from collections.abc import Callable
from pathlib import PurePosixPath

import pyarrow as pa
import pyarrow.fs as pafs

from mapfeat.errors import StoreError

__all__ = ["is_uri", "RemoteRoot", "OBJECT_STORES"]

_URI = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*://")
#: pyarrow filesystem type names without an atomic rename.
OBJECT_STORES = frozenset({"s3", "gcs", "abfs"})


def is_uri(root: object) -> bool:
    """Whether ``root`` is a URI (``scheme://…``) rather than a local path."""
    return isinstance(root, str) and bool(_URI.match(root))


class RemoteRoot:
    """The filesystem, base path and URI of a store given as a URI."""

    def __init__(self, uri: str) -> None:
        try:
            fs, base = pafs.FileSystem.from_uri(uri)
        except (pa.ArrowException, OSError, ValueError) as exc:
            raise StoreError(f"{uri}: not a store URI pyarrow can open: {exc}") from None
        self.fs: pafs.FileSystem = fs
        self.scheme = uri.split("://", 1)[0].lower()
        self.base = base.rstrip("/") or "/"
        path_uri, _, query = uri.partition("?")
        self._path_uri = path_uri.rstrip("/")
        self._query = f"?{query}" if query else ""
        #: The root URI as given (its query, e.g. ``?region=...``, kept for worker processes).
        self.uri = self._path_uri + self._query
        self.is_local = isinstance(fs, pafs.LocalFileSystem)
        self.atomic_rename = fs.type_name not in OBJECT_STORES

    def __reduce__(self):  # picklable for worker processes
        return (RemoteRoot, (self.uri,))

    # --------------------------------------------------------------------------- naming
    def full(self, key: str) -> str:
        """Path of ``key`` inside the filesystem (what ``self.fs`` methods take)."""
        return f"{self.base.rstrip('/')}/{key}" if key else self.base

    def uri_of(self, key: str) -> str:
        """URI of ``key`` (what users and manifests see)."""
        return f"{self._path_uri}/{key}{self._query}" if key else self.uri

    def engine_path(self, key: str) -> str:
        """What DuckDB reads: a local path for ``file://``, else ``scheme://bucket/...``."""
        if self.is_local:
            return self.full(key)
        scheme = "s3" if self.fs.type_name == "s3" else self.scheme
        return f"{scheme}://{self.full(key).lstrip('/')}"

    # ---------------------------------------------------------------------------- query
    def kind(self, key: str) -> pafs.FileType:
        try:
            return self.fs.get_file_info(self.full(key)).type
        except OSError as exc:
            raise StoreError(f"{self.uri_of(key)}: cannot stat: {exc}") from None

    def is_file(self, key: str) -> bool:
        return self.kind(key) == pafs.FileType.File

    def exists(self) -> bool:
        return self.kind("") != pafs.FileType.NotFound

    def files(self, key: str) -> list[str]:
        """Keys of every file under ``key`` (recursive; empty when it does not exist)."""
        sel = pafs.FileSelector(self.full(key), allow_not_found=True, recursive=True)
        try:
            infos = self.fs.get_file_info(sel)
        except OSError as exc:
            raise StoreError(f"{self.uri_of(key)}: cannot list: {exc}") from None
        base = self.base.rstrip("/") + "/"
        out = []
        for info in infos:
            if info.type == pafs.FileType.File and info.path.startswith(base):
                out.append(info.path[len(base) :])
        return sorted(out)

    def data_files(self, key: str, depth: int, name: str) -> list[str]:
        """Keys ``key/<d1>/.../<d_depth>/name`` (the partition files of a table)."""
        want = len(PurePosixPath(key).parts) + depth + 1
        return [
            k
            for k in self.files(key)
            if PurePosixPath(k).name == name
            and len(PurePosixPath(k).parts) == want
            and not any(p.startswith(".") for p in PurePosixPath(k).parts)
        ]

    def open_input(self, key: str):
        return self.fs.open_input_file(self.full(key))

    # ---------------------------------------------------------------------------- write
    def write_atomic(self, key: str, write: Callable[[object], None]) -> None:
        """Write ``key`` so that readers see the old file or the complete new one.

        ``write(sink)`` writes the content to a pyarrow output stream.
        """
        parent = str(PurePosixPath(key).parent)
        parent = "" if parent == "." else parent
        name = PurePosixPath(key).name
        if not self.atomic_rename:
            try:
                buf = pa.BufferOutputStream()
                write(buf)
                data = buf.getvalue()
                if self.is_local:  # only when tests simulate an object store on local disk
                    self.fs.create_dir(self.full(parent), recursive=True)
                with self.fs.open_output_stream(self.full(key)) as out:
                    out.write(data)
            except OSError as exc:
                raise StoreError(f"{self.uri_of(key)}: write failed: {exc}") from None
            return
        created = self._missing_dirs(parent)
        if not created:
            self._remove_stale_temp(parent)
        tmp = f"{parent}/.{name}.{uuid.uuid4().hex}.tmp" if parent else f".{name}.tmp"
        try:
            if created:
                self.fs.create_dir(self.full(parent), recursive=True)
            with self.fs.open_output_stream(self.full(tmp)) as out:
                write(out)
            self.fs.move(self.full(tmp), self.full(key))
        except BaseException as exc:
            try:
                self.fs.delete_file(self.full(tmp))
            except OSError:
                pass
            for d in created:  # innermost first
                if not self.rmdir_if_empty(d):
                    break
            if isinstance(exc, OSError):
                raise StoreError(f"{self.uri_of(key)}: write failed: {exc}") from None
            raise

    def _missing_dirs(self, key: str) -> list[str]:
        """Folders above and at ``key`` that do not exist yet (innermost first)."""
        if not self.atomic_rename:
            return []
        out = []
        p = PurePosixPath(key) if key else None
        while (
            p is not None
            and str(p) not in ("", ".")
            and self.kind(str(p)) == pafs.FileType.NotFound
        ):
            out.append(str(p))
            p = p.parent
        if p is not None and str(p) == "." and not self.exists():
            out.append("")
        return out

    def delete(self, key: str) -> bool:
        """Delete the file ``key``; False when it did not exist."""
        try:
            self.fs.delete_file(self.full(key))
        except FileNotFoundError:
            return False
        except OSError as exc:
            if self.kind(key) == pafs.FileType.NotFound:
                return False
            raise StoreError(f"{self.uri_of(key)}: cannot delete: {exc}") from None
        return True

    def rmdir_if_empty(self, key: str) -> bool:
        """Remove the folder ``key`` if it is empty (object stores have no folders)."""
        if not self.atomic_rename:
            return True
        if self.is_local:
            try:
                os.rmdir(self.full(key))
            except OSError:
                return False
            return True
        sel = pafs.FileSelector(self.full(key), allow_not_found=True)
        try:
            if self.fs.get_file_info(sel):
                return False
            self.fs.delete_dir(self.full(key))
        except OSError:
            return False
        return True

    def _remove_stale_temp(self, key: str, stale_s: float = 3600.0) -> None:
        """Delete temp files a killed writer left in folder ``key`` (older than an hour)."""
        sel = pafs.FileSelector(self.full(key), allow_not_found=True)
        try:
            infos = self.fs.get_file_info(sel)
        except OSError:
            return
        now = time.time()
        for info in infos:
            if info.base_name.startswith(".") and info.base_name.endswith(".tmp"):
                mtime = info.mtime.timestamp() if info.mtime is not None else now
                if now - mtime > stale_s:
                    try:
                        self.fs.delete_file(info.path)
                    except OSError:
                        pass
