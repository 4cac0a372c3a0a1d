"""The matcher's third phase: every fix placed along the decoded route, and ``prob``.

Each fix (kept or thinned) gets a position on the matched route by a monotone fit
along it (:func:`place`): its own nearest candidate on the route near its kept
neighbours, smoothed with a random-acceleration prior, then an isotonic (non-decreasing
in time) regression per piece of route; with an odometer (the CAN log, the GPS speed,
or a dense trace's own steps) the fit is dead reckoning
(:func:`mapfeat.match.odometry.fit_along_route`). ``prob`` is the route's posterior
near the fix times the chance that the placement's error along the route keeps it
between its edge's ends, lowered near the graph's boundary.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

# at module level: scipy.optimize takes ~0.25 s to import, which the first trace
# matched paid when this was imported inside the along-route fit
from scipy.optimize import isotonic_regression
from scipy.special import ndtr

from mapfeat.match.config import MATCHED_COLUMNS
from mapfeat.match.lattice import Decoded
from mapfeat.match.observe import Observation, to_datetime
from mapfeat.match.odometry import (
    DeadReckoning,
    check_can,
    dead_reckoning,
    fit_along_route,
    route_grid,
)
from mapfeat.match.stops import stop_before_nodes

__all__ = ["Placement", "place", "matched_frame", "empty_matched", "route_frame"]


@dataclass(frozen=True)
class Placement:
    """Every valid fix's place on the route (time order, as ``Fixes``).

    Attributes
    ----------
    edge
        Edge index (-1: unmatched), int64[m].
    offset, px, py, dist
        Offset along the edge (m), snapped position (graph projection, m) and distance
        from the fix (m); NaN where unmatched.
    segment
        Segment (-1: unmatched), int64[m].
    prob
        Probability that the fix is on its edge, float64[m].
    can_offset
        The CAN clock's offset used (s; read the CAN at t + offset), or ``None``.
    notes
        Warnings (one line each): a CAN log dropped or converted.
    """

    edge: np.ndarray
    offset: np.ndarray
    px: np.ndarray
    py: np.ndarray
    dist: np.ndarray
    segment: np.ndarray
    prob: np.ndarray
    can_offset: float | None
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class _Route:
    """The decoded routes laid end to end: each step's along-route distance."""

    edges: np.ndarray  # every route's edges, concatenated
    base: np.ndarray  # first row of each segment's route, and the total at the end
    cum: np.ndarray  # along-route distance at each edge's start (and the end)
    s_step: np.ndarray  # each step's along-route distance

    @classmethod
    def of(cls, dec: Decoded, edge_len: np.ndarray) -> _Route:
        allr = np.concatenate([np.asarray(r, dtype=np.int64) for r in dec.routes])
        base = np.zeros(len(dec.routes) + 1, dtype=np.int64)
        np.cumsum([len(r) for r in dec.routes], out=base[1:])
        cum = np.zeros(len(allr) + 1)
        np.cumsum(edge_len[allr], out=cum[1:])
        rows = np.arange(len(dec.state))
        s_k = cum[base[dec.segment] + dec.route_pos] + dec.layers.offset[rows, dec.state]
        return cls(allr, base, cum, s_k)


