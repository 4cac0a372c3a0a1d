"""Batch extraction over a feature store (``mapfeat extract``).

Every drive with a ``matched`` and a ``route`` partition gets a feature partition of the
version its mode writes: ``features`` (``features/v2/drive_id=<id>/``, the point-in-time
version: ``mode="causal"``, its fixes matched again by the online matcher at lag 0 from
the drive's ``gps``) or ``features_offline`` (``features/v2_offline/``, ``mode="offline"``,
from ``matched``). A drive is skipped when its partition was written from the same
inputs: the fingerprints of its ``gps`` (causal) or ``matched`` (offline), ``route`` and
``can`` partitions, the graph files, the configuration (mode and odometry included) and
the code version (and, for ``free_flow="fleet"``, the fingerprints of every drive's
``matched`` and ``can``, which the leave-one-out fleet speeds depend on). A failing drive becomes a row of the ``errors`` table (stage
``extract``) and never stops the others.
"""

from __future__ import annotations

import functools
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from mapfeat._codehash import stage_code
from mapfeat.errors import ExtractError, InputError, StoreError
from mapfeat.extract.config import ExtractConfig

__all__ = ["extract_store", "fleet_samples", "fleet_edge_speeds", "feature_table", "STAGE"]

#: Stage name of this job in the store's ``errors`` table.
STAGE = "extract"


def feature_table(config: ExtractConfig) -> str:
    """The store table (feature version) a configuration writes: ``features`` for the
    causal mode, ``features_offline`` for the offline one (never mixed)."""
    return "features" if config.mode == "causal" else "features_offline"


def _match_config(store, drive_id: str):
    """The matcher configuration the drive's ``matched`` was computed with (lineage),
    for the causal re-match; the defaults where it is not recorded or not readable."""
    from mapfeat.errors import ConfigError
    from mapfeat.match import MatchConfig

    params = (store.manifest("matched", drive_id) or {}).get("params")
    if isinstance(params, dict):
        try:
            return MatchConfig.from_dict(params, where=f"matched/drive_id={drive_id}")
        except ConfigError:
            pass
    return MatchConfig()


def _part_fp(store, table: str, drive_id: str) -> str | None:
    # the manifest's fingerprint, or the content hash of a partition written without one
    # (so an outside rewrite is seen); raises on a damaged partition
    return store.input_fingerprint(table, drive_id)


def fleet_samples(store, drive_ids: list[str], config: ExtractConfig) -> dict[str, np.ndarray]:
    """Observed speeds per edge in each drive (the input of the fleet free-flow speed).

    A matched fix contributes one sample on its edge: the CAN speed at the fix time
    where CAN covers it (samples no more than ``can_max_gap_s`` apart around it),
    otherwise the speed between it and the next fix when both lie on the same edge
    (offset difference over time).

    Parameters
    ----------
    store
        The :class:`~mapfeat.store.Store`.
    drive_ids
        Drives to read (those with a ``matched`` partition).
    config
        Extraction parameters.

    Returns
    -------
    dict
        ``edge_id`` int64, ``speed_kmh`` float32 and ``drive`` int32 (position in
        ``drive_ids``) arrays of equal length.
    """
    from tqdm import tqdm

    have_can = set(store.drive_ids("can"))
    eids, spds, drv = [], [], []
    for k, d in enumerate(
        tqdm(drive_ids, desc="fleet speeds", unit="drive", file=sys.stderr, leave=False)
    ):
        m = store.read("matched", d, columns=["ts", "edge_id", "offset_m", "segment"])
        has = ~m["edge_id"].isna().to_numpy()
        m = m[has]
        if len(m) == 0:
            continue
        t = m["ts"].astype("datetime64[us, UTC]").astype("int64").to_numpy() / 1e6
        e = m["edge_id"].to_numpy(dtype=np.int64)
        off = m["offset_m"].to_numpy(dtype=np.float64)
        seg = m["segment"].to_numpy()
        v = np.full(len(m), np.nan)
        if d in have_can:
            c = store.read("can", d, columns=["ts", "speed_kmh"]).dropna()
            if len(c) >= 2:
                ct = c["ts"].astype("datetime64[us, UTC]").astype("int64").to_numpy() / 1e6
                cv = c["speed_kmh"].to_numpy(np.float64)
                j = np.clip(np.searchsorted(ct, t), 1, len(ct) - 1)
                near = (ct[j] - ct[j - 1] <= config.can_max_gap_s) & (t >= ct[0]) & (t <= ct[-1])
                v = np.where(near, np.interp(t, ct, cv), np.nan)
        # GPS-derived speed between consecutive fixes on the same edge
        same = (e[1:] == e[:-1]) & (seg[1:] == seg[:-1]) & (np.diff(t) > 0)
        gv = np.full(len(m), np.nan)
        gv[:-1][same] = np.maximum(np.diff(off)[same], 0.0) / np.diff(t)[same] * 3.6
        v = np.where(np.isfinite(v), v, gv)
        ok = np.isfinite(v)
        eids.append(e[ok])
        spds.append(v[ok].astype(np.float32))
        drv.append(np.full(int(ok.sum()), k, np.int32))
    if not eids:
        return {
            "edge_id": np.empty(0, np.int64),
            "speed_kmh": np.empty(0, np.float32),
            "drive": np.empty(0, np.int32),
        }
    return {
        "edge_id": np.concatenate(eids),
        "speed_kmh": np.concatenate(spds),
        "drive": np.concatenate(drv),
    }


