"""The 15 navigation-map features (docs/features.md) at along-route distances.

:func:`features_along_route` is the pure core: a route (edge indices in driving order)
and along-route distances ``s`` in, one row of features per ``s`` out. Every definition
is written in ``docs/features.md``; this module implements exactly those. The work is
vectorised over all rows: node events are sorted along the route once and found with
``np.searchsorted``; headings ahead come from the route polyline; curvature is a
closed-form circle fit on a uniform resampling of the route.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow as pa

from mapfeat.errors import ExtractError
from mapfeat.extract.config import FEATURE_COLUMNS, FUTURE_HEADING_M, ExtractConfig
from mapfeat.extract.route import RouteGeometry, build_route, wrap_deg

__all__ = [
    "features_along_route",
    "route_curvature",
    "fit_curvature",
    "forward_max",
    "intersection_turns",
]

_TOL = 1e-6  # metres: a node this close behind ``s`` still counts as "at" s (d = 0)


def _kasa(
    u: np.ndarray, v: np.ndarray, w: np.ndarray | None, n: np.ndarray, min_rel_det: float
) -> np.ndarray:
    """Kasa curvature of centred windows (rows); ``w`` None means all weights 1."""
    uw, vw = (u, v) if w is None else (u * w, v * w)
    suu = np.einsum("ij,ij->i", uw, u)
    svv = np.einsum("ij,ij->i", vw, v)
    suv = np.einsum("ij,ij->i", uw, v)
    r2 = u * u + v * v
    b1 = 0.5 * np.einsum("ij,ij->i", uw, r2)
    b2 = 0.5 * np.einsum("ij,ij->i", vw, r2)
    det = suu * svv - suv * suv
    trace = suu + svv
    nu = b1 * svv - b2 * suv
    nv = b2 * suu - b1 * suv
    n_safe = np.where(n > 0, n, 1.0)
    denom = np.sqrt(nu * nu + nv * nv + det * det * trace / n_safe)
    straight = (det <= min_rel_det * trace * trace) | (n < 3) | (denom <= 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = np.abs(det) / denom
    return np.where(straight, 0.0, kappa)


def fit_curvature(x: np.ndarray, y: np.ndarray, w: np.ndarray, min_rel_det: float) -> np.ndarray:
    """Curvature of algebraic (Kasa) least-squares circles fitted to point windows.

    Row ``i`` of the inputs is one window; ``w`` weights its points (1 inside, 0 for
    padding). Coordinates are centred per window before the moments are taken, so the
    fit is numerically stable for any map position. The circle
    ``(u - a)^2 + (v - b)^2 = r^2`` minimises ``sum w (u^2 + v^2 - 2au - 2bv - c)^2``;
    the result is ``1 / r`` computed without dividing by the scatter determinant, so a
    straight window gives 0.

    Parameters
    ----------
    x, y
        Point coordinates, float64[n, m] (metres).
    w
        Point weights, float64[n, m].
    min_rel_det
        Windows whose scatter matrix determinant, relative to its squared trace, is below
        this are straight (curvature 0).

    Returns
    -------
    numpy.ndarray
        float64[n] curvature (1/m, >= 0).
    """
    n = w.sum(axis=1)
    n_safe = np.where(n > 0, n, 1.0)
    u = x - (w * x).sum(axis=1, keepdims=True) / n_safe[:, None]
    v = y - (w * y).sum(axis=1, keepdims=True) / n_safe[:, None]
    return _kasa(u, v, w, n, min_rel_det)


def route_curvature(route: RouteGeometry, config: ExtractConfig) -> tuple[np.ndarray, np.ndarray]:
    """Curvature along the whole route on a uniform resampling.

    The route is resampled every ``curvature_step_m`` metres from its start (plus its
    end point); at every sample a circle is fitted to the samples within
    ``±curvature_half_window_m`` that lie on the route (windows are truncated at its ends).

    Parameters
    ----------
    route
        The route geometry.
    config
        Extraction parameters.

    Returns
    -------
    tuple of numpy.ndarray
        ``(d, kappa)``: sample distances and curvature (1/m) there.
    """
    from numpy.lib.stride_tricks import sliding_window_view

    length = route.length
    h = float(config.curvature_step_m)
    # samples at fixed multiples of h from the route start (and its end), so the value at
    # s never depends on how far the route goes on: a route cut further ahead gives the
    # same curvature behind the cut
    d = np.arange(0.0, length, h) if length > 0 else np.zeros(1)
    if length <= 0:
        d = np.array([0.0, max(length, 0.0)])
        return d, np.zeros_like(d)
    if length - d[-1] > 1e-9:
        d = np.append(d, length)
    px, py = route.point_at(d)
    half = max(1, int(round(config.curvature_half_window_m / h)))
    width = 2 * half + 1
    kappa = np.zeros(len(d))
    # full windows: strided views, no weights
    if len(d) >= width:
        wx, wy = sliding_window_view(px, width), sliding_window_view(py, width)
        full = np.full(1, float(width))
        chunk = max(1, 4_000_000 // width)
        for a in range(0, len(wx), chunk):
            bx, by = wx[a : a + chunk], wy[a : a + chunk]
            u = bx - bx.mean(axis=1, keepdims=True)
            v = by - by.mean(axis=1, keepdims=True)
            kappa[half + a : half + a + len(bx)] = _kasa(
                u, v, None, full, config.curvature_min_rel_det
            )
    # windows truncated by the route ends: weighted
    ends = np.unique(np.r_[np.arange(min(half, len(d))), np.arange(max(len(d) - half, 0), len(d))])
    if len(ends):
        idx = ends[:, None] + np.arange(-half, half + 1)[None, :]
        w = ((idx >= 0) & (idx < len(d))).astype(np.float64)
        idx = np.clip(idx, 0, len(d) - 1)
        kappa[ends] = fit_curvature(px[idx], py[idx], w, config.curvature_min_rel_det)
    return d, kappa


def forward_max(a: np.ndarray, m: int) -> np.ndarray:
    """Maximum of ``a[i : i + m + 1]`` for every ``i`` (truncated at the end).

    Parameters
    ----------
    a
        Values.
    m
        Number of following elements to include.

    Returns
    -------
    numpy.ndarray
        The forward sliding maximum, same shape as ``a``.
    """
    out = np.array(a, dtype=np.float64, copy=True)
    span, target = 1, m + 1
    while span < target:
        shift = min(span, target - span)
        if shift >= len(out):
            out[:] = out.max() if len(out) else out
            break
        np.maximum(out[:-shift], out[shift:], out=out[:-shift])
        span += shift
    return out


def _gather(
    offsets: np.ndarray, items: np.ndarray, nodes: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """CSR rows of ``nodes``: the items and, for each, the position of its node in ``nodes``."""
    lo = np.asarray(offsets, np.int64)[nodes]
    cnt = np.asarray(offsets, np.int64)[nodes + 1] - lo
    lab = np.repeat(np.arange(len(nodes)), cnt)
    first = np.concatenate([[0], np.cumsum(cnt)[:-1]]) if len(cnt) else np.zeros(0, np.int64)
    pos = np.repeat(lo - first, cnt) + np.arange(int(cnt.sum()))
    return np.asarray(items, np.int64)[pos], lab


def intersection_turns(
    graph, route: RouteGeometry, events: np.ndarray, probe: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Turn number and road headings at route nodes (vectorised over all of them).

    The roads at a node are its distinct undirected neighbours: every edge leaving it,
    and every edge entering it whose reverse does not leave it (a one-way road towards
    the node). A road's direction is from the node to the point ``probe`` metres along
    it. See ``docs/features.md`` for the counting rule.

    Parameters
    ----------
    graph
        The road graph.
    route
        The route geometry.
    events
        Positions into ``route.node_index`` (intersections on the route).
    probe
        Metres along each road at which its heading is measured.

    Returns
    -------
    tuple of numpy.ndarray
        ``(turn_number int16[n], our_heading_deg float64[n], other_offsets int32[n+1],
        other_values float32[...])``: the other roads' headings of event ``i`` are
        ``other_values[other_offsets[i]:other_offsets[i+1]]``, counter-clockwise from the
        entry road. A node without an entry or exit edge on the route (its start or end)
        has turn number 0, our heading NaN and no other headings.
    """
    events = np.asarray(events, np.int64)
    n_ev = len(events)
    turn = np.zeros(n_ev, np.int16)
    ours = np.full(n_ev, np.nan)
    inner = np.flatnonzero((events > 0) & (events < len(route.edges)))
    m = len(inner)
    if m == 0:
        return turn, ours, np.zeros(n_ev + 1, np.int32), np.empty(0, np.float32)
    k = events[inner]
    node = np.asarray(route.node_index, np.int64)[k]
    e_in = route.edges[k - 1]
    e_out = route.edges[k]
    eu = np.asarray(graph.edge_u, np.int64)
    rev = np.asarray(graph.edge_reverse, np.int64)
    out_e, out_lab = _gather(graph.out_offsets, graph.out_edges, node)
    in_e, in_lab = _gather(graph.in_offsets, graph.in_edges, node)
    r = rev[in_e]
    twin_leaves = (r >= 0) & (eu[np.maximum(r, 0)] == node[in_lab])
    loop = eu[in_e] == node[in_lab]
    keep = ~twin_leaves & ~loop
    reps = np.concatenate([out_e, in_e[keep]])
    lab = np.concatenate([out_lab, in_lab[keep]])
    leaving = np.concatenate([np.ones(len(out_e), bool), np.zeros(int(keep.sum()), bool)])
    # direction of each road from the node, `probe` metres out
    lens = np.asarray(graph.edge_len_xy, np.float64)[reps]
    at = np.where(leaving, np.minimum(probe, lens), np.maximum(lens - probe, 0.0))
    px, py, _ = graph.interpolate(reps, at)
    off = np.asarray(graph.geom_offsets, np.int64)
    end = np.where(leaving, off[reps], off[reps + 1] - 1)
    gxy = np.asarray(graph.geom_xy, np.float64)
    theta = np.arctan2(py - gxy[end, 1], px - gxy[end, 0])
    # entry road, road taken
    ri = rev[e_in]
    entry = np.where((ri >= 0) & (eu[np.maximum(ri, 0)] == node), ri, e_in)
    is_entry = reps == entry[lab]
    is_exit = reps == e_out[lab]
    valid = (np.bincount(lab[is_entry], minlength=m) == 1) & (
        np.bincount(lab[is_exit], minlength=m) == 1
    )
    back = np.zeros(m)
    back[lab[is_entry]] = theta[is_entry]
    alpha = np.mod(theta - back[lab], 2 * np.pi)  # counter-clockwise from the entry road
    alpha[alpha <= 1e-9] = 2 * np.pi
    alpha[is_entry] = 2 * np.pi  # the entry road comes last (a U-turn)
    a_exit = np.zeros(m)
    a_exit[lab[is_exit]] = alpha[is_exit]
    before = ~is_exit & (alpha < a_exit[lab])
    t_in = 1 + np.bincount(lab[before], minlength=m)
    rel = wrap_deg(np.degrees(theta - back[lab] - np.pi))
    rel[is_entry & is_exit] = -180.0  # U-turn onto the entry road
    o_in = np.full(m, np.nan)
    o_in[lab[is_exit]] = rel[is_exit]
    turn[inner] = np.where(valid, t_in, 0)
    ours[inner] = np.where(valid, o_in, np.nan)
    rest = ~is_exit & ~is_entry & valid[lab]
    lab_r = inner[lab[rest]]  # event number
    order = np.lexsort((alpha[rest], lab_r))
    values = _deg32(rel[rest][order])
    offsets = np.zeros(n_ev + 1, np.int32)
    np.cumsum(np.bincount(lab_r, minlength=n_ev), out=offsets[1:])
    return turn, ours, offsets, values


