"""A graph folder given as a local path or as a URI (``file:///…``, ``s3://…``).

``mapfeat graph`` writes ``edges.parquet``, ``nodes.parquet`` and ``meta.json``. Jobs
read them with :meth:`RoadGraph.load` and fingerprint them with :func:`graph_digest`;
both take a path or any URI that :func:`pyarrow.fs.FileSystem.from_uri` opens, so that
workers on other machines (a Ray cluster) can read the graph from an object store like
the store itself, without a shared file system.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from mapfeat.errors import InputError

__all__ = ["GRAPH_FILES", "is_uri", "check_graph_folder", "read_graph_file", "graph_digest"]

#: The files of a graph folder.
GRAPH_FILES = ("edges.parquet", "nodes.parquet", "meta.json")


def is_uri(path: object) -> bool:
    """Whether ``path`` is a URI (``scheme://…``) rather than a local path."""
    from mapfeat.store._remote import is_uri as _is_uri

    return _is_uri(path)


def _fs(uri: str):
    import pyarrow as pa
    import pyarrow.fs as pafs

    try:
        fs, base = pafs.FileSystem.from_uri(uri)
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise InputError(f"{uri}: not a graph folder URI pyarrow can open: {exc}") from None
    return fs, base.rstrip("/")


def check_graph_folder(path: str | os.PathLike) -> None:
    """Raise :class:`InputError` naming the folder unless it holds every graph file."""
    if is_uri(path):
        import pyarrow.fs as pafs

        fs, base = _fs(str(path))
        infos = fs.get_file_info([f"{base}/{f}" for f in GRAPH_FILES])
        for f, info in zip(GRAPH_FILES, infos, strict=True):
            if info.type != pafs.FileType.File:
                raise InputError(f"{path}: not a graph folder ({f} missing)")
        return
    root = Path(path)
    if not root.is_dir():
        raise InputError(f"{root}: graph folder not found")
    for f in GRAPH_FILES:
        if not (root / f).is_file():
            raise InputError(f"{root}: not a graph folder ({f} missing)")


def read_graph_file(path: str | os.PathLike, name: str) -> bytes:
    """The bytes of one file of a graph folder (local path or URI)."""
    try:
        if is_uri(path):
            fs, base = _fs(str(path))
            with fs.open_input_stream(f"{base}/{name}") as fh:
                return fh.read()
        return (Path(path) / name).read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read {name}: {exc}") from None


def graph_digest(path: str | os.PathLike) -> dict[str, str]:
    """SHA-256 of each graph file (the graph part of a drive's fingerprint).

    Parameters
    ----------
    path
        The graph folder (local path or URI).

    Returns
    -------
    dict
        File name to hex digest.

    Raises
    ------
    InputError
        If a graph file is missing or unreadable.
    """
    check_graph_folder(path)
    if not is_uri(path):
        from mapfeat.store import file_info

        return {f: file_info(Path(path) / f)["sha256"] for f in GRAPH_FILES}
    fs, base = _fs(str(path))
    out = {}
    for f in GRAPH_FILES:
        h = hashlib.sha256()
        try:
            with fs.open_input_stream(f"{base}/{f}") as fh:
                while block := fh.read(1 << 20):
                    h.update(block)
        except OSError as exc:
            raise InputError(f"{path}: cannot read {f}: {exc}") from None
        out[f] = h.hexdigest()
    return out
