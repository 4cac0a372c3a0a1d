"""Paths of the store and the rules that keep ids inside it.

Layout (see ``docs/store.md``)::

    STORE/
      gps/drive_id=<id>/part-0.parquet        + _manifest.json
      can/drive_id=<id>/part-0.parquet        + _manifest.json
      frames/drive_id=<id>/part-0.parquet     + _manifest.json
      matched/drive_id=<id>/part-0.parquet    + _manifest.json
      route/drive_id=<id>/part-0.parquet      + _manifest.json
      features/v2/drive_id=<id>/part-0.parquet + _manifest.json   (causal, the default)
      features/v2_offline/drive_id=<id>/part-0.parquet + _manifest.json   (offline)
      errors/stage=<stage>/drive_id=<id>/part-0.parquet

The sidecar ``_manifest.json`` is the footer's manifest plus ``content`` (SHA-256 and size
of the data file); a damaged partition is recorded under ``errors/stage=quarantine_<table>``.

A drive id is the drive's folder name. It must match :data:`DRIVE_ID_PATTERN` (letters,
digits, ``.``, ``_``, ``-``; starting with a letter or digit; no ``..``), so that no id can
name a path outside the store or the source folder (``../x``, ``/abs``, NUL, ``a/b``).
"""

from __future__ import annotations

import re
from pathlib import Path

from mapfeat.errors import InputError, StoreError

__all__ = [
    "DRIVE_ID_PATTERN",
    "FEATURES_VERSION",
    "FEATURE_VERSIONS",
    "DATA_FILE",
    "MANIFEST_FILE",
    "validate_drive_id",
    "validate_stage",
    "table_dir",
    "partition_dir",
    "table_glob",
]

#: Allowed drive ids: 1-128 characters, no path separators, no leading dot, no ``..``.
DRIVE_ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
_STAGE_PATTERN = re.compile(r"[a-z][a-z0-9_]{0,31}")

#: Current feature-set version: ``features`` lives under ``features/v<N>/``.
FEATURES_VERSION = 2
#: Feature versions mapfeat writes, by table name: ``features`` is the point-in-time
#: (causal) extraction, ``features_offline`` the one smoothed with the whole drive. Both
#: have the ``features`` schema. ``features/v1/`` (older stores) stays readable by path.
FEATURE_VERSIONS: dict[str, str] = {
    "features": f"v{FEATURES_VERSION}",
    "features_offline": f"v{FEATURES_VERSION}_offline",
}
#: Name of the one data file of a partition.
DATA_FILE = "part-0.parquet"
#: Name of a partition's manifest (leading ``_`` so Spark/pyarrow datasets skip it).
MANIFEST_FILE = "_manifest.json"


def validate_drive_id(drive_id: object) -> str:
    """Return ``drive_id`` if it is a safe drive id, else raise :class:`InputError`.

    Parameters
    ----------
    drive_id
        Candidate id (a string; anything else is rejected, so ``42`` never stands for
        ``"00000042"``).

    Returns
    -------
    str
        The id, unchanged.
    """
    if not isinstance(drive_id, str):
        raise InputError(f"drive id must be a string, got {type(drive_id).__name__} {drive_id!r}")
    if not DRIVE_ID_PATTERN.fullmatch(drive_id) or ".." in drive_id:
        raise InputError(
            f"invalid drive id {drive_id!r}: use 1-128 letters, digits, '.', '_' or '-', "
            "starting with a letter or digit, without '..'"
        )
    return drive_id


def validate_stage(stage: object) -> str:
    """Return ``stage`` if it is a valid stage name (``[a-z][a-z0-9_]*``)."""
    if not isinstance(stage, str) or not _STAGE_PATTERN.fullmatch(stage):
        raise InputError(f"invalid stage name {stage!r}: use lower-case letters, digits, '_'")
    return stage


def table_dir(root: Path, table: str) -> Path:
    """Folder holding the partitions of ``table`` (``features`` is versioned)."""
    from mapfeat.store.schemas import TABLES

    if table in FEATURE_VERSIONS:
        return root / "features" / FEATURE_VERSIONS[table]
    if table not in TABLES:
        raise StoreError(f"unknown table {table!r}; tables: {', '.join(TABLES)}")
    return root / table


def partition_dir(root: Path, table: str, drive_id: str) -> Path:
    """Folder ``<table>/drive_id=<id>`` of one drive (``errors`` takes ``stage=`` first)."""
    if table == "errors":
        raise StoreError("errors partitions are per stage: use Store.record_error")
    return table_dir(root, table) / f"drive_id={validate_drive_id(drive_id)}"


def table_glob(root: Path, table: str) -> str:
    """Glob of every data file of ``table`` (what the DuckDB views read)."""
    depth = "*/*/" if table == "errors" else "*/"
    return str(table_dir(root, table)) + "/" + depth + DATA_FILE