def _deg32(a: np.ndarray) -> np.ndarray:
    """Angles in [-180, 180) as float32 (a value that rounds up to 180 becomes -180)."""
    out = np.asarray(a, np.float64).astype(np.float32)
    out[out >= 180.0] = -180.0
    return out


def _next_event(node_s: np.ndarray, s: np.ndarray, lookahead: float, behind: float = 0.0):
    """Index of the next event at or ahead of ``s`` (−1 for none) and its distance.

    An event up to ``behind`` metres behind ``s`` still counts, at distance 0.
    """
    j = np.searchsorted(node_s, s - behind - _TOL, side="left")
    has = j < len(node_s)
    jj = np.where(has, j, 0)
    d = np.where(has, node_s[jj] - s if len(node_s) else 0.0, np.nan)
    d = np.maximum(d, 0.0)
    within = has & (d <= lookahead + _TOL)
    d = np.minimum(d, lookahead)
    return np.where(within, jj, -1), np.where(within, d, np.nan)


def _list_column(
    offsets: np.ndarray, values: np.ndarray, take: np.ndarray
) -> pd.arrays.ArrowExtensionArray:
    """Gather per-event float32 lists into a list<float32> column (null where take < 0)."""
    if len(offsets) <= 1:
        arr = pa.nulls(len(take), type=pa.list_(pa.float32()))
    else:
        ev = pa.ListArray.from_arrays(
            pa.array(offsets, pa.int32()), pa.array(values, type=pa.float32())
        )
        idx = pa.array(np.where(take >= 0, take, 0), type=pa.int64(), mask=take < 0)
        arr = ev.take(idx)
    return pd.arrays.ArrowExtensionArray(arr)