def place(
    graph, edge_len, stop_node, config, obs: Observation, dec: Decoded, extent=None
) -> Placement:
    """Place every fix with candidates on the decoded route.

    Parameters
    ----------
    graph
        The ``RoadGraph``.
    edge_len
        Edge lengths (m).
    stop_node
        Whether each node is one a car waits before (signal, sign, crossing).
    config
        The :class:`~mapfeat.match.config.MatchConfig`.
    obs, dec
        The observation and the decoded lattice.
    extent
        The graph's ``(xmin, ymin, xmax, ymax)`` (m): ``prob`` is lowered near it.

    Returns
    -------
    Placement
        Per valid fix.
    """
    m = obs.fixes.m
    steps = dec.steps
    nk = len(steps.kept)
    post = _route_posterior(dec.posterior, dec.layers.edge, dec.segment, dec.routes, dec.route_pos)
    f_seg = np.full(m, -1, dtype=np.int64)
    f_prob = np.full(m, np.nan)
    f_seg[steps.kept] = dec.segment
    f_prob[steps.kept] = post
    fixes = np.flatnonzero(obs.cands.has)
    thinned = np.setdiff1d(fixes, steps.kept, assume_unique=True)
    if len(thinned):
        a = np.clip(np.searchsorted(steps.kept, thinned) - 1, 0, nk - 1)
        b = np.minimum(a + 1, nk - 1)
        b = np.where(dec.segment[b] == dec.segment[a], b, a)
        f_seg[thinned] = dec.segment[a]
        f_prob[thinned] = np.minimum(post[a], post[b])
    mid_chosen = (
        dec.uturn_mid[np.arange(nk - 1), dec.state[:-1], dec.state[1:]]
        if nk > 1
        else np.zeros(0, dtype=bool)
    )
    route = _Route.of(dec, edge_len)
    # each fix's placement error along the route, as a fraction of sigma
    s, sg, offset, notes, linked, dr_along = _fit(
        graph, stop_node, config, obs, dec, route, fixes, mid_chosen
    )
    along = np.full(m, config.placement.along_sigma_gps)
    along[fixes[linked]] = dr_along
    r0 = route.base[sg]
    r1 = route.base[sg + 1] - 1
    k = np.clip(np.searchsorted(route.cum, s, side="left") - 1, r0, r1)  # a node: edge in
    e = route.edges[k]
    off = np.clip(s - route.cum[k], 0.0, edge_len[e])
    px, py, _ = graph.interpolate(e, off)
    f_e = np.full(m, -1, dtype=np.int64)
    f_o, f_px, f_py, f_d = (np.full(m, np.nan) for _ in range(4))
    f_e[fixes], f_o[fixes], f_px[fixes], f_py[fixes] = e, off, px, py
    f_d[fixes] = np.hypot(obs.fixes.x[fixes] - px, obs.fixes.y[fixes] - py)
    # prob: that the fix is on its edge = the route is right there (the posterior)
    # x its placement along the route is on this side of the edge's end nodes
    on = f_e >= 0
    f_prob[on] *= _side_probability(f_o[on], edge_len[f_e[on]], obs.sigma * along[on])
    p_out = config.placement.boundary_prior
    if extent is not None and p_out > 0 and on.any():
        fx = obs.fixes
        f_prob[on] *= _inside_probability(fx.x[on], fx.y[on], f_d[on], extent, obs.sigma, p_out)
    return Placement(f_e, f_o, f_px, f_py, f_d, f_seg, f_prob, offset, notes)


@dataclass(frozen=True)
class _Along:
    """Each fix's observed along-route distance, before the fit."""

    s: np.ndarray  # the observation (m along the concatenated routes)
    weight: np.ndarray  # 1: a fix near the route; 0.05: an outlier; 1e-3: none there
    piece: np.ndarray  # piece of the fit (segments, cut at mid-edge U-turns)
    segment: np.ndarray
    spans: list  # (start, end) of each piece in ``s``


def _fit(graph, stop_node, config, obs, dec, route: _Route, fixes, mid_chosen):
    """The along-route distance of each of ``fixes`` (time order, kept and thinned), its
    segment, the CAN clock's offset found (s; or ``None``), the warnings, which of the
    fixes the dead-reckoning fit linked to a neighbour by an odometer, and their error
    along the route (a fraction of σ_z).

    The monotone fit (isotonic regression, after a random-acceleration smoother) of the
    observations of :func:`_observe_along` per piece: standing fixes pool into the
    stop's mean, and no fix is placed behind the one before it; then, with an odometer,
    the dead-reckoning fit; then stops moved before stop nodes."""
    ob = _observe_along(obs, dec, route, fixes, mid_chosen, config.placement)
    t = obs.fixes.t[fixes]
    fit = ob.s.copy()
    q = config.placement.smooth_accel_psd
    for i0, i1 in ob.spans:
        if i1 - i0 > 1:
            y_, w_, ti = ob.s[i0:i1], ob.weight[i0:i1], t[i0:i1]
            if q > 0 and i1 - i0 > 3 and (np.diff(ti) > 0).all():
                y_ = _whittaker(ti, y_, w_ / (obs.sigma * obs.sigma), q)
            fit[i0:i1] = isotonic_regression(y_, weights=w_).x
    dr, ocfg, dr_along, offset, notes = _odometer(obs, config, fixes, fit, ob)
    snap = config.stops.stop_snap_m
    # along-route position of every stop node the route passes (an edge's end)
    cum = route.cum
    stop_s = cum[1:][stop_node[graph.edge_v[route.edges]]] if snap > 0 else cum[:0]
    grids: dict = {}
    linked_all = np.zeros(len(fixes), dtype=bool)
    for i0, i1 in ob.spans:
        if i1 - i0 <= 1:
            continue
        ti = t[i0:i1]
        increasing = bool((np.diff(ti) > 0).all())
        if dr is not None and i1 - i0 > 3 and increasing:
            sgi = int(ob.segment[i0])
            if sgi not in grids:
                e0, e1 = int(route.base[sgi]), int(route.base[sgi + 1])
                grids[sgi] = route_grid(
                    graph, route.edges[e0:e1], cum[e0 : e1 + 1], config.odometry.corner_sigma_m
                )
            fi = fixes[i0:i1]
            x, y = obs.fixes.x[fi], obs.fixes.y[fi]
            w_ = ob.weight[i0:i1]
            fit[i0:i1] = isotonic_regression(
                fit_along_route(fit[i0:i1], ti, x, y, w_, dr, fi, grids[sgi], ocfg), weights=w_
            ).x
            link = np.diff(dr.odo_gap[fi]) == 0  # fixes the odometer links to a neighbour
            linked_all[i0:i1] = np.r_[link, False] | np.r_[False, link]
        # the ends stay where the HMM put them at most (so the route's first and last
        # edges hold a fix; lowering the first / raising the last keeps it monotone)
        fit[i0] = min(fit[i0], ob.s[i0])
        fit[i1 - 1] = max(fit[i1 - 1], ob.s[i1 - 1])
        if snap > 0 and len(stop_s) and i1 - i0 > 2 and increasing:
            # the fit's own speed (no CAN here); the smooth fit creeps off a second or
            # two before the car leaves, so "standing" is < 0.6 m/s
            v = np.gradient(fit[i0:i1], ti)
            fit[i0:i1] = stop_before_nodes(
                ti, fit[i0:i1], v, stop_s, snap, config.stops.stop_gap_m, v_stop=0.6
            )
    return fit, ob.segment, offset, notes, linked_all, dr_along


