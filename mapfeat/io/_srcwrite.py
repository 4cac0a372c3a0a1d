"""Write one drive folder of the ingest layout, all or nothing (what importers produce)."""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Mapping
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from mapfeat.errors import InputError
from mapfeat.store.layout import validate_drive_id

__all__ = ["write_drive"]


def write_drive(
    out: str | os.PathLike[str],
    drive_id: str,
    tables: Mapping[str, pd.DataFrame | pa.Table],
    *,
    force: bool = False,
) -> Path:
    """Write ``OUT/drives/<drive_id>/<name>.parquet`` for every table, atomically.

    The files go to a hidden sibling folder first (``ingest`` skips hidden folders), which
    is renamed into place when all are written; an existing drive folder is replaced only
    with ``force`` (it is moved aside first, then removed).

    Parameters
    ----------
    out
        The source folder (created if absent).
    drive_id
        A safe drive id (see :func:`mapfeat.io.safe_drive_id`).
    tables
        File name (without ``.parquet``, e.g. ``"gps"``, ``"reference/drive360"``) to rows.
    force
        Replace an existing drive folder.

    Returns
    -------
    pathlib.Path
        The drive folder.

    Raises
    ------
    InputError
        The drive exists (without ``force``), the id is unsafe, or a write failed.
    """
    validate_drive_id(drive_id)
    drives = Path(out) / "drives"
    final = drives / drive_id
    if final.exists() and not force:
        raise InputError(f"{final}: drive folder exists (use --force to replace it)")
    tmp = drives / f".{drive_id}.{uuid.uuid4().hex[:8]}.tmp"
    try:
        tmp.mkdir(parents=True)
        for name, df in tables.items():
            path = tmp / f"{name}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            tbl = df if isinstance(df, pa.Table) else pa.Table.from_pandas(df, preserve_index=False)
            pq.write_table(tbl, path, compression="zstd")
        old = None
        if final.exists():
            old = drives / f".{drive_id}.{uuid.uuid4().hex[:8]}.old"
            os.replace(final, old)
        os.replace(tmp, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise InputError(f"{final}: write failed: {exc.strerror or exc}") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final
