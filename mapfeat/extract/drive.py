"""Features of one drive: matched fixes + route (+ CAN) → the 0.1 s feature grid."""

from __future__ import annotations

import numpy as np
import pandas as pd

from mapfeat.errors import ExtractError
from mapfeat.extract.causal import CanOdometry, causal_positions
from mapfeat.extract.config import OUTPUT_COLUMNS, ExtractConfig
from mapfeat.extract.features import features_along_route
from mapfeat.extract.position import fix_positions, grid_positions, grid_times
from mapfeat.extract.route import build_route
from mapfeat.match.stops import stop_before_nodes, stop_nodes

__all__ = ["extract_drive", "empty_features"]

_NODE_SNAP_M = 10.0  # a fix this close to a node of the route is placed on the route


def _ts_us(ts: pd.Series | pd.Index, what: str) -> np.ndarray:
    """Timestamps as int64 microseconds since the epoch (UTC)."""
    t = pd.to_datetime(ts, utc=True)
    if getattr(t, "isna", None) is not None and bool(np.asarray(t.isna()).any()):
        raise ExtractError(f"{what}: missing timestamps")
    return np.asarray(t.astype("datetime64[us, UTC]").astype("int64"), dtype=np.int64)


def empty_features() -> pd.DataFrame:
    """An empty feature table with the output columns and dtypes.

    Returns
    -------
    pandas.DataFrame
        Zero rows, ``OUTPUT_COLUMNS``.
    """
    import pyarrow as pa

    from mapfeat.extract.config import FEATURE_COLUMNS

    out = pd.DataFrame(
        {
            "ts": pd.Series([], dtype="datetime64[us, UTC]"),
            "segment": np.empty(0, np.int32),
            "s_m": np.empty(0, np.float64),
            "edge_id": np.empty(0, np.int64),
        }
    )
    for name in FEATURE_COLUMNS:
        if name == "turn_number":
            out[name] = np.empty(0, np.int16)
        elif name == "other_roads_heading_deg":
            out[name] = pd.arrays.ArrowExtensionArray(pa.array([], type=pa.list_(pa.float32())))
        else:
            out[name] = np.empty(0, np.float32)
    out["free_flow_source"] = pd.Series([], dtype=object)
    return out[list(OUTPUT_COLUMNS)]


