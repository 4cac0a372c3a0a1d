"""The Parquet feature store (docs/store.md): layout, schemas, atomic writes, manifests, views.

Public API: :class:`Store` (per-drive partitions), :func:`open_store` (DuckDB views) and
:func:`ingest` (drive logs of the ingest layout into the store). See ``docs/store.md``.
"""

from __future__ import annotations

from mapfeat.store.ingest import IngestConfig, ingest
from mapfeat.store.layout import FEATURES_VERSION, validate_drive_id
from mapfeat.store.schemas import TABLES, conform, load_schema
from mapfeat.store.store import Store, code_version, file_info, fingerprint
from mapfeat.store.views import SCENARIOS, VIEWS, open_store

__all__ = [
    "Store",
    "open_store",
    "ingest",
    "IngestConfig",
    "fingerprint",
    "file_info",
    "code_version",
    "load_schema",
    "conform",
    "validate_drive_id",
    "TABLES",
    "VIEWS",
    "SCENARIOS",
    "FEATURES_VERSION",
]
