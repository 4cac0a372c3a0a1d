"""``ingest``: copy drive logs of the ingest layout (docs/store.md) into the store, validated.

Source layout: ``SRC/drives/<drive_id>/`` with

- GPS (required): ``gps.parquet``, ``gps.csv`` or one ``*.gpx``;
- CAN (optional): ``can.parquet`` or ``can.csv``;
- frames (optional): a ``frames/`` folder or ``frames.parquet``.

Each table of a drive is written when its fingerprint (the SHA-256 of its input files, the
validation parameters and the schema version) differs from the one recorded in the
partition's manifest, or with ``force=True``; otherwise nothing is written. A drive whose
logs cannot be used (no GPS file, an unreadable file, no valid row, an unsafe id) is
recorded in the ``errors`` table (stage ``ingest``) with its reason, its old partitions (if
any) are left as they were, and the other drives go on. A drive that ingests cleanly has its
``ingest`` error cleared.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mapfeat._codehash import stage_code
from mapfeat.errors import DriveLogError, InputError, StoreError
from mapfeat.store.layout import validate_drive_id
from mapfeat.store.schemas import schema_version
from mapfeat.store.store import Store, file_info, fingerprint

__all__ = ["ingest", "IngestConfig", "find_drive_logs", "INGEST_TABLES", "STAGE"]

#: Tables ingest writes, in order.
INGEST_TABLES: tuple[str, ...] = ("gps", "can", "frames")
#: Stage name in the ``errors`` table.
STAGE = "ingest"


@dataclasses.dataclass(frozen=True)
class IngestConfig:
    """Parameters of an ingest run (travels to worker processes).

    Parameters
    ----------
    src
        Source folder holding ``drives/<drive_id>/``.
    store
        Store folder.
    force
        Rewrite every table even when its inputs did not change.
    tz
        IANA zone of log times without a UTC offset (``None``: they are UTC).
    """

    src: str
    store: str
    force: bool = False
    tz: str | None = None


def _validation_params() -> dict[str, Any]:
    from mapfeat.io import EPOCH_MAX_S, SPEED_RANGE_KMH, STEERING_RANGE_DEG

    return {
        "reader": "mapfeat.io/1",
        "speed_range_kmh": list(SPEED_RANGE_KMH),
        "steering_range_deg": list(STEERING_RANGE_DEG),
        "epoch_max_s": EPOCH_MAX_S,
    }


def find_drive_logs(drive_dir: Path) -> dict[str, Path]:
    """The log files of one drive folder: ``{"gps": path, "can": path, "frames": path}``.

    Parameters
    ----------
    drive_dir
        ``SRC/drives/<drive_id>``.

    Returns
    -------
    dict
        ``gps`` always; ``can`` and ``frames`` when present.

    Raises
    ------
    DriveLogError
        No GPS file, or more than one candidate for a log.
    """

    def pick(kind: str, names: list[Path], required: bool) -> Path | None:
        found = [p for p in names if p.exists()]
        if len(found) > 1:
            shown = ", ".join(p.name for p in found)
            raise DriveLogError(f"{drive_dir}: several {kind} logs ({shown}); keep one")
        if not found and required:
            raise DriveLogError(f"{drive_dir}: no GPS log (gps.csv, gps.parquet or *.gpx)")
        return found[0] if found else None

    if not drive_dir.is_dir():
        raise DriveLogError(f"{drive_dir}: not a drive folder")
    gpx = sorted(p for p in drive_dir.glob("*.gpx") if p.is_file())
    gpx += sorted(p for p in drive_dir.glob("*.GPX") if p.is_file())
    out: dict[str, Path] = {}
    out["gps"] = pick("GPS", [drive_dir / "gps.parquet", drive_dir / "gps.csv", *gpx], True)
    can = pick("CAN", [drive_dir / "can.parquet", drive_dir / "can.csv"], False)
    if can is not None:
        out["can"] = can
    frames = pick("frames", [drive_dir / "frames", drive_dir / "frames.parquet"], False)
    if frames is not None:
        out["frames"] = frames
    return out


def _input_files(path: Path) -> list[Path]:
    if path.is_dir():
        return sorted(p for p in path.rglob("*") if p.is_file() and not p.name.startswith("."))
    return [path]


def _inputs(paths: list[Path], base: Path, previous: Mapping[str, Any] | None) -> list[dict]:
    """Lineage of the input files, reusing recorded hashes where size and mtime match."""
    known: dict[str, dict] = {}
    for rec in (previous or {}).get("inputs", []) or []:
        if isinstance(rec, dict) and "path" in rec:
            known[rec["path"]] = rec
    out = []
    for p in paths:
        rel = os.path.relpath(p, base)
        st = p.stat()
        old = known.get(rel)
        if old and old.get("size") == st.st_size and old.get("mtime_ns") == st.st_mtime_ns:
            rec = {"path": rel, "size": st.st_size, "sha256": old["sha256"]}
        else:
            rec = file_info(p, base=base)
        rec["mtime_ns"] = st.st_mtime_ns
        out.append(rec)
    return out


def _fingerprint(table: str, inputs: list[dict], params: dict) -> str:
    return fingerprint(
        {
            "stage": STAGE,
            "table": table,
            "schema_version": schema_version(table),
            "inputs": [(r["path"], r["size"], r["sha256"]) for r in inputs],
            "params": params,
            "code": stage_code("ingest"),
        }
    )


def _make_state(cfg: IngestConfig) -> tuple[IngestConfig, Store, dict]:
    return cfg, Store(cfg.store), {**_validation_params(), "tz": cfg.tz}


def _ingest_drive(state: tuple[IngestConfig, Store, dict], drive_id: str) -> dict:
    """Ingest one drive (engine task). Raises on an unusable drive."""
    from mapfeat.io import notes, read_can, read_frames, read_gps
    from mapfeat.io.reference import plan_references, write_references

    cfg, store, params = state
    validate_drive_id(drive_id)
    src = Path(cfg.src)
    drive_dir = src / "drives" / drive_id
    logs = find_drive_logs(drive_dir)
    readers = {"gps": read_gps, "can": read_can, "frames": read_frames}
    params_hash = fingerprint(params)
    todo: dict[str, tuple[str, list[dict]]] = {}
    for table, path in logs.items():
        inputs = _inputs(_input_files(path), src, _previous(store, table, drive_id))
        fp = _fingerprint(table, inputs, params)
        if cfg.force or not store.is_current(table, drive_id, fp):
            todo[table] = (fp, inputs)
    # reference features (drive folder's reference/<name>.parquet -> features/<name>/)
    refs = plan_references(store, drive_dir, drive_id, cfg.force)
    if not todo and not refs:
        return {"drive_id": drive_id, "status": "skipped", "written": [], "rows": {}}
    # Read and validate everything first, so a bad log writes nothing for this drive.
    data = {}
    for table in todo:
        data[table] = readers[table](logs[table], tz=cfg.tz)
    rejected = _reject_bad_frames(data, todo, drive_id)
    rows, counts_all = {}, {}
    for table, (fp, inputs) in todo.items():
        df, counts = data[table]
        manifest = {
            "fingerprint": fp,
            "stage": STAGE,
            "source": os.path.relpath(logs[table], src),
            "inputs": inputs,
            "params": params,
            "params_hash": params_hash,
            "graph": None,
            "counts": counts,
        }
        store.write(table, drive_id, df, manifest)
        rows[table] = len(df)
        counts_all[table] = counts
    ref_rows = write_references(store, refs)
    rows.update(ref_rows)
    where = {t: os.path.relpath(logs[t], drive_dir) for t in todo}
    return {
        "drive_id": drive_id,
        "status": "ok",
        "written": [*todo, *ref_rows],
        "rows": rows,
        "counts": counts_all,
        # what the readers assumed (epoch unit, zone, synthesized times), for the CLI
        "notes": [n for t in todo for n in notes(counts_all[t], where[t], cfg.tz)],
        "rejected": rejected,
    }


def _previous(store: Store, table: str, drive_id: str) -> dict | None:
    """The partition's manifest; ``None`` when absent or unreadable (a truncated file is
    written again from the source, never a reason the drive fails)."""
    try:
        return store.manifest(table, drive_id)
    except StoreError:
        return None


def _reject_bad_frames(data: dict, todo: dict, drive_id: str) -> dict[str, str]:
    """Leave out the frames of a drive whose images are unusable (a decompression bomb,
    a truncated or broken file): ``{"frames": reason}``; the other logs are written."""
    from mapfeat.store.verify import check_frame_images

    if "frames" not in data:
        return {}
    try:
        check_frame_images(data["frames"][0], f"drive {drive_id}: frames")
    except DriveLogError as exc:
        del data["frames"], todo["frames"]
        return {"frames": str(exc)}
    return {}


def list_drives(src: Path) -> list[str]:
    """Names of the drive folders under ``SRC/drives`` (sorted; hidden entries skipped)."""
    drives = src / "drives"
    if not drives.is_dir():
        raise InputError(f"{src}: no drives/ folder (expected {drives}/<drive_id>/gps.csv ...)")
    return sorted(e.name for e in os.scandir(drives) if e.is_dir() and not e.name.startswith("."))


def ingest(
    src: str | os.PathLike[str],
    store: str | os.PathLike[str] | Store,
    force: bool = False,
    *,
    drives: list[str] | None = None,
    workers: int | None = None,
    engine: str = "local",
    tz: str | None = None,
) -> list[dict]:
    """Ingest every drive of ``SRC/drives/`` into the store.

    Parameters
    ----------
    src
        Source folder (the ingest layout, docs/store.md).
    store
        Store folder or :class:`Store`.
    force
        Rewrite tables whose inputs did not change.
    drives
        Only these drive ids (default: every folder under ``SRC/drives``).
    workers
        Worker processes (default: the core count; 1 runs in-process).
    engine
        ``"local"`` or ``"ray"`` (see :func:`mapfeat.engine.run_drives`).
    tz
        IANA zone of log times without a UTC offset, e.g. ``"Europe/Zurich"`` (default:
        such times are UTC, and each drive's ``notes`` say so).

    Returns
    -------
    list of dict
        One row per drive: ``drive_id``, ``status`` (``"ok"``, ``"skipped"`` or
        ``"error"``), ``written`` (tables written), ``rows`` (rows per written table),
        ``counts`` (what the readers dropped/repaired), ``notes`` (one line per assumption
        a reader made: epoch unit, time zone, synthesized times, absent images) and, for
        errors, ``reason`` (an unsafe drive id comes with a suggested safe one).
    """
    from mapfeat.engine import run_drives
    from mapfeat.io import check_tz

    srcp = Path(src)
    if not srcp.is_dir():
        raise InputError(f"{srcp}: source folder not found")
    st = store if isinstance(store, Store) else Store(store)
    ids = list_drives(srcp) if drives is None else list(drives)
    bad_ids: list[dict] = []
    good: list[str] = []
    for d in ids:
        try:
            good.append(validate_drive_id(d))
        except InputError as exc:
            from mapfeat.io import safe_drive_id

            reason = f"{exc}; rename the folder, e.g. to {safe_drive_id(str(d))!r}"
            bad_ids.append({"drive_id": d, "status": "error", "reason": reason})
    cfg = IngestConfig(
        src=os.fspath(srcp), store=os.fspath(st.root), force=bool(force), tz=check_tz(tz)
    )
    rows = run_drives(
        _ingest_drive,
        good,
        functools.partial(_make_state, cfg),
        workers=workers,
        engine=engine,
        desc="ingest",
    )
    for row in rows:
        if row["status"] == "error":
            st.record_error(STAGE, row["drive_id"], row.get("reason", "unknown error"))
        elif row.get("rejected"):
            st.record_error(STAGE, row["drive_id"], "; ".join(row["rejected"].values()))
        else:
            st.clear_error(STAGE, row["drive_id"])
    for d in good:  # every worker is gone: what killed writers left can go
        for table in INGEST_TABLES:
            st.sweep_temp(table, d)
    by_id = {r["drive_id"]: r for r in rows + bad_ids}
    return [by_id[d] for d in ids]