def features_along_route(
    graph,
    route_edges: np.ndarray,
    s: np.ndarray,
    config: ExtractConfig = ExtractConfig(),  # noqa: B008 - frozen, immutable default
    *,
    edge_free_flow_kmh: np.ndarray | None = None,
    route: RouteGeometry | None = None,
) -> pd.DataFrame:
    """The 15 map features at along-route distances.

    Parameters
    ----------
    graph
        A :class:`~mapfeat.graph.RoadGraph`.
    route_edges
        Edge **indices** in driving order (consecutive edges share a node).
    s
        Along-route distances in metres from the start of ``route_edges[0]``, each within
        ``[0, route length]``.
    config
        Extraction parameters.
    edge_free_flow_kmh
        Optional float[E] free-flow speed per edge index (NaN where unknown), e.g. the
        fleet medians; rows on such edges take it instead of the geometric value.
    route
        The prebuilt route geometry of ``route_edges`` (saves rebuilding it).

    Returns
    -------
    pandas.DataFrame
        One row per ``s``, the 15 feature columns (``FEATURE_COLUMNS``) plus ``edge_id``
        (the persistent id of the edge at ``s``). Distances, headings, speeds and curvature
        are float32 (NaN is NULL); ``turn_number`` is int16; ``other_roads_heading_deg``
        is a list<float32> column (null when no intersection with a known exit is within
        the look-ahead).

    Raises
    ------
    ExtractError
        If the route is broken or a distance lies off the route.
    """
    R = build_route(graph, route_edges) if route is None else route
    s = np.asarray(s, dtype=np.float64).ravel()
    if len(s) and (not np.isfinite(s).all() or s.min() < -1e-3 or s.max() > R.length + 1e-3):
        bad = s[~np.isfinite(s) | (s < -1e-3) | (s > R.length + 1e-3)][0]
        raise ExtractError(f"along-route distance {bad:.3f} m is off the route [0, {R.length:.3f}]")
    s = np.clip(s, 0.0, R.length)
    L = config.lookahead_m
    cols: dict[str, np.ndarray] = {}

    # 1. distances to node events ahead (the route's nodes sorted by s once)
    nodes = R.node_index
    road_count = np.asarray(graph.node_road_count)[nodes]
    is_int = road_count >= config.intersection_min_roads
    flags = {
        "dist_intersection_m": is_int,
        "dist_traffic_light_m": np.asarray(graph.node_traffic_signals, bool)[nodes],
        "dist_pedestrian_crossing_m": np.asarray(graph.node_crossing, bool)[nodes],
        "dist_yield_sign_m": np.asarray(graph.node_give_way, bool)[nodes],
    }
    next_int = None
    for name, flag in flags.items():
        idx, d = _next_event(R.node_s[flag], s, L, config.node_pass_m)
        cols[name] = d.astype(np.float32)
        if name == "dist_intersection_m":
            where = np.nonzero(flag)[0]
            next_int = where[np.maximum(idx, 0)] if len(where) else np.zeros(len(s), np.int64)
            next_int = np.where(idx >= 0, next_int, -1)

    # 2. speeds
    k = R.edge_at(s)
    eidx = R.edges[k]
    limit = np.asarray(graph.edge_speed_limit, np.float64)[eidx]
    cols["speed_limit_kmh"] = limit.astype(np.float32)
    d_c, kap = route_curvature(R, config)
    h = d_c[1] - d_c[0] if len(d_c) > 1 else 1.0
    m = int(np.ceil(config.free_flow_window_m / h - 1e-9))
    kmax = np.interp(s, d_c, forward_max(kap, m))
    with np.errstate(divide="ignore"):
        curve_speed = np.sqrt(config.a_lat_mps2 / kmax) * 3.6
    free = np.minimum(limit, curve_speed)
    if edge_free_flow_kmh is not None:
        fleet = np.asarray(edge_free_flow_kmh, np.float64)[eidx]
        free = np.where(np.isfinite(fleet), fleet, free)
    cols["free_flow_speed_kmh"] = free.astype(np.float32)

    # 3. curvature
    cols["curvature_1pm"] = np.interp(s, d_c, kap).astype(np.float32)

    # 4.-5. turn at the next intersection
    events = np.nonzero(is_int)[0]
    turn_e, ours_e, oth_off, oth_val = intersection_turns(
        graph, R, events, config.road_heading_probe_m
    )
    pos = np.searchsorted(events, next_int)  # event number of each row's intersection
    valid = next_int >= 0
    pos = np.where(valid, pos, 0)
    known = valid & (turn_e[pos] > 0) if len(events) else np.zeros(len(s), bool)
    if len(events):
        cols["turn_number"] = np.where(known, turn_e[pos], 0).astype(np.int16)
        cols["our_road_heading_deg"] = _deg32(np.where(known, ours_e[pos], np.nan))
    else:
        cols["turn_number"] = np.zeros(len(s), np.int16)
        cols["our_road_heading_deg"] = np.full(len(s), np.nan, np.float32)
    other_col = _list_column(oth_off, oth_val, np.where(known, pos, -1))

    # 6. heading of the route ahead relative to the current heading
    theta0 = R.heading_at(s, config.heading_chord_m)
    for x in FUTURE_HEADING_M:
        sx = s + x
        ok = sx <= R.length + _TOL
        rel = wrap_deg(
            np.degrees(R.heading_at(np.minimum(sx, R.length), config.heading_chord_m) - theta0)
        )
        cols[f"future_heading_{x}m_deg"] = _deg32(np.where(ok, rel, np.nan))

    cols["other_roads_heading_deg"] = other_col
    data = {"edge_id": np.asarray(graph.edge_id, np.int64)[eidx]}
    data.update((name, cols[name]) for name in FEATURE_COLUMNS)
    return pd.DataFrame(data, copy=False)