def _observe_along(obs, dec, route: _Route, fixes, mid_chosen, pc) -> _Along:
    """Each fix observed along the route: at its own nearest candidate on the route
    between its kept neighbours (widened by ``smooth_window_m``), weight 1 (0.05 when
    farther than 3σ from it: an outlier); a fix without one at the constant-speed
    position in time between them, weight 10⁻³; a kept fix where the HMM put it. A
    mid-edge U-turn cuts the fit (the route's edge sequence there holds a stretch that
    is not driven): fixes between its two steps stay near the step before it."""
    c = obs.cands
    kept, ht, seg = dec.steps.kept, dec.steps.t, dec.segment
    nk = len(kept)
    allr, base, cum, s_k = route.edges, route.base, route.cum, route.s_step
    nr = len(allr)
    a = np.clip(np.searchsorted(kept, fixes, side="right") - 1, 0, nk - 1)
    b = np.minimum(a + 1, nk - 1)
    b = np.where(seg[b] == seg[a], b, a)
    sg = seg[a]
    r0, r1 = base[sg], base[sg + 1] - 1
    # pieces of the fit: segments, cut at mid-edge U-turns
    umid = np.zeros(nk, dtype=np.int64)
    if nk > 1:
        np.cumsum(mid_chosen, out=umid[1:])
        turn = mid_chosen[np.minimum(a, nk - 2)] & (b > a)
        b = np.where(turn, a, b)
    piece = sg * (int(umid[-1]) + 1) + umid[a]
    w = pc.smooth_window_m
    lo = np.minimum(s_k[a], s_k[b]) - w
    hi = np.maximum(s_k[a], s_k[b]) + w
    rlo = np.clip(np.searchsorted(cum, lo, side="right") - 1, r0, r1)
    rhi = np.clip(np.searchsorted(cum, hi, side="right") - 1, r0, r1)
    # default observation: constant speed in time between the kept neighbours
    dtk = ht[b] - ht[a]
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(dtk > 0, np.clip((obs.fixes.t[fixes] - ht[a]) / dtk, 0.0, 1.0), 0.0)
    obs_s = s_k[a] + frac * (s_k[b] - s_k[a])
    wgt = np.full(len(fixes), 1e-3)
    # each fix's candidates whose edge is on the route within [rlo, rhi]
    nc = c.first[fixes + 1] - c.first[fixes]
    tot = int(nc.sum())
    if tot:
        cf = np.repeat(np.arange(len(fixes)), nc)
        cidx = np.repeat(c.first[fixes] - (np.cumsum(nc) - nc), nc) + np.arange(tot)
        ce = c.edge[cidx]
        big = np.int64(nr + 1)
        okey = np.sort(allr * big + np.arange(nr, dtype=np.int64))
        p = np.searchsorted(okey, ce * big + rlo[cf])
        pcl = np.minimum(p, nr - 1)
        hit = (p < nr) & (okey[pcl] // big == ce) & (okey[pcl] % big <= rhi[cf])
        hc = np.flatnonzero(hit)
        if len(hc):
            # candidates come sorted by distance per fix: the first hit is the nearest
            _, fi = np.unique(cf[hc], return_index=True)
            sel = hc[fi]
            row = cf[sel]
            obs_s[row] = cum[okey[pcl[sel]] % big] + c.offset[cidx[sel]]
            wgt[row] = np.where(c.dist[cidx[sel]] <= 3.0 * obs.sigma, 1.0, 0.05)
    # a kept fix is observed where the HMM put it
    is_kept = kept[a] == fixes
    obs_s[is_kept] = s_k[a[is_kept]]
    wgt[is_kept] = np.maximum(wgt[is_kept], 1.0)
    cuts = np.r_[0, np.flatnonzero(np.diff(piece)) + 1, len(obs_s)]
    spans = list(zip(cuts[:-1].tolist(), cuts[1:].tolist(), strict=True))
    return _Along(obs_s, wgt, piece, sg, spans)


def _odometer(obs, config, fixes, fit, ob: _Along):
    """The dead reckoning the fit uses, its noise configuration and along-route error
    (a fraction of σ_z), the CAN clock's offset and the CAN checks' warnings.

    With a CAN log: checked against the monotone fit (unit, clock offset, fit) and read
    at the shifted times, or dropped. Without CAN or a GPS speed, in a dense trace: the
    fit's own steps along the route. The GPS bias hardly changes between two fixes, so
    they are nearly free of it, and the fit can carry the bias it sees across the road
    before a turn into the position along the road after it."""
    oc, pc = config.odometry, config.placement
    t = obs.fixes.t
    dr, offset, notes = obs.dr, None, ()
    if obs.odometer is not None:
        ok = ob.weight >= 1.0  # the reliable fixes
        odom, offset, notes = check_can(
            obs.odometer, t[fixes[ok]], fit[ok], ob.piece[ok], config.can
        )
        if odom is None:  # dropped: as without a CAN log
            dr = _gps_speed_dead_reckoning(obs, oc)
        elif offset is not None or odom is not obs.odometer:
            dr = odom.at(t + (offset or 0.0))
    if (
        dr is None
        and oc.enabled
        and oc.gps_odometer_max_dt_s > 0
        and len(fixes) > 3
        and float(np.median(np.diff(t[fixes]))) <= oc.gps_odometer_max_dt_s
    ):
        own = replace(oc, rel=oc.gps_odometer_rel, abs_m=oc.gps_odometer_abs_m)
        dr = _own_odometer(len(t), fixes, fit, ob.piece)
        return dr, own, pc.along_sigma_own_odometer, offset, notes
    return dr, oc, pc.along_sigma_dead_reckoning, offset, notes


def _inside_probability(x, y, d, extent, sigma: float, p_out: float) -> np.ndarray:
    """Probability that the fix's road is the matched one (at ``d`` m), not a road
    beyond the graph's ``extent``: such a road, present with prior ``p_out``, lies at
    least the fix's distance from the extent away (0 for a fix outside it); the two
    compete by their Gaussian emissions of ``sigma``."""
    x0, y0, x1, y1 = extent
    inside = np.minimum.reduce([x - x0, x1 - x, y - y0, y1 - y])
    b = np.maximum(inside, 0.0)
    e_m = np.exp(-0.5 * (d / sigma) ** 2)
    e_out = p_out * np.exp(-0.5 * (b / sigma) ** 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(e_m + e_out > 0, e_m / (e_m + e_out), 0.0)


def _gps_speed_dead_reckoning(obs: Observation, oc):
    """Dead reckoning from the trace's own GPS speed, if it has one (the CAN dropped)."""
    f = obs.fixes
    if not oc.enabled or f.speed_kmh is None or f.m < 2:
        return None
    return dead_reckoning(f.t, gps_speed_kmh=f.speed_kmh)


def _own_odometer(m: int, fixes: np.ndarray, fit: np.ndarray, piece: np.ndarray):
    """A dead reckoning of ``m`` fixes whose odometer is the along-route fit ``fit`` of
    ``fixes``: known between fixes of one piece of the fit, unknown across pieces and
    at fixes outside ``fixes``."""
    odo = np.zeros(m)
    gap = 2 * np.arange(m, dtype=np.int64) + 1 + 2 * (int(piece.max()) + 1)
    odo[fixes] = fit
    gap[fixes] = 2 * np.asarray(piece, dtype=np.int64)
    return DeadReckoning(odo, gap, None, None, per_step=True)


def _whittaker(t: np.ndarray, y: np.ndarray, w: np.ndarray, q: float) -> np.ndarray:
    """Smooth ``y(t)`` (along-route distances) with a random-acceleration prior:
    minimise ``sum w (s - y)^2 + sum a^2 m / q``, where ``a`` is the second divided
    difference of ``s`` (acceleration, m/s^2) at each inner sample and ``m`` its time
    span: a pentadiagonal system, solved by banded Cholesky in O(n). Times must
    increase strictly (the caller skips segments with repeated times)."""
    from scipy.linalg import solveh_banded

    n = len(y)
    h = np.diff(t)
    hl, hr = h[:-1], h[1:]
    mid = 0.5 * (hl + hr)
    cm = 1.0 / (hl * mid)
    cp = 1.0 / (hr * mid)
    c0 = -(cm + cp)
    g = mid / q
    d0 = np.array(w, dtype=np.float64)
    d1 = np.zeros(n - 1)
    d2 = np.zeros(n - 2)
    d0[:-2] += g * cm * cm
    d0[1:-1] += g * c0 * c0
    d0[2:] += g * cp * cp
    d1[:-1] += g * cm * c0
    d1[1:] += g * c0 * cp
    d2 += g * cm * cp
    ab = np.zeros((3, n))
    ab[0, 2:] = d2
    ab[1, 1:] = d1
    ab[2] = d0
    try:
        return solveh_banded(ab, w * y, check_finite=False)
    except (np.linalg.LinAlgError, ValueError):
        return y


def _route_posterior(post, CE, seg, routes, route_pos) -> np.ndarray:
    """Per kept step, the posterior mass of its candidates on the matched route from the
    edge before the previous step's to the edge after the next step's: that the route
    is right there, whichever of its edges the step is on (near a node the posterior
    splits between the two edges of one road; the placement along the route decides
    between them)."""
    nk = len(seg)
    allr = np.concatenate([np.asarray(r, dtype=np.int64) for r in routes])
    nr = len(allr)
    base = np.zeros(len(routes), dtype=np.int64)
    np.cumsum([len(r) for r in routes[:-1]], out=base[1:])
    ridx = base[seg] + route_pos
    lo, hi = ridx.copy(), ridx.copy()
    if nk > 1:
        same = seg[1:] == seg[:-1]
        lo[1:] = np.where(same, np.minimum(ridx[:-1], ridx[1:]), ridx[1:])
        hi[:-1] = np.where(same, np.maximum(ridx[1:], ridx[:-1]), ridx[:-1])
    # and one edge beyond: a step near a node has its mass split with the next edge
    ends = base + np.array([len(r) for r in routes], dtype=np.int64) - 1
    lo, hi = np.maximum(lo - 1, base[seg]), np.minimum(hi + 1, ends[seg])
    big = np.int64(nr + 1)
    okey = np.sort(allr * big + np.arange(nr, dtype=np.int64))
    ce = np.where(CE >= 0, CE, 0)
    p = np.searchsorted(okey, ce * big + lo[:, None])
    pc = np.minimum(p, nr - 1)
    on = (CE >= 0) & (p < nr) & (okey[pc] // big == ce) & (okey[pc] % big <= hi[:, None])
    return np.clip((post * on).sum(axis=1), 0.0, 1.0)


def _side_probability(offset: np.ndarray, length: np.ndarray, sd: np.ndarray) -> np.ndarray:
    """Probability that a position placed at ``offset`` on an edge of ``length``, with
    a Gaussian error of ``sd`` along the route (0: none), is on that edge (between its
    ends)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        p = ndtr(offset / sd) + ndtr((length - offset) / sd) - 1.0
    return np.where(sd > 0, np.clip(p, 0.0, 1.0), 1.0)


# ---------------------------------------------------------------------- output frames
def _ts_column(trace: pd.DataFrame) -> pd.Series:
    # the Series itself, not .to_numpy(): that is an object array of Timestamps, ~8 ms
    # to build and parse back on a few thousand fixes
    return to_datetime(trace["ts"]).rename(None)


def _fill_segments(segv: np.ndarray, ts_us: np.ndarray) -> np.ndarray:
    """Unmatched fixes take the segment of the matched fix before them in time (or 0)."""
    nat = np.iinfo(np.int64).min
    order = np.argsort(np.where(ts_us == nat, np.iinfo(np.int64).max, ts_us), kind="stable")
    s = segv[order]
    idx = np.where(s >= 0, np.arange(len(s)), -1)
    np.maximum.accumulate(idx, out=idx)
    filled = np.where(idx >= 0, s[np.maximum(idx, 0)], 0)
    # before the first matched fix: the first segment
    out = np.empty_like(segv)
    out[order] = np.maximum(filled, 0)
    return out


def _reasons(segv: np.ndarray, reasons: tuple) -> pd.Series:
    r = np.asarray([None, *reasons[1:]], dtype=object)
    return pd.Series(r[np.clip(segv, 0, len(r) - 1)], dtype="string")


def empty_matched(trace: pd.DataFrame, n: int) -> pd.DataFrame:
    """The matched frame of a trace with no fix matched.

    Parameters
    ----------
    trace
        The trace.
    n
        Its rows.

    Returns
    -------
    pandas.DataFrame
        All NULL positions, segment 0.
    """
    nan = np.full(n, np.nan)
    return pd.DataFrame(
        {
            "ts": _ts_column(trace),
            "edge_id": pd.array([pd.NA] * n, dtype="Int64"),
            "offset_m": nan,
            "snap_lat": nan.copy(),
            "snap_lon": nan.copy(),
            "dist_m": nan.copy(),
            "segment": np.zeros(n, dtype=np.int32),
            "prob": nan.copy(),
            "break_reason": pd.Series([pd.NA] * n, dtype="string"),
        },
        columns=list(MATCHED_COLUMNS),
    )


def matched_frame(graph, edge_ids, trace, obs: Observation, pl: Placement, reasons) -> pd.DataFrame:
    """One row per input fix, in input order.

    Parameters
    ----------
    graph
        The ``RoadGraph`` (for the snapped points' lon/lat).
    edge_ids
        The graph's ``edge_id`` per edge index.
    trace
        The input trace.
    obs, pl
        The observation and the placement.
    reasons
        ``break_reason`` per segment.

    Returns
    -------
    pandas.DataFrame
        The columns of ``MATCHED_COLUMNS``.
    """
    fx = obs.fixes
    n, vidx = fx.n, fx.order
    edge = np.full(n, -1, dtype=np.int64)
    off, dist, slat, slon, prob = (np.full(n, np.nan) for _ in range(5))
    segv = np.full(n, -1, dtype=np.int64)
    ok = pl.edge >= 0
    rows = vidx[ok]
    edge[rows] = edge_ids[pl.edge[ok]]
    off[rows] = pl.offset[ok]
    dist[rows] = pl.dist[ok]
    if ok.any():
        lo, la = graph.to_lonlat(pl.px[ok], pl.py[ok])
        slon[rows] = lo
        slat[rows] = la
    prob[rows] = pl.prob[ok]
    segv[vidx] = pl.segment
    segv = _fill_segments(segv, fx.ts_us)
    eid = pd.array(np.where(edge >= 0, edge, 0), dtype="Int64")
    eid[edge < 0] = pd.NA
    return pd.DataFrame(
        {
            "ts": _ts_column(trace),
            "edge_id": eid,
            "offset_m": off,
            "snap_lat": slat,
            "snap_lon": slon,
            "dist_m": dist,
            "segment": segv.astype(np.int32),
            "prob": prob,
            "break_reason": _reasons(segv, reasons),
        },
        columns=list(MATCHED_COLUMNS),
    )


def route_frame(routes, edge_ids) -> pd.DataFrame:
    """``segment``, ``seq``, ``edge_id`` of every edge driven.

    Parameters
    ----------
    routes
        Edge indices per segment.
    edge_ids
        The graph's ``edge_id`` per edge index.

    Returns
    -------
    pandas.DataFrame
        The route table.
    """
    if not routes:
        return pd.DataFrame(
            {
                "segment": pd.Series([], dtype=np.int32),
                "seq": pd.Series([], dtype=np.int32),
                "edge_id": pd.Series([], dtype=np.int64),
            }
        )
    seg = np.concatenate([np.full(len(r), s, dtype=np.int32) for s, r in enumerate(routes)])
    seq = np.concatenate([np.arange(len(r), dtype=np.int32) for r in routes])
    eid = np.concatenate([edge_ids[np.asarray(r, dtype=np.int64)] for r in routes])
    return pd.DataFrame({"segment": seg, "seq": seq, "edge_id": eid})
