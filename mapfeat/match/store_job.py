"""Batch map matching over a feature store (``mapfeat match --store``).

Every drive with a ``gps`` partition gets a ``matched`` and a ``route`` partition. A drive
is skipped when both were written from the same inputs: the fingerprint of its ``gps``
partition, the digests of the graph files, the matcher configuration and the matcher
code version. A failing drive becomes a row of the ``errors`` table (stage ``match``) and
never stops the others; a drive that succeeds again has its old error cleared.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

from mapfeat._codehash import stage_code
from mapfeat.errors import InputError
from mapfeat.graph.folder import graph_digest
from mapfeat.match.config import MatchConfig

__all__ = ["match_store", "STAGE"]

#: Stage name of this job in the store's ``errors`` table.
STAGE = "match"


def _make_state(store_root: str, graph_dir: str, config: MatchConfig, digest: dict, force: bool):
    from mapfeat.graph import RoadGraph
    from mapfeat.match.trace import Matcher
    from mapfeat.store import Store

    graph = RoadGraph.load(graph_dir)
    return {
        "store": Store(store_root),
        "matcher": Matcher(graph, config),
        "config": config,
        "digest": digest,
        "force": force,
    }


def _gps_fp(store, drive_id: str) -> str:
    # the manifest's fingerprint, or the content hash of a partition written without one
    # (so an outside rewrite is seen); raises on a damaged partition
    fp = store.input_fingerprint("gps", drive_id)
    if fp is None:
        raise InputError(f"drive {drive_id}: no gps partition in {store.root}")
    return fp


def _can_fp(store, drive_id: str, config: MatchConfig) -> str | None:
    """The ``can`` partition's fingerprint when the matcher reads it, else ``None``."""
    if not config.odometry.enabled:
        return None
    return store.input_fingerprint("can", drive_id)


def drive_fingerprint(store, drive_id: str, digest: dict, config: MatchConfig) -> str:
    """Fingerprint of one drive's match inputs.

    Parameters
    ----------
    store
        The :class:`~mapfeat.store.Store`.
    drive_id
        The drive.
    digest
        :func:`graph_digest` of the graph folder.
    config
        The matcher configuration.

    Returns
    -------
    str
        The fingerprint both output partitions carry.
    """
    return store.fingerprint(
        {
            "gps": _gps_fp(store, drive_id),
            "can": _can_fp(store, drive_id, config),
            "graph": digest,
            "config": config.to_dict(),
            "code": stage_code("match"),
        }
    )


def _match_task(state: dict, drive_id: str) -> dict:
    store = state["store"]
    config: MatchConfig = state["config"]
    try:
        fp = drive_fingerprint(store, drive_id, state["digest"], config)
        if (
            not state["force"]
            and store.is_current("matched", drive_id, fp)
            and store.is_current("route", drive_id, fp)
        ):
            return {"drive_id": drive_id, "status": "skipped"}
        gps = store.read("gps", drive_id)
        can_fp = _can_fp(store, drive_id, config)
        # the CAN speed and steering: dead reckoning between the fixes (docs/match.md)
        can = store.read("can", drive_id) if can_fp is not None else None
        # a trace off the graph raises here, as in ``mapfeat match --gps``
        res = state["matcher"].match(gps, can)
        manifest = {
            "fingerprint": fp,
            "inputs": {"gps": _gps_fp(store, drive_id), "can": can_fp},
            "graph": state["digest"],
            "params": config.to_dict(),
            "stats": {
                k: v for k, v in res.stats.items() if not k.endswith("_s") and k != "warnings"
            },
            # what the matcher doubted or dropped (a CAN log, fixes off the graph)
            "notes": list(res.stats.get("warnings", [])),
        }
        # route first: a matched partition that is current implies its route is too
        store.write("route", drive_id, res.route, manifest)
        store.write("matched", drive_id, res.matched, manifest)
        store.clear_error(STAGE, drive_id)
    except Exception as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        try:
            store.record_error(STAGE, drive_id, f"{type(exc).__name__}: {reason}")
        except Exception:  # the error record itself failed: the engine still reports it
            pass
        raise
    return {
        "drive_id": drive_id,
        "status": "ok",
        "fixes": res.stats.get("fixes", 0),
        "unmatched": res.stats.get("unmatched", 0),
        "segments": res.stats.get("segments", 0),
        "warnings": list(res.stats.get("warnings", [])),
    }


def match_store(
    store_root: str | Path,
    graph_dir: str | Path,
    config: MatchConfig | None = None,
    drives: list[str] | None = None,
    engine: str = "local",
    workers: int | None = None,
    force: bool = False,
    ray_address: str | None = None,
) -> list[dict]:
    """Map-match every drive's GPS trace in a store (idempotent, failures recorded).

    Parameters
    ----------
    store_root
        The store directory.
    graph_dir
        The road graph folder (loaded once per worker).
    config
        Matcher parameters (part of each drive's fingerprint).
    drives
        Drive ids to match; default every drive with a ``gps`` partition.
    engine
        ``"local"`` (process pool) or ``"ray"``.
    workers
        Worker processes; default the core count.
    force
        Re-match drives whose outputs are current.
    ray_address
        With ``engine="ray"``: the Ray cluster (passed to ``run_drives``); default
        ``$RAY_ADDRESS``, else a local Ray is started.

    Returns
    -------
    list of dict
        One row per drive: ``drive_id``, ``status`` (``ok``, ``skipped``, ``error``) and
        ``reason`` for errors, in ``drives`` order.

    Raises
    ------
    InputError
        If the graph folder is not one, or a requested drive has no ``gps`` partition.
    """
    from mapfeat.engine import run_drives
    from mapfeat.store import Store

    config = MatchConfig() if config is None else config
    store = Store(store_root)
    have = store.drive_ids("gps")
    if drives is None:
        drives = have
    else:
        drives = [str(d) for d in drives]
        missing = sorted(set(drives) - set(have))
        if missing:
            raise InputError(
                f"{store_root}: no gps partition for drive(s) {', '.join(missing[:5])}"
                + (" ..." if len(missing) > 5 else "")
            )
    # A drive whose gps partition is gone: its matched and route go too (they would
    # otherwise stay "current" and keep the drive in the views).
    for d in sorted(set(store.drive_ids("matched")) | set(store.drive_ids("route"))):
        if d not in have:
            for table in ("route", "matched"):
                if any(s.endswith("(gone)") for s in store.stale_inputs(table, d)):
                    store.remove(table, d)
    digest = graph_digest(graph_dir)
    # fail early (one line) on an unloadable graph rather than once per drive
    make_state = functools.partial(
        _make_state, os.fspath(store_root), os.fspath(graph_dir), config, digest, bool(force)
    )
    if not drives:
        return []
    rows = run_drives(
        _match_task,
        drives,
        make_state,
        workers=workers,
        engine=engine,
        desc="match",
        ray_address=ray_address,
    )
    # Every worker is gone now: temp files of one killed mid-write can go.
    for d in drives:
        for table in ("route", "matched"):
            store.sweep_temp(table, d)
    # A task records its own failure; a worker that died (killed, out of memory) could not.
    for row in rows:
        if row.get("status") == "error":
            try:
                store.record_error(STAGE, row["drive_id"], row.get("reason", "unknown error"))
            except Exception:  # e.g. a read-only store: the row's reason still reaches stderr
                pass
    return rows