def extract_drive(
    graph,
    matched: pd.DataFrame,
    route: pd.DataFrame,
    can: pd.DataFrame | None = None,
    config: ExtractConfig = ExtractConfig(),  # noqa: B008 - frozen, immutable default
    *,
    edge_free_flow_kmh: np.ndarray | None = None,
    drive_id: str = "",
) -> pd.DataFrame:
    """The feature grid of one drive, per matched segment.

    ``config.mode == "causal"`` (the default): positions from :func:`causal_positions`
    (a forward filter over the fixes in time order, dead reckoning after the last fix; a
    row at t uses the fixes and CAN samples up to t only). For the point-in-time
    guarantee ``matched`` must be causal too: the online matcher at lag 0
    (:func:`~mapfeat.extract.causal.causal_matched`, what the store job uses); the
    route ahead is ``route`` (the driven route standing in for the planned route).

    ``config.mode == "offline"``: for every segment of ``route``: its fixes (rows of ``matched`` with that segment and
    an edge) are placed along the segment's route (:func:`fix_positions`); grid times are
    the multiples of ``config.grid_step_s`` between the segment's first and last fix;
    positions there come from :func:`grid_positions` (CAN-shaped where CAN covers the
    interval), with stops that CAN shows just past a stop node placed before it
    (:func:`stop_before_nodes`); the features from :func:`features_along_route`.

    Parameters
    ----------
    graph
        The road graph the drive was matched on.
    matched
        The matcher's fixes: ``ts``, ``edge_id`` (nullable), ``offset_m``, ``segment``.
    route
        The matched path: ``segment``, ``seq``, ``edge_id``.
    can
        Optional CAN log with ``ts`` and ``speed_kmh`` (ignored with
        ``config.odometry`` False).
    config
        Extraction parameters.
    edge_free_flow_kmh
        Optional per-edge-index free-flow speeds (the fleet values; NaN where unknown).
    drive_id
        Used in error messages.

    Returns
    -------
    pandas.DataFrame
        ``OUTPUT_COLUMNS``: ``ts`` (datetime64[us, UTC]), ``segment`` (int32), ``s_m``
        (float64, along the segment's route), ``edge_id`` (int64) and the 15 features,
        sorted by ``ts``, and ``free_flow_source`` (``fleet`` where the row's
        free-flow speed is the fleet value, else ``geometry``).

    Raises
    ------
    ExtractError
        If a column is missing, the route names an edge the graph lacks, or a segment's
        route is not connected.
    """
    where = f"drive {drive_id}" if drive_id else "drive"
    for name, df, need in (
        ("matched", matched, ("ts", "edge_id", "offset_m", "segment")),
        ("route", route, ("segment", "seq", "edge_id")),
    ):
        missing = [c for c in need if c not in df.columns]
        if missing:
            raise ExtractError(f"{where}: {name} lacks column(s) {', '.join(missing)}")
    step_us = int(round(config.grid_step_s * 1e6))

    can_t = can_v = None
    if can is not None and len(can) and "speed_kmh" in can.columns:
        ct = _ts_us(can["ts"], f"{where}: can")
        cv = pd.to_numeric(can["speed_kmh"], errors="coerce").to_numpy(np.float64) / 3.6
        good = np.isfinite(cv)
        ct, cv = ct[good], cv[good]
        order = np.argsort(ct, kind="stable")
        ct, cv = ct[order], cv[order]
        keep = np.concatenate([[True], np.diff(ct) > 0]) if len(ct) else np.zeros(0, bool)
        can_t, can_v = ct[keep], cv[keep]

    m_ts = _ts_us(matched["ts"], f"{where}: matched")
    m_edge = pd.array(matched["edge_id"], dtype="Int64")
    m_has = ~np.asarray(m_edge.isna())
    m_edge_id = np.asarray(m_edge.fillna(-1), dtype=np.int64)
    m_off = pd.to_numeric(matched["offset_m"], errors="coerce").to_numpy(np.float64)
    m_seg = pd.to_numeric(matched["segment"], errors="coerce").to_numpy()

    r_seg = route["segment"].to_numpy()
    r_seq = route["seq"].to_numpy()
    r_eid = pd.array(route["edge_id"], dtype="Int64")
    if r_eid.isna().any():
        raise ExtractError(f"{where}: route has a missing edge_id")
    r_eid = np.asarray(r_eid, dtype=np.int64)
    r_idx = np.asarray(graph.edge_index(r_eid), dtype=np.int64)
    if (r_idx < 0).any():
        bad = r_eid[r_idx < 0][0]
        raise ExtractError(f"{where}: route edge_id {bad} is not in the graph")
    m_idx = np.full(len(m_edge_id), -1, np.int64)
    if m_has.any():
        m_idx[m_has] = np.asarray(graph.edge_index(m_edge_id[m_has]), dtype=np.int64)

    segs = np.unique(r_seg)
    routes, route_edges = [], []
    for seg in segs:
        sel = r_seg == seg
        edges = r_idx[sel][np.argsort(r_seq[sel], kind="stable")]
        try:
            routes.append(build_route(graph, edges))
        except ExtractError as exc:
            raise ExtractError(f"{where}: segment {seg}: {exc}") from None
        route_edges.append(edges)
    if not config.odometry:
        can_t = can_v = None
    fix = (m_ts, m_idx, m_off, m_seg)
    can_tv = (can_t, can_v)
    if config.mode == "causal":
        parts = _causal_parts(graph, segs, routes, route_edges, fix, can_tv, step_us, config)
    else:
        parts = _offline_parts(graph, segs, routes, route_edges, fix, can_tv, step_us, config)
    parts = [_with_source(graph, p, edge_free_flow_kmh, config) for p in parts]
    if not parts:
        return empty_features()
    out = pd.concat(parts, ignore_index=True)
    out = out.sort_values("ts", kind="stable", ignore_index=True)
    return out[list(OUTPUT_COLUMNS)]


def _frame(graph, edges, R, tg: np.ndarray, sg: np.ndarray, seg, config) -> pd.DataFrame:
    """Feature rows of one segment at grid times ``tg`` (µs) and distances ``sg``."""
    feats = features_along_route(graph, edges, sg, config, route=R)
    feats.insert(0, "s_m", sg)
    feats.insert(0, "segment", np.full(len(tg), seg, np.int32))
    feats.insert(0, "ts", pd.to_datetime(tg, unit="us", utc=True).astype("datetime64[us, UTC]"))
    return feats


def _with_source(graph, feats: pd.DataFrame, edge_ff, config: ExtractConfig) -> pd.DataFrame:
    """Fleet free-flow speeds where the fleet knows the edge; ``free_flow_source`` says
    which rows got them (the rest keep the geometric value)."""
    fleet = np.zeros(len(feats), bool)
    if edge_ff is not None and config.free_flow == "fleet" and len(feats):
        idx = np.asarray(graph.edge_index(feats["edge_id"].to_numpy(np.int64)), np.int64)
        val = np.asarray(edge_ff, np.float64)[np.maximum(idx, 0)]
        fleet = (idx >= 0) & np.isfinite(val)
        feats["free_flow_speed_kmh"] = np.where(
            fleet, val, feats["free_flow_speed_kmh"].to_numpy(np.float64)
        ).astype(np.float32)
    feats["free_flow_source"] = np.where(fleet, "fleet", "geometry").astype(object)
    return feats