def fleet_edge_speeds(
    graph,
    samples: dict[str, np.ndarray],
    exclude_drive: int,
    edge_ids: np.ndarray,
    min_samples: int,
) -> np.ndarray:
    """Leave-one-out median observed speed per edge index.

    Parameters
    ----------
    graph
        The road graph (for ``edge_index``).
    samples
        Output of :func:`fleet_samples`.
    exclude_drive
        Drive number whose samples are left out (−1 for none).
    edge_ids
        Edges of interest (the drive's route); others stay NaN.
    min_samples
        Fewer samples than this on an edge leave it NaN.

    Returns
    -------
    numpy.ndarray
        float64[E] median speed (km/h) per edge index, NaN where unknown.
    """
    out = np.full(len(graph.edge_id), np.nan)
    e = samples["edge_id"]
    keep = (samples["drive"] != exclude_drive) & np.isin(e, edge_ids)
    e, v = e[keep], samples["speed_kmh"][keep].astype(np.float64)
    if len(e) == 0:
        return out
    order = np.lexsort((v, e))
    e, v = e[order], v[order]
    uniq, start, count = np.unique(e, return_index=True, return_counts=True)
    lo = start + (count - 1) // 2
    hi = start + count // 2
    med = 0.5 * (v[lo] + v[hi])
    good = count >= min_samples
    idx = np.asarray(graph.edge_index(uniq[good]), np.int64)
    ok = idx >= 0
    out[idx[ok]] = med[good][ok]
    return out


def _make_state(
    store_root: str, graph_dir: str, config: ExtractConfig, fleet_path: str | None, extra: dict
):
    from mapfeat.graph import RoadGraph
    from mapfeat.store import Store

    fleet = None
    if fleet_path is not None:
        with np.load(fleet_path) as z:
            fleet = {k: z[k] for k in z.files}
    return {
        "graph": RoadGraph.load(graph_dir),
        "store": Store(store_root),
        "config": config,
        "fleet": fleet,
        **extra,
    }


def _inputs(store, drive_id: str, state: dict) -> dict:
    causal = state["config"].mode == "causal"
    inputs = {
        ("gps" if causal else "matched"): _part_fp(store, "gps" if causal else "matched", drive_id),
        "route": _part_fp(store, "route", drive_id),
        "can": _part_fp(store, "can", drive_id) if state["config"].odometry else None,
        "graph": state["graph_info"],
        "params": state["config"].to_dict(),
        "code": stage_code("extract"),
    }
    if causal:
        inputs["match_params"] = _match_config(store, drive_id).to_dict()
    if state["config"].free_flow == "fleet":
        inputs["fleet"] = state["fleet_fp"]
    return inputs


def _task(state: dict, drive_id: str) -> dict:
    """Extract one drive (engine task)."""
    store, graph, config = state["store"], state["graph"], state["config"]
    stale = store.stale_inputs("matched", drive_id) + store.stale_inputs("route", drive_id)
    if stale:  # the match is older than its gps: features from it would be wrong
        raise ExtractError(
            f"matched/route are stale (computed from inputs since {', '.join(stale)}): "
            "run `mapfeat match` first"
        )
    table = feature_table(config)
    if config.mode == "causal" and drive_id not in state["have_gps"]:
        raise ExtractError("no gps partition: the causal mode matches the fixes again")
    inputs = _inputs(store, drive_id, state)
    fp = store.fingerprint(inputs)
    if not state["force"] and store.is_current(table, drive_id, fp):
        return {"drive_id": drive_id, "status": "skipped"}
    if config.mode == "causal":  # every fix matched from the fixes up to it only
        from mapfeat.extract.causal import causal_matched

        gps = store.read("gps", drive_id)
        matched = causal_matched(graph, gps, _match_config(store, drive_id))
    else:
        matched = store.read("matched", drive_id)
    route = store.read("route", drive_id)
    can = store.read("can", drive_id, columns=["ts", "speed_kmh"]) if inputs["can"] else None
    edge_ff = None
    if config.free_flow == "fleet" and state["fleet"] is not None:
        num = state["fleet_drives"].get(drive_id, -1)
        edge_ff = fleet_edge_speeds(
            graph,
            state["fleet"],
            num,
            route["edge_id"].dropna().to_numpy(np.int64),
            config.fleet_min_samples,
        )
    from mapfeat.extract.drive import extract_drive

    df = extract_drive(
        graph, matched, route, can, config, edge_free_flow_kmh=edge_ff, drive_id=drive_id
    )
    lineage = {
        "fingerprint": fp,
        "inputs": inputs,
        "graph_dir": state["graph_dir"],
        "feature_version": table,
        "mode": config.mode,
        "odometry": config.odometry,
        "free_flow": config.free_flow,
        "free_flow_rows": {
            src: int((df["free_flow_source"] == src).sum()) for src in ("fleet", "geometry")
        },
    }
    store.write(table, drive_id, df, lineage)
    store.clear_error(STAGE, drive_id)
    return {"drive_id": drive_id, "status": "ok", "rows": len(df)}


def extract_store(
    store_root: str | os.PathLike,
    graph_dir: str | os.PathLike,
    config: ExtractConfig = ExtractConfig(),  # noqa: B008 - frozen, immutable default
    drives: list[str] | None = None,
    engine: str = "local",
    workers: int | None = None,
    force: bool = False,
) -> list[dict]:
    """Compute the ``features`` table for the matched drives of a store.

    Parameters
    ----------
    store_root
        The feature store.
    graph_dir
        The graph folder the drives were matched on.
    config
        Extraction parameters: ``mode`` picks the feature version written (``causal``:
        ``features``; ``offline``: ``features_offline``), ``free_flow`` the fleet or
        geometric free-flow speed.
    drives
        Drive ids to process; default every drive with ``matched`` and ``route``.
    engine
        ``"local"`` (process pool) or ``"ray"``.
    workers
        Worker processes (default the core count; 1 runs in-process).
    force
        Recompute even drives whose partition is current.

    Returns
    -------
    list of dict
        One manifest row per drive: ``drive_id``, ``status`` (``ok``, ``skipped``,
        ``error``), ``rows`` or ``reason``.

    Raises
    ------
    InputError
        If the graph folder is not a graph or a requested drive has no matched data.
    """
    from mapfeat.engine import require_engine, run_drives
    from mapfeat.store import Store

    require_engine(engine)  # before the fleet speeds: a missing Ray is said first, alone
    store = Store(store_root)
    if not store.exists():
        raise InputError(f"{store_root}: store not found")
    from mapfeat.graph.folder import check_graph_folder, graph_digest, is_uri

    graph_dir = os.fspath(graph_dir) if is_uri(os.fspath(graph_dir)) else Path(graph_dir)
    check_graph_folder(graph_dir)
    matched = set(store.drive_ids("matched")) & set(store.drive_ids("route"))
    table = feature_table(config)
    for d in store.drive_ids(table):  # computed from a match that is gone: remove
        if d not in matched and any(s.endswith("(gone)") for s in store.stale_inputs(table, d)):
            store.remove(table, d)
    if drives is None:
        if not matched:
            raise InputError(f"{store.root}: no matched drives (run `mapfeat match` first)")
        todo = sorted(matched)
    else:
        todo = list(dict.fromkeys(drives))
        missing = [d for d in todo if d not in matched]
        if missing:
            raise InputError(
                f"{store.root}: drive {missing[0]!r} has no matched data (run `mapfeat match` first)"
            )
    if not todo:
        return []
    extra = {
        "graph_info": graph_digest(graph_dir),
        "graph_dir": os.fspath(graph_dir),
        "force": bool(force),
        "have_gps": set(store.drive_ids("gps")) if config.mode == "causal" else set(),
    }
    tmpdir = None
    fleet_path = None
    try:
        if config.free_flow == "fleet":
            fps = {}
            for d in sorted(matched):
                try:
                    fps[d] = [_part_fp(store, "matched", d), _part_fp(store, "can", d)]
                except StoreError:
                    continue  # damaged: left out of the fleet; its own task records why
            all_drives = sorted(fps)
            extra["fleet_fp"] = store.fingerprint(fps)
            extra["fleet_drives"] = {d: i for i, d in enumerate(all_drives)}
            samples = fleet_samples(store, all_drives, config)
            tmpdir = tempfile.mkdtemp(prefix="mapfeat-fleet-")
            fleet_path = os.path.join(tmpdir, "fleet.npz")
            np.savez(fleet_path, **samples)
        make_state = functools.partial(
            _make_state, os.fspath(store.root), os.fspath(graph_dir), config, fleet_path, extra
        )
        rows = run_drives(_task, todo, make_state, workers=workers, engine=engine, desc="extract")
    finally:
        if tmpdir is not None:
            shutil.rmtree(tmpdir, ignore_errors=True)
    for d in todo:  # every worker is gone now: temp files of one killed mid-write can go
        store.sweep_temp(table, d)
    for row in rows:
        if row.get("status") == "error":
            try:
                store.record_error(STAGE, row["drive_id"], row.get("reason", "unknown error"))
            except Exception as exc:  # recording must not hide the other drives' results
                row["reason"] = f"{row.get('reason')}; also could not record it: {exc}"
    return rows


def _check(rows: list[dict]) -> None:
    """Raise :class:`ExtractError` when every drive failed (used by the CLI)."""
    if rows and all(r.get("status") == "error" for r in rows):
        r = rows[0]
        raise ExtractError(f"drive {r['drive_id']}: {r.get('reason')}")