def _causal_parts(graph, segs, routes, route_edges, fix, can_tv, step_us, config) -> list:
    """Feature rows of the causal mode (see :func:`causal_positions`)."""
    m_ts, m_idx, m_off, m_seg = fix
    can_t, can_v = can_tv
    has = m_idx >= 0
    if not has.any():
        return []
    order = np.argsort(m_ts, kind="stable")
    order = order[has[order]]
    t_us = m_ts[order]
    t0 = int(t_us[0])
    odo = None
    if can_t is not None and len(can_t) >= 2:
        odo = CanOdometry.of((can_t - t0) / 1e6, can_v, config.can_max_gap_s)
    e_fix, o_fix = _onto_route(graph, routes, m_idx[order], m_off[order])
    stop_s = [R.node_s[stop_nodes(graph, R.node_index)] for R in routes]
    # grid times from the first fix to the last one, as offline: rows past the drive's last
    # fix would be dead-reckoned (values from the past only), but no one asked for them
    tg = grid_times(t0, int(t_us[-1]), step_us)
    k, sg = causal_positions(
        routes,
        stop_s,
        (t_us - t0) / 1e6,
        e_fix,
        o_fix,
        m_seg[order],
        (tg - t0) / 1e6,
        odo,
        config,
    )
    parts = []
    for n, seg in enumerate(segs):
        sel = k == n
        if sel.any():
            R = routes[n]
            s_n = np.clip(sg[sel], 0.0, R.length)
            parts.append(_frame(graph, route_edges[n], R, tg[sel], s_n, seg, config))
    return parts


def _onto_route(graph, routes, e_idx: np.ndarray, off: np.ndarray):
    """A fix on the reverse of a route edge is put on the route edge at the same point
    (the lag-0 matcher cannot tell the direction of a car standing still)."""
    on = np.zeros(len(graph.edge_len_xy), bool)
    for R in routes:
        on[R.edges] = True
    rev = np.asarray(graph.edge_reverse, np.int64)
    e = np.asarray(e_idx, np.int64).copy()
    o = np.asarray(off, np.float64).copy()
    r = rev[np.maximum(e, 0)]
    flip = (e >= 0) & ~on[np.maximum(e, 0)] & (r >= 0) & on[np.maximum(r, 0)]
    lens = np.asarray(graph.edge_len_xy, np.float64)
    o[flip] = lens[e[flip]] - o[flip]
    e[flip] = r[flip]
    # a fix near the end of an edge off the route, where a route edge starts (or near the
    # start, where one ends), is at that node: the lag-0 matcher often keeps the car on
    # the edge it came from until it is clearly past the node
    off_route = np.flatnonzero((e >= 0) & ~on[np.maximum(e, 0)])
    if len(off_route):
        eu, ev = np.asarray(graph.edge_u, np.int64), np.asarray(graph.edge_v, np.int64)
        starts, ends = {}, {}
        for R in routes:
            for x in R.edges.tolist():
                starts.setdefault(int(eu[x]), x)
                ends.setdefault(int(ev[x]), x)
        for i in off_route.tolist():
            if lens[e[i]] - o[i] <= _NODE_SNAP_M and int(ev[e[i]]) in starts:
                e[i], o[i] = starts[int(ev[e[i]])], 0.0
            elif o[i] <= _NODE_SNAP_M and int(eu[e[i]]) in ends:
                x = ends[int(eu[e[i]])]
                e[i], o[i] = x, lens[x]
    return e, o


def _offline_parts(graph, segs, routes, route_edges, fix, can_tv, step_us, config) -> list:
    """Feature rows of the offline mode: positions interpolated between the fixes of
    each segment (CAN-shaped and smoothed where CAN covers them)."""
    m_ts, m_idx, m_off, m_seg = fix
    can_t, can_v = can_tv
    parts = []
    for seg, R, edges in zip(segs, routes, route_edges, strict=True):
        fm = (m_seg == seg) & (m_idx >= 0)
        if not fm.any():
            continue
        order = np.argsort(m_ts[fm], kind="stable")
        t = m_ts[fm][order]
        s_fix, ok = fix_positions(R, m_idx[fm][order], m_off[fm][order])
        t, s_fix = t[ok], s_fix[ok]
        if len(t) == 0:
            continue
        # one position per timestamp (the last one)
        last = np.concatenate([np.diff(t) > 0, [True]])
        t, s_fix = t[last], s_fix[last]
        tg = grid_times(int(t[0]), int(t[-1]), step_us)
        if len(tg) == 0:
            continue
        t0 = t[0]
        sec = (t - t0) / 1e6
        if can_t is not None and len(can_t) >= 2:
            tgs, cts = (tg - t0) / 1e6, (can_t - t0) / 1e6
            sg, cov = grid_positions(
                sec, s_fix, tgs, cts, can_v, config.can_max_gap_s, config.can_smoothing_s
            )
            if config.stop_snap_m > 0 and cov.any():
                stop_node = stop_nodes(graph, R.node_index)  # the route's nodes only
                v_grid = np.where(cov, np.interp(tgs, cts, can_v), np.nan)
                sg = stop_before_nodes(
                    tgs, sg, v_grid, R.node_s[stop_node], config.stop_snap_m, config.stop_gap_m
                )
        else:
            sg, _ = grid_positions(sec, s_fix, (tg - t0) / 1e6)
        sg = np.clip(sg, 0.0, R.length)  # smoothing may reach past the route's ends
        parts.append(_frame(graph, edges, R, tg, sg, seg, config))
    return parts
