"""Matching one GPS trace onto a ``RoadGraph``: candidates, HMM, route, output frames."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import pandas as pd
from numpy.lib.stride_tricks import sliding_window_view

# at module level: scipy.optimize takes ~0.25 s to import, which the first trace
# matched paid when this was imported inside the along-route fit
from scipy.optimize import isotonic_regression
from scipy.special import ndtr

from mapfeat.errors import EmptyGraphError, InputError, MatchError
from mapfeat.match.config import MATCHED_COLUMNS, MatchConfig, MatchResult
from mapfeat.match.hmm import posterior_matrix, viterbi
from mapfeat.match.odometry import (
    DeadReckoning,
    can_clock_offset,
    can_odometer,
    can_times,
    dead_reckoning,
    fit_along_route,
    route_grid,
)
from mapfeat.match.routing import LineGraph
from mapfeat.match.stops import stop_before_nodes, stop_nodes

__all__ = ["Matcher", "match_trace"]

_MAD = 1.4826
_BLOCK = 2048  # HMM steps per block of transition computation (bounds memory)
_LN2 = math.log(2.0)


def match_trace(
    graph, trace: pd.DataFrame, config: MatchConfig | None = None, can: pd.DataFrame | None = None
) -> MatchResult:
    """Map-match one GPS trace (Newson & Krumm HMM with Viterbi and posteriors).

    Parameters
    ----------
    graph
        A ``mapfeat.graph.RoadGraph``.
    trace
        Fixes with ``ts`` (datetime64, UTC), ``lat``, ``lon`` (WGS84 degrees) and
        optionally ``accuracy_m`` and ``speed_kmh`` (the GPS's own speed: an odometer
        when there is no ``can``). Order and duplicates are allowed: fixes are matched
        in time order (stable) and reported in input order. A fix with NaN/NaT or out of
        range coordinates, or with no road within its search radius, is reported with a
        NULL ``edge_id``.
    config
        Matcher parameters (default ``MatchConfig()``).
    can
        The drive's CAN log (``ts``, ``speed_kmh``, optionally ``steering_deg``).
        Dead reckoning from it places the fixes along the matched route
        (``MatchConfig.odometry``; :mod:`mapfeat.match.odometry`); the route itself is
        the HMM's either way.

    Returns
    -------
    MatchResult
        ``matched`` (one row per input fix) and ``route`` (edges driven per segment).

    Raises
    ------
    EmptyGraphError
        If the graph has no edge.
    InputError
        If ``trace`` lacks the ``ts``, ``lat`` or ``lon`` column, or ``can`` its ``ts`` or
        ``speed_kmh``.
    """
    return Matcher(graph, config).match(trace, can)


class Matcher:
    """A matcher bound to one graph: the turn graph is built once, reused per trace.

    Parameters
    ----------
    graph
        A ``mapfeat.graph.RoadGraph``.
    config
        Matcher parameters.

    Raises
    ------
    EmptyGraphError
        If the graph has no edge.
    """

    def __init__(self, graph, config: MatchConfig | None = None) -> None:
        if len(getattr(graph, "edge_u", ())) == 0:
            raise EmptyGraphError("the road graph has no edge: nothing to match onto")
        config = MatchConfig() if config is None else config
        self.graph = graph
        self.config = config
        self.lines = LineGraph.from_graph(graph, config.uturn_penalty_m)
        self.edge_len = np.asarray(graph.edge_len_xy, dtype=np.float64)
        self.stop_node = stop_nodes(graph)  # nodes a car waits before
        self.edge_ids = np.asarray(graph.edge_id, dtype=np.int64)
        # the nodes' lon/lat box, for the swapped-columns check of every trace (a pass
        # over every node: 6 ms a trace on a 150,000-edge graph)
        ll = np.asarray(graph.node_lonlat, dtype=np.float64)
        self._lonlat_box = (ll.min(axis=0), ll.max(axis=0)) if len(ll) else None
        # build the graph's spatial index for the default radius now, once per matcher
        gxy = np.asarray(graph.geom_xy[:1], dtype=np.float64)
        graph.nearest_edges(gxy[:, 0], gxy[:, 1], config.search_radius_m, k=1)

    # ------------------------------------------------------------------ main entry
    def match(self, trace: pd.DataFrame, can: pd.DataFrame | None = None) -> MatchResult:
        """Match one trace; see :func:`match_trace`.

        Parameters
        ----------
        trace
            The fixes.
        can
            The drive's CAN log, or ``None``.

        Returns
        -------
        MatchResult
            The matched fixes and the route.
        """
        cfg = self.config
        timing = {"candidates_s": 0.0, "routing_s": 0.0, "viterbi_s": 0.0, "output_s": 0.0}
        t0 = time.perf_counter()
        ts_us, lat, lon, acc, spd = _columns(trace)
        n = len(ts_us)
        valid = (
            (ts_us != np.iinfo(np.int64).min)
            & np.isfinite(lat)
            & np.isfinite(lon)
            & (np.abs(lat) <= 90)
            & (np.abs(lon) <= 180)
        )
        vidx = np.flatnonzero(valid)
        vidx = vidx[np.argsort(ts_us[vidx], kind="stable")]
        m = len(vidx)
        _check_not_swapped(self._lonlat_box, lat[vidx], lon[vidx])
        # per valid (time-sorted) fix
        t_s = (ts_us[vidx] - (ts_us[vidx[0]] if m else 0)) / 1e6
        dr = odom = None
        if cfg.odometry and m > 1:
            t_origin = int(ts_us[vidx[0]])
            if can is not None and len(can):
                lack = [c for c in ("ts", "speed_kmh") if c not in can.columns]
                if lack:
                    raise InputError(f"can lacks column(s) {', '.join(lack)} (needs ts, speed_kmh)")
                odom = can_odometer(
                    can_times(can, t_origin),
                    pd.to_numeric(can["speed_kmh"], errors="coerce").to_numpy(np.float64),
                    pd.to_numeric(can["steering_deg"], errors="coerce").to_numpy(np.float64)
                    if "steering_deg" in can.columns
                    else None,
                    steering_ratio=cfg.steering_ratio,
                    wheelbase_m=cfg.wheelbase_m,
                )
                dr = odom.at(t_s) if odom is not None else None
            elif spd is not None:
                dr = dead_reckoning(t_s, gps_speed_kmh=spd[vidx])
        x, y = self.graph.to_xy(lon[vidx], lat[vidx])
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        radius = np.full(m, cfg.search_radius_m)
        if acc is not None:
            a = acc[vidx]
            ok = np.isfinite(a) & (a > 0)
            radius[ok] = np.clip(cfg.accuracy_factor * a[ok], cfg.min_radius_m, cfg.max_radius_m)
        fin = np.isfinite(x) & np.isfinite(y)
        if m and not fin.all():
            radius[~fin] = 0.0
            x = np.where(fin, x, 0.0)
            y = np.where(fin, y, 0.0)
        if m:
            cand = self.graph.nearest_edges(x, y, radius, k=cfg.k)
            c_pt = np.asarray(cand.point, dtype=np.int64)
            keepc = fin[c_pt] if not fin.all() else slice(None)
            c_pt = c_pt[keepc]
            c_edge = np.asarray(cand.edge, dtype=np.int64)[keepc]
            c_dist = np.asarray(cand.dist, dtype=np.float64)[keepc]
            c_off = np.asarray(cand.offset, dtype=np.float64)[keepc]
            c_px = np.asarray(cand.px, dtype=np.float64)[keepc]
            c_py = np.asarray(cand.py, dtype=np.float64)[keepc]
        else:
            c_pt = c_edge = np.zeros(0, dtype=np.int64)
            c_dist = c_off = c_px = c_py = np.zeros(0)
        ncand = np.bincount(c_pt, minlength=m)
        first = np.zeros(m + 1, dtype=np.int64)
        np.cumsum(ncand, out=first[1:])
        has = ncand > 0
        # sigma_z
        if cfg.sigma_z is not None:
            sigma = float(cfg.sigma_z)
        elif has.any():
            sigma = _MAD * float(np.median(c_dist[first[:-1][has]]))
            sigma = float(np.clip(sigma, cfg.sigma_min, cfg.sigma_max))
        else:
            sigma = float(cfg.sigma_min)
        timing["candidates_s"] = time.perf_counter() - t0

        # thinning: keep fixes with candidates, farther than thin_factor*sigma from the last kept
        with_c = np.flatnonzero(has)
        jumps = 0
        if cfg.outlier_skip and cfg.outlier_fix_max_dt_s > 0 and len(with_c) > 2:
            # a lone fix far from both of its neighbours, which lie close together and a
            # few seconds apart, is a GPS jump: no car drives out and back that fast. It
            # is left out of the HMM (and of thinning) and placed on the route
            # afterwards, like a thinned fix (docs/match.md, step 8)
            spk = _fix_spikes(
                t_s[with_c], x[with_c], y[with_c], 6.0 * sigma, cfg.outlier_fix_max_dt_s
            )
            jumps = len(spk)
            if jumps:
                with_c = np.delete(with_c, spk)
        parked = 0
        if cfg.excursion_min_s > 0 and len(with_c) > 4:
            # the car parked and the GPS went on without it (carried away on foot, or
            # drifting): those fixes say nothing about the route (docs/match.md, step 8)
            f = np.flatnonzero(fin)
            exc = np.zeros(m, dtype=bool)
            moved = None
            if odom is not None:  # the wheels say whether the car moved
                # (NaN outside the bus's span; a silent stretch counts nothing)
                moved = np.where(dr.odo_gap % 2 == 0, dr.odo, np.nan)[f]
            exc[f] = _excursions(
                t_s[f],
                x[f],
                y[f],
                cfg.excursion_min_s,
                cfg.excursion_speed_mps,
                cfg.excursion_radius_m,
                odo=moved,
            )
            parked = int(exc.sum())
            if parked:
                with_c = with_c[~exc[with_c]]
        # a raw time gap (between any two consecutive valid fixes) follows this fix
        raw_gaps = np.zeros(m, dtype=np.int64)
        if m > 1:
            np.cumsum(np.diff(t_s) > cfg.max_gap_s, out=raw_gaps[1:])
        gap_after = np.zeros(len(with_c), dtype=bool)
        gap_after[:-1] = np.diff(raw_gaps[with_c]) > 0
        kept = _thin(with_c, x, y, cfg.thin_factor * sigma, gap_after)
        merged = np.zeros(len(kept), dtype=bool)
        if cfg.stop_radius_factor > 0 and cfg.stop_window_s > 0 and len(kept) > 2:
            still, mx, my = _standing(
                t_s[with_c],
                x[with_c],
                y[with_c],
                cfg.stop_window_s,
                cfg.stop_radius_factor * sigma,
                int(cfg.stop_min_fixes),
            )
            if still.any():
                kept, merged = _thin(
                    with_c, x, y, cfg.thin_factor * sigma, gap_after, still=(still, mx, my)
                )
        nk = len(kept)
        # the HMM observation of each kept step: the fix itself, or the centroid and mean
        # time of its cluster (the kept fix and those thinned after it) where the
        # cluster is a stop (merged) or with thin_centroid
        if nk and merged.any():
            label = np.searchsorted(kept, with_c, side="right") - 1
            ccount = np.bincount(label, minlength=nk)
            hx = np.bincount(label, weights=x[with_c], minlength=nk) / ccount
            hy = np.bincount(label, weights=y[with_c], minlength=nk) / ccount
            ht = np.bincount(label, weights=t_s[with_c], minlength=nk) / ccount
            single = ~merged
            # a stop: its median position (robust to GPS outliers)
            bounds = np.searchsorted(with_c, np.r_[kept, with_c[-1] + 1])
            for j in np.flatnonzero(merged).tolist():
                pts = with_c[bounds[j] : bounds[j + 1]]
                hx[j] = np.median(x[pts])
                hy[j] = np.median(y[pts])
            hx = np.where(single, x[kept], hx)
            hy = np.where(single, y[kept], hy)
            ht = np.where(single, t_s[kept], ht)
        else:
            hx, hy, ht = x[kept], y[kept], t_s[kept]
            single = np.ones(nk, dtype=bool)
        stats = {
            "fixes": n,
            "valid": m,
            "with_candidates": int(has.sum()),
            "kept": nk,
            "sigma_z": sigma,
            "parked": parked,
        }
        if nk == 0:
            matched = _empty_matched(trace, n, ts_us)
            return MatchResult(
                matched, _route_frame([], []), {**stats, "beta": math.nan, "segments": 0, **timing}
            )

        outliers_total = 0
        for attempt in (0, 1):
            nk = len(kept)
            # candidates of the kept steps, padded to (steps, kmax): the fix's own for a
            # single-fix step, else queried at the step's centroid
            step_of_pt = np.full(m, -1, dtype=np.int64)
            step_of_pt[kept[single]] = np.flatnonzero(single)
            ksel = np.flatnonzero(step_of_pt[c_pt] >= 0)
            kpt = step_of_pt[c_pt[ksel]]
            k_edge, k_off, k_dist = c_edge[ksel], c_off[ksel], c_dist[ksel]
            k_px, k_py = c_px[ksel], c_py[ksel]
            multi = np.flatnonzero(~single)
            if len(multi):
                q = self.graph.nearest_edges(hx[multi], hy[multi], radius[kept[multi]], k=cfg.k)
                kpt = np.concatenate([kpt, multi[np.asarray(q.point, dtype=np.int64)]])
                k_edge = np.concatenate([k_edge, np.asarray(q.edge, dtype=np.int64)])
                k_off = np.concatenate([k_off, q.offset])
                k_dist = np.concatenate([k_dist, q.dist])
                k_px = np.concatenate([k_px, q.px])
                k_py = np.concatenate([k_py, q.py])
                o = np.argsort(kpt, kind="stable")
                kpt, k_edge, k_off, k_dist, k_px, k_py = (
                    kpt[o],
                    k_edge[o],
                    k_off[o],
                    k_dist[o],
                    k_px[o],
                    k_py[o],
                )
            kcnt = np.bincount(kpt, minlength=nk)
            if (kcnt == 0).any():  # a centroid without candidates: drop that step
                keep = kcnt > 0
                kept, hx, hy, ht, single = (kept[keep], hx[keep], hy[keep], ht[keep], single[keep])
                nk = len(kept)
                remap = np.cumsum(keep) - 1
                kpt = remap[kpt]
                kcnt = kcnt[keep]
            kfirst = np.zeros(nk + 1, dtype=np.int64)
            np.cumsum(kcnt, out=kfirst[1:])
            kmax = max(int(kcnt.max()), 1)
            srow = kpt
            srank = np.arange(len(kpt)) - kfirst[kpt]
            sel = np.arange(len(kpt))
            CE = np.full((nk, kmax), -1, dtype=np.int64)
            CO = np.zeros((nk, kmax))
            CD = np.full((nk, kmax), np.inf)
            CI = np.full((nk, kmax), -1, dtype=np.int64)  # index into the kc arrays
            CE[srow, srank] = k_edge
            CO[srow, srank] = k_off
            CD[srow, srank] = k_dist
            CI[srow, srank] = sel
            emit = -0.5 * (CD / sigma) ** 2
            if cfg.emission_floor_sigma > 0 and nk > 1:
                # robust: a floor for outliers, where a neighbour close in time lets the
                # route judge the fix (a sparse trace's fixes are each its only evidence)
                gap = np.diff(ht)
                near = np.minimum(np.r_[np.inf, gap], np.r_[gap, np.inf])
                near = near <= cfg.emission_floor_max_dt_s
                emit[near] = np.logaddexp(emit[near], -0.5 * cfg.emission_floor_sigma**2)
            emit[CE < 0] = -np.inf

            # transitions
            t1 = time.perf_counter()
            kt = ht
            gc = np.hypot(np.diff(hx), np.diff(hy))
            dt = np.diff(kt)
            bound = np.minimum(
                np.where(dt > 0, cfg.max_speed_mps * dt, np.inf), cfg.route_factor * gc
            )
            bound = bound + cfg.route_slack_m
            gap_fix = with_c[gap_after]  # fixes followed by a raw gap (kept by _thin)
            # a gap after which the car is found where it stood starts a new segment
            # too, but the HMM runs on across it, so that the car stands on the same
            # edge, in the same direction, either side of the gap
            timegap = np.isin(kept[:-1], gap_fix)
            still_gap = timegap & (gc <= cfg.gap_still_factor * sigma)
            forced = (timegap & ~still_gap) | (gc > cfg.breakage_distance_m)
            # by blocks of steps, so that memory stays bounded on long traces; the
            # transition scores are kept as float32 |route - gc| until beta is known
            ns = max(nk - 1, 0)
            trans = np.empty((ns, kmax, kmax), dtype=np.float32)
            uturn_mid = np.zeros((ns, kmax, kmax), dtype=bool)
            best = np.full(ns, np.inf)
            for b0 in range(0, ns, _BLOCK):
                b1 = min(b0 + _BLOCK, ns)
                rd, um = self._route_distances(
                    CE[b0:b1],
                    CO[b0:b1],
                    CE[b0 + 1 : b1 + 1],
                    CO[b0 + 1 : b1 + 1],
                    bound[b0:b1],
                    forced[b0:b1],
                    sigma,
                )
                dev = np.abs(rd - gc[b0:b1, None, None])
                best[b0:b1] = dev.min(axis=(1, 2))
                trans[b0:b1] = dev
                uturn_mid[b0:b1] = um
            if cfg.beta is not None:
                beta = float(cfg.beta)
            else:
                fb = best[np.isfinite(best)]
                beta = float(np.median(fb)) / _LN2 if len(fb) else cfg.beta_min
                beta = float(np.clip(beta, cfg.beta_min, cfg.beta_max))
            trans *= np.float32(-1.0 / beta)
            if attempt == 1 or cfg.outlier_skip is False:
                break
            # an isolated fix that no route reaches from its neighbours, while they reach
            # each other, is an outlier: leave it out of the HMM (it is placed on the
            # route afterwards, like a thinned fix) instead of breaking the segment twice
            stuck = np.flatnonzero(~forced & ~np.isfinite(best))
            out = self._outliers(stuck, kept, CE, CO, forced, hx, hy, ht, sigma)
            if not len(out):
                break
            outliers_total += len(out)
            keep = np.ones(nk, dtype=bool)
            keep[out] = False
            kept, hx, hy, ht, single = kept[keep], hx[keep], hy[keep], ht[keep], single[keep]
        stats["outliers"] = outliers_total + jumps
        stats["kept"] = int(len(kept))
        timing["routing_s"] = time.perf_counter() - t1

        t2 = time.perf_counter()
        state, seg = viterbi(emit, trans)
        post = posterior_matrix(emit, trans, seg)
        if len(state) > 1 and still_gap.any():
            seg = seg + np.r_[0, np.cumsum(still_gap)]
        timing["viterbi_s"] = time.perf_counter() - t2

        t3 = time.perf_counter()
        rows = np.arange(nk)
        ch_edge = CE[rows, state]
        ch_off = CO[rows, state]
        routes, route_pos = self._reconstruct(ch_edge, ch_off, seg, uturn_mid, state, bound)
        prob = _route_posterior(post, CE, seg, routes, route_pos)
        # each fix's placement error along the route, as a fraction of sigma
        along = np.full(m, cfg.along_sigma_gps)
        # per valid fix: edge index, offset, snapped point, distance
        f_e = np.full(m, -1, dtype=np.int64)
        f_o = np.full(m, np.nan)
        f_px = np.full(m, np.nan)
        f_py = np.full(m, np.nan)
        f_d = np.full(m, np.nan)
        ck = CI[rows, state]  # kept steps: their centroid's chosen candidate
        f_e[kept], f_o[kept] = k_edge[ck], k_off[ck]
        f_px[kept], f_py[kept] = k_px[ck], k_py[ck]
        f_d[kept] = np.hypot(x[kept] - f_px[kept], y[kept] - f_py[kept])
        fix_seg = np.full(m, -1, dtype=np.int64)
        fix_seg[kept] = seg
        fix_prob = np.full(m, np.nan)
        fix_prob[kept] = prob
        thinned = np.setdiff1d(np.flatnonzero(has), kept, assume_unique=True)
        if len(thinned):
            a = np.clip(np.searchsorted(kept, thinned) - 1, 0, nk - 1)
            b = np.minimum(a + 1, nk - 1)
            b = np.where(seg[b] == seg[a], b, a)
            fix_seg[thinned] = seg[a]
            fix_prob[thinned] = np.minimum(prob[a], prob[b])
        mid_chosen = (
            uturn_mid[np.arange(nk - 1), state[:-1], state[1:]]
            if nk > 1
            else np.zeros(0, dtype=bool)
        )
        offset = self._smooth_along_route(
            np.flatnonzero(has),
            kept,
            ht,
            seg,
            mid_chosen,
            route_pos,
            routes,
            ch_off,
            t_s,
            x,
            y,
            (c_edge, c_off, c_dist, first),
            sigma,
            (f_e, f_o, f_px, f_py, f_d),
            dr,
            odom,
            along,
        )
        if offset is not None:
            stats["can_clock_offset"] = offset
        # prob: that the fix is on its edge = the route is right there (the posterior)
        # x its placement along the route is on this side of the edge's end nodes
        on = f_e >= 0
        fix_prob[on] *= _side_probability(f_o[on], self.edge_len[f_e[on]], sigma * along[on])
        matched = self._matched_frame(
            trace, n, ts_us, vidx, f_e, f_o, f_px, f_py, f_d, fix_seg, fix_prob
        )
        route = _route_frame(routes, [self.edge_ids[np.asarray(r, dtype=np.int64)] for r in routes])
        timing["output_s"] = time.perf_counter() - t3
        stats.update(
            beta=beta,
            segments=len(routes),
            unmatched=int(matched["edge_id"].isna().sum()),
            **timing,
        )
        return MatchResult(matched, route, stats)

    # ------------------------------------------------------------------ routing
    def _bounds(self, i: np.ndarray, j: np.ndarray, kept, hx, hy, ht):
        """Great-circle distance and route bound between kept steps ``i`` and ``j``
        (``hx``, ``hy``, ``ht``: the steps' positions and times)."""
        cfg = self.config
        gc = np.hypot(hx[j] - hx[i], hy[j] - hy[i])
        dt = ht[j] - ht[i]
        bound = np.minimum(np.where(dt > 0, cfg.max_speed_mps * dt, np.inf), cfg.route_factor * gc)
        return gc, bound + cfg.route_slack_m

    def _outliers(self, stuck, kept, CE, CO, forced, x, y, ht, sigma) -> np.ndarray:
        """Kept steps to drop as outliers, given the steps ``s`` with no move to ``s+1``."""
        nk = len(kept)
        if not len(stuck):
            return np.zeros(0, dtype=np.int64)
        out = set()
        # the fix after the stuck step: can s reach s+2 directly?
        s = stuck[stuck + 2 < nk]
        s = s[~forced[s + 1]]
        ok_after = np.zeros(len(s), dtype=bool)
        if len(s):
            gc, bound = self._bounds(s, s + 2, kept, x, y, ht)
            rd, _ = self._route_distances(
                CE[s], CO[s], CE[s + 2], CO[s + 2], bound, np.zeros(len(s), bool), sigma
            )
            ok_after = np.isfinite(rd).any(axis=(1, 2))
            out.update((s[ok_after] + 1).tolist())
        # else the stuck step's own fix: can s-1 reach s+1 directly?
        s2 = np.setdiff1d(stuck, s[ok_after])
        s2 = s2[(s2 >= 1) & (s2 + 1 < nk)]
        s2 = s2[~forced[s2 - 1]]
        if len(s2):
            gc, bound = self._bounds(s2 - 1, s2 + 1, kept, x, y, ht)
            rd, _ = self._route_distances(
                CE[s2 - 1],
                CO[s2 - 1],
                CE[s2 + 1],
                CO[s2 + 1],
                bound,
                np.zeros(len(s2), bool),
                sigma,
            )
            out.update(s2[np.isfinite(rd).any(axis=(1, 2))].tolist())
        return np.asarray(sorted(out), dtype=np.int64)

    def _route_distances(
        self,
        Ef: np.ndarray,
        Of: np.ndarray,
        Et: np.ndarray,
        Ot: np.ndarray,
        bound: np.ndarray,
        forced: np.ndarray,
        sigma: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Route distance ``(s, K, K)`` from candidates ``Ef/Of[s, K]`` to ``Et/Ot[s, K]``
        (inf where no route within ``bound[s]``), and whether it is a mid-edge U-turn."""
        cfg = self.config
        ns, k = Ef.shape
        L = self.edge_len
        ei = Ef[:, :, None]
        ej = Et[:, None, :]
        oi = Of[:, :, None]
        oj = Ot[:, None, :]
        out_shape = (ns, k, k)
        valid = (ei >= 0) & (ej >= 0) & ~forced[:, None, None]
        efs = np.where(Ef >= 0, Ef, 0)
        ets = np.where(Et >= 0, Et, 0)
        leni = L[efs][:, :, None]
        tail = leni - oi  # rest of the source edge after the candidate
        head = (L[ets] - Ot)[:, None, :]  # rest of the target edge after the candidate
        lines = self.lines
        # network distances, by windows of steps
        net = np.full(out_shape, np.inf)
        rowmap = np.full(len(L), -1, dtype=np.int64)
        colmap = np.full(len(L), -1, dtype=np.int64)
        w = int(cfg.window)
        # the crop of every window lies in the crop of the whole call: take that once,
        # so that each window's crop does not pass over every edge of a large graph
        pool = None
        if ns > w and valid.any():
            every = np.unique(np.concatenate([Ef[Ef >= 0], Et[Et >= 0]]))
            pool = lines.pool(every, float(bound[~forced].max()))
        for a in range(0, ns, w):
            b = min(a + w, ns)
            if not valid[a:b].any():
                continue
            fa, ta = Ef[a:b], Et[a:b]
            srcs = np.unique(fa[fa >= 0])
            tgts = np.unique(ta[ta >= 0])
            bw = bound[a:b][~forced[a:b]]
            bmax = float(bw.max())
            # a route within bound has dd = route - tail + head <= bmax + L[target]; a
            # U-turn's penalty is inside dd, so it needs no extra room in the search
            limit = bmax + float(L[tgts].max())
            dist, _, tgt_local = lines.distances(srcs, tgts, limit, bmax, pool)
            rowmap[srcs] = np.arange(len(srcs))
            colmap[tgts] = tgt_local
            dd = dist[rowmap[efs[a:b]][:, :, None], colmap[ets[a:b]][:, None, :]]
            rowmap[srcs] = -1
            colmap[tgts] = -1
            net[a:b] = tail[a:b] + dd - head[a:b]
        # same edge: forward, or backward (GPS noise: staying, route 0, so that the
        # transition costs the great-circle step itself; never a U-turn)
        same = ei == ej
        route = np.where(same, np.maximum(oj - oi, 0.0), net)
        # mid-edge U-turn onto the reverse edge (two-way road)
        rev = (lines.edge_reverse[efs][:, :, None] == ej) | (
            (lines.edge_v[efs][:, :, None] == lines.edge_u[ets][:, None, :])
            & (lines.edge_u[efs][:, :, None] == lines.edge_v[ets][:, None, :])
        )
        mid = np.abs((leni - oj) - oi) + cfg.uturn_penalty_m
        use_mid = rev & (mid < route)
        route = np.where(use_mid, mid, route)
        route = np.where(valid & (route <= bound[:, None, None]), route, np.inf)
        umid = use_mid & np.isfinite(route)
        return route, umid

    def _reconstruct(self, ch_edge, ch_off, seg, uturn_mid, state, bound):
        """Edge sequence per segment and each kept step's position in it."""
        nk = len(ch_edge)
        lines = self.lines
        # which transitions need a path search
        need = []
        if nk > 1:
            t = np.arange(nk - 1)
            cont = seg[1:] == seg[:-1]
            ea, eb = ch_edge[:-1], ch_edge[1:]
            direct = (lines.edge_v[ea] == lines.edge_u[eb]) & ~lines.is_uturn(ea, eb)
            mid = uturn_mid[t, state[:-1], state[1:]]
            search = cont & (ea != eb) & ~direct & ~mid
            need = np.flatnonzero(search)
        paths: dict[int, np.ndarray] = {}
        w = int(self.config.window)
        pool = None  # as in _route_distances
        if len(need) > w:
            ends = np.unique(np.concatenate([ch_edge[need], ch_edge[need + 1]]))
            pool = lines.pool(ends, float(bound[need].max()))
        for a in range(0, len(need), w):
            steps = need[a : a + w]
            pairs = np.column_stack([ch_edge[steps], ch_edge[steps + 1]])
            bmax = float(bound[steps].max())
            limit = bmax + float(self.edge_len[pairs[:, 1]].max())  # as in _route_distances
            for s, p in zip(steps, lines.paths(pairs, limit, bmax, pool), strict=True):
                paths[int(s)] = p
        routes: list[list[int]] = []
        pos = np.zeros(nk, dtype=np.int64)
        cur: list[int] = []
        for i in range(nk):
            e = int(ch_edge[i])
            if i == 0 or seg[i] != seg[i - 1]:
                if cur:
                    routes.append(cur)
                cur = [e]
            else:
                p = paths.get(i - 1)
                if p is not None and len(p):
                    cur.extend(int(v) for v in p)
                if cur[-1] != e:
                    cur.append(e)
            pos[i] = len(cur) - 1
        routes.append(cur)
        return routes, pos

    def _smooth_along_route(
        self,
        fixes,
        kept,
        ht,
        seg,
        mid_chosen,
        route_pos,
        routes,
        ch_off,
        t_s,
        x,
        y,
        cands,
        sigma,
        out,
        dr=None,
        odom=None,
        along=None,
    ) -> float | None:
        """Place ``fixes`` (time order, kept and thinned) on the matched route by a
        monotone fit (in place into ``out`` = ``(f_e, f_o, f_px, f_py, f_d)``); return
        the CAN clock's offset found (s), if any. ``along`` (per fix of the trace, in
        place): the placement's error along the route as a fraction of σ_z, set here
        for the fixes the dead-reckoning fit placed with an odometer.

        Each fix is observed at its own nearest candidate on the route between its kept
        neighbours (widened by ``smooth_window_m``); a fix without one at the
        constant-speed position in time between them, with a negligible weight; a fix
        farther than 3σ from the route with a small weight (an outlier). The fit is the
        isotonic regression (pool-adjacent-violators) of those along-route distances
        per segment: standing fixes pool into the stop's mean, and no fix is placed
        behind the one before it. A mid-edge U-turn cuts the fit (the route's edge
        sequence there holds a stretch that is not driven): fixes between its two
        steps stay near the step before it."""
        c_edge, c_off, c_dist, first = cands
        f_e, f_o, f_px, f_py, f_d = out
        L = self.edge_len
        nk = len(kept)
        allr = np.concatenate([np.asarray(r, dtype=np.int64) for r in routes])
        nr = len(allr)
        base = np.zeros(len(routes) + 1, dtype=np.int64)
        np.cumsum([len(r) for r in routes], out=base[1:])
        cum = np.zeros(nr + 1)
        np.cumsum(L[allr], out=cum[1:])
        s_k = cum[base[seg] + route_pos] + ch_off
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
        w = self.config.smooth_window_m
        lo = np.minimum(s_k[a], s_k[b]) - w
        hi = np.maximum(s_k[a], s_k[b]) + w
        rlo = np.clip(np.searchsorted(cum, lo, side="right") - 1, r0, r1)
        rhi = np.clip(np.searchsorted(cum, hi, side="right") - 1, r0, r1)
        # default observation: constant speed in time between the kept neighbours
        dtk = ht[b] - ht[a]
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(dtk > 0, np.clip((t_s[fixes] - ht[a]) / dtk, 0.0, 1.0), 0.0)
        obs = s_k[a] + frac * (s_k[b] - s_k[a])
        wgt = np.full(len(fixes), 1e-3)
        # each fix's candidates whose edge is on the route within [rlo, rhi]
        nc = first[fixes + 1] - first[fixes]
        tot = int(nc.sum())
        if tot:
            cf = np.repeat(np.arange(len(fixes)), nc)
            cidx = np.repeat(first[fixes] - (np.cumsum(nc) - nc), nc) + np.arange(tot)
            ce = c_edge[cidx]
            big = np.int64(nr + 1)
            okey = np.sort(allr * big + np.arange(nr, dtype=np.int64))
            p = np.searchsorted(okey, ce * big + rlo[cf])
            pc = np.minimum(p, nr - 1)
            hit = (p < nr) & (okey[pc] // big == ce) & (okey[pc] % big <= rhi[cf])
            hc = np.flatnonzero(hit)
            if len(hc):
                # candidates come sorted by distance per fix: the first hit is the nearest
                _, fi = np.unique(cf[hc], return_index=True)
                sel = hc[fi]
                row = cf[sel]
                obs[row] = cum[okey[pc[sel]] % big] + c_off[cidx[sel]]
                wgt[row] = np.where(c_dist[cidx[sel]] <= 3.0 * sigma, 1.0, 0.05)
        # a kept fix is observed where the HMM put it
        is_kept = kept[a] == fixes
        obs[is_kept] = s_k[a[is_kept]]
        wgt[is_kept] = np.maximum(wgt[is_kept], 1.0)
        fit = obs.copy()
        cuts = np.r_[0, np.flatnonzero(np.diff(piece)) + 1, len(obs)]
        snap = self.config.stop_snap_m
        # along-route position of every stop node the route passes (an edge's end)
        stop_s = cum[1:][self.stop_node[self.graph.edge_v[allr]]] if snap > 0 else cum[:0]
        q = self.config.smooth_accel_psd
        cfg = self.config
        grids: dict = {}
        spans = [(i0, i1) for i0, i1 in zip(cuts[:-1].tolist(), cuts[1:].tolist(), strict=True)]
        for i0, i1 in spans:
            if i1 - i0 > 1:
                y_ = obs[i0:i1]
                ti = t_s[fixes[i0:i1]]
                if q > 0 and i1 - i0 > 3 and (np.diff(ti) > 0).all():
                    y_ = _whittaker(ti, y_, wgt[i0:i1] / (sigma * sigma), q)
                fit[i0:i1] = isotonic_regression(y_, weights=wgt[i0:i1]).x
        offset = None
        if odom is not None and cfg.can_offset_max_s > 0:
            # the CAN clock against the GPS's, from the fit without the odometer; the
            # dead reckoning is then read at the shifted times
            reliable = wgt >= 1.0
            offset = can_clock_offset(
                odom,
                t_s[fixes[reliable]],
                fit[reliable],
                piece[reliable],
                cfg.can_offset_max_s,
            )
            if offset is not None:
                dr = odom.at(t_s + offset)
        fcfg = cfg
        dr_along = cfg.along_sigma_dead_reckoning
        if (
            dr is None
            and cfg.odometry
            and cfg.gps_odometer_max_dt_s > 0
            and len(fixes) > 3
            and float(np.median(np.diff(t_s[fixes]))) <= cfg.gps_odometer_max_dt_s
        ):
            # neither CAN nor a GPS speed: the fit's own steps along the route serve as
            # the odometer. The GPS bias hardly changes between two fixes, so they are
            # nearly free of it, and the fit below can carry the bias it sees across the
            # road before a turn into the position along the road after it (step 12)
            dr = _own_odometer(len(t_s), fixes, fit, piece)
            dr_along = cfg.along_sigma_own_odometer
            fcfg = replace(
                cfg, odometry_rel=cfg.gps_odometer_rel, odometry_abs_m=cfg.gps_odometer_abs_m
            )
        for i0, i1 in spans:
            if i1 - i0 > 1:
                ti = t_s[fixes[i0:i1]]
                if dr is not None and i1 - i0 > 3 and (np.diff(ti) > 0).all():
                    sgi = int(sg[i0])
                    if sgi not in grids:
                        e0, e1 = int(r0[i0]), int(r1[i0]) + 1
                        grids[sgi] = route_grid(
                            self.graph, allr[e0:e1], cum[e0 : e1 + 1], cfg.corner_sigma_m
                        )
                    fi = fixes[i0:i1]
                    fit[i0:i1] = isotonic_regression(
                        fit_along_route(
                            fit[i0:i1], ti, x[fi], y[fi], wgt[i0:i1], dr, fi, grids[sgi], fcfg
                        ),
                        weights=wgt[i0:i1],
                    ).x
                    if along is not None:  # fixes the odometer links to a neighbour
                        link = np.diff(dr.odo_gap[fi]) == 0
                        linked = np.r_[link, False] | np.r_[False, link]
                        along[fi[linked]] = dr_along
                # the ends stay where the HMM put them at most (so the route's first
                # and last edges hold a fix; lowering the first / raising the last
                # keeps the fit monotone)
                fit[i0] = min(fit[i0], obs[i0])
                fit[i1 - 1] = max(fit[i1 - 1], obs[i1 - 1])
                if snap > 0 and len(stop_s) and i1 - i0 > 2 and (np.diff(ti) > 0).all():
                    # the fit's own speed (no CAN here); the smooth fit creeps off a
                    # second or two before the car leaves, so "standing" is < 0.6 m/s
                    # (simulated: 1 Hz 0.9708 / 0.9727 / 0.9728 on the true edge with
                    # 0.3 / 0.6 / 1 m/s, 10 Hz 0.9699 / 0.9695 / 0.9685)
                    v = np.gradient(fit[i0:i1], ti)
                    fit[i0:i1] = stop_before_nodes(
                        ti, fit[i0:i1], v, stop_s, snap, self.config.stop_gap_m, v_stop=0.6
                    )
        k = np.clip(np.searchsorted(cum, fit, side="left") - 1, r0, r1)  # a node: edge in
        e = allr[k]
        off = np.clip(fit - cum[k], 0.0, L[e])
        px, py, _ = self.graph.interpolate(e, off)
        f_e[fixes] = e
        f_o[fixes] = off
        f_px[fixes] = px
        f_py[fixes] = py
        f_d[fixes] = np.hypot(x[fixes] - px, y[fixes] - py)
        return offset

    def _matched_frame(
        self, trace, n, ts_us, vidx, f_e, f_o, f_px, f_py, f_d, fix_seg, fix_prob
    ) -> pd.DataFrame:
        g = self.graph
        edge = np.full(n, -1, dtype=np.int64)
        off = np.full(n, np.nan)
        dist = np.full(n, np.nan)
        slat = np.full(n, np.nan)
        slon = np.full(n, np.nan)
        prob = np.full(n, np.nan)
        segv = np.full(n, -1, dtype=np.int64)
        ok = f_e >= 0
        rows = vidx[ok]
        edge[rows] = self.edge_ids[f_e[ok]]
        off[rows] = f_o[ok]
        dist[rows] = f_d[ok]
        if ok.any():
            lo, la = g.to_lonlat(f_px[ok], f_py[ok])
            slon[rows] = lo
            slat[rows] = la
        prob[rows] = fix_prob[ok]
        segv[vidx] = fix_seg
        segv = _fill_segments(segv, ts_us)
        eid = pd.array(np.where(edge >= 0, edge, 0), dtype="Int64")
        eid[edge < 0] = pd.NA
        return pd.DataFrame(
            {
                "ts": _ts_column(trace, n),
                "edge_id": eid,
                "offset_m": off,
                "snap_lat": slat,
                "snap_lon": slon,
                "dist_m": dist,
                "segment": segv.astype(np.int32),
                "prob": prob,
            },
            columns=list(MATCHED_COLUMNS),
        )


# ---------------------------------------------------------------------- helpers
def _columns(trace: pd.DataFrame):
    if not isinstance(trace, pd.DataFrame):
        raise InputError(f"trace must be a pandas DataFrame, got {type(trace).__name__}")
    missing = [c for c in ("ts", "lat", "lon") if c not in trace.columns]
    if missing:
        raise InputError(f"trace lacks column(s) {', '.join(missing)} (needs ts, lat, lon)")
    ts = _to_datetime(trace["ts"])
    ts_us = ts.dt.tz_localize(None).to_numpy(dtype="datetime64[us]").view(np.int64).copy()
    lat = pd.to_numeric(trace["lat"], errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
    lon = pd.to_numeric(trace["lon"], errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
    acc = spd = None
    if "accuracy_m" in trace.columns:
        acc = pd.to_numeric(trace["accuracy_m"], errors="coerce").to_numpy(
            dtype=np.float64, na_value=np.nan
        )
    if "speed_kmh" in trace.columns:
        spd = pd.to_numeric(trace["speed_kmh"], errors="coerce").to_numpy(
            dtype=np.float64, na_value=np.nan
        )
    return ts_us, lat, lon, acc, spd


def _ts_column(trace: pd.DataFrame, n: int) -> pd.Series:
    # the Series itself, not .to_numpy(): that is an object array of Timestamps, ~8 ms
    # to build and parse back on a few thousand fixes
    return _to_datetime(trace["ts"]).rename(None)


def _to_datetime(col: pd.Series) -> pd.Series:
    """Timestamps as ``datetime64[us, UTC]``; numbers are epoch seconds; bad values NaT."""
    if pd.api.types.is_numeric_dtype(col) and not pd.api.types.is_bool_dtype(col):
        ts = pd.to_datetime(col, unit="s", utc=True, errors="coerce")
    else:
        ts = pd.to_datetime(col, utc=True, errors="coerce")
    return ts.dt.as_unit("us").reset_index(drop=True)


def _thin(cand_pts: np.ndarray, x, y, min_dist: float, gap_after: np.ndarray, still=None):
    """Keep the first and last fix, both fixes around a time gap, and every fix farther
    than ``min_dist`` from the last kept one.

    With ``still`` (from :func:`_standing`: whether the car stands at each fix, and the
    mean position of the fixes around it), a run of standing fixes is one cluster, kept
    once at its first fix, as long as the fixes' mean positions stay within
    ``min_dist`` of the run's running centroid (a lone GPS jump does not cut it); the
    fix after a run is kept. Returns the kept fixes and, then, whether each starts a
    standing run."""
    if len(cand_pts) <= 2 or min_dist <= 0:
        return cand_pts if still is None else (cand_pts, np.zeros(len(cand_pts), dtype=bool))
    xs = x[cand_pts].tolist()
    ys = y[cand_pts].tolist()
    gaps = gap_after.tolist()
    d2 = min_dist * min_dist
    keep = [0]
    lx, ly = xs[0], ys[0]
    if still is None:
        for i in range(1, len(xs)):
            dx = xs[i] - lx
            dy = ys[i] - ly
            if dx * dx + dy * dy > d2 or gaps[i] or gaps[i - 1]:
                keep.append(i)
                lx, ly = xs[i], ys[i]
        if keep[-1] != len(xs) - 1:
            keep.append(len(xs) - 1)
        return cand_pts[np.asarray(keep, dtype=np.int64)]
    st = still[0].tolist()
    mxs = still[1].tolist()
    mys = still[2].tolist()
    stop = [bool(st[0])]
    sx, sy, sn = mxs[0], mys[0], 1  # running sums of the standing run's window means
    for i in range(1, len(xs)):
        gap = gaps[i] or gaps[i - 1]
        if st[i] and stop[-1] and not gap:  # inside a standing run
            dx = mxs[i] - sx / sn
            dy = mys[i] - sy / sn
            if dx * dx + dy * dy <= d2:
                sx += mxs[i]
                sy += mys[i]
                sn += 1
                continue
        dx = xs[i] - lx
        dy = ys[i] - ly
        if st[i] or (stop[-1] and not st[i]) or dx * dx + dy * dy > d2 or gap:
            keep.append(i)
            stop.append(bool(st[i]))
            lx, ly = xs[i], ys[i]
            sx, sy, sn = mxs[i], mys[i], 1
    if keep[-1] != len(xs) - 1:
        keep.append(len(xs) - 1)
        stop.append(False)
    k = np.asarray(keep, dtype=np.int64)
    return cand_pts[k], np.asarray(stop, dtype=bool)


def _own_odometer(m: int, fixes: np.ndarray, fit: np.ndarray, piece: np.ndarray):
    """A dead reckoning of ``m`` fixes whose odometer is the along-route fit ``fit`` of
    ``fixes``: known between fixes of one piece of the fit, unknown across pieces and
    at fixes outside ``fixes``."""
    odo = np.zeros(m)
    gap = 2 * np.arange(m, dtype=np.int64) + 1 + 2 * (int(piece.max()) + 1)
    odo[fixes] = fit
    gap[fixes] = 2 * np.asarray(piece, dtype=np.int64)
    return DeadReckoning(odo, gap, None, None, per_step=True)


def _excursions(
    t: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    min_s: float,
    speed: float,
    radius: float,
    odo: np.ndarray | None = None,
) -> np.ndarray:
    """Fixes (time order) recorded while the car stood parked and the GPS went
    elsewhere (the logger carried away on foot, or drifting): inside a run of at least
    ``min_s`` seconds at walking pace (``speed``: the median step speed over 11 steps,
    or the displacement over 10 s) that ends within ``radius`` of where it began, with
    at least a tenth of its fixes farther than ``radius`` from its start and none
    farther than ten times that. A car does not go that far that slowly and come back
    to where it stood. With the CAN odometer at the fixes (``odo``, m; NaN where
    unknown), a run over which the wheels turned more than ``radius`` is not one: the
    car itself went there (a slow round in a car park). Returns a boolean mask; the
    run's first and last fix are not in it (the car's stop and its leaving)."""
    n = len(t)
    out = np.zeros(n, dtype=bool)
    if n < 12 or min_s <= 0:
        return out
    # walking or standing: the median step speed over 11 steps (a GPS jump is one or
    # two fast steps), at each fix the larger of the steps either side; or, where the
    # receiver reports white noise (which makes every step metres long), the
    # displacement over 10 s
    dt = np.diff(t)
    v = np.where(dt > 0, np.hypot(np.diff(x), np.diff(y)) / np.maximum(dt, 1e-9), 0.0)
    med = np.median(sliding_window_view(np.pad(v, 5, mode="edge"), 11), axis=1)
    slow = np.maximum(np.r_[med[0], med], np.r_[med, med[-1]]) <= speed
    lo = np.clip(np.searchsorted(t, t - 5.0, side="right") - 1, 0, n - 1)
    hi = np.clip(np.searchsorted(t, t + 5.0, side="left"), 0, n - 1)
    span = np.maximum(t[hi] - t[lo], 1e-9)
    slow |= np.hypot(x[hi] - x[lo], y[hi] - y[lo]) <= speed * span
    # runs of slow fixes, joined across fast blips of at most 10 s (a GPS re-acquiring)
    edges = np.flatnonzero(np.diff(np.r_[False, slow, False].astype(np.int8)))
    starts, ends = edges[::2], edges[1::2] - 1
    if len(starts) > 1:
        join = t[starts[1:]] - t[ends[:-1]] <= 10.0
        starts = starts[np.r_[True, ~join]]
        ends = ends[np.r_[~join, True]]
    for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
        if b - a < 4 or t[b] - t[a] < min_s:
            continue
        sx, sy = np.median(x[a : a + 3]), np.median(y[a : a + 3])
        ex, ey = np.median(x[b - 2 : b + 1]), np.median(y[b - 2 : b + 1])
        if math.hypot(ex - sx, ey - sy) > radius:
            continue
        if odo is not None:
            o = odo[a : b + 1]
            ok = np.isfinite(o)
            if ok.sum() > 1 and o[ok][-1] - o[ok][0] > radius:
                continue
        d = np.hypot(x[a : b + 1] - sx, y[a : b + 1] - sy)
        if (d > radius).mean() >= 0.1 and d.max() <= 10.0 * radius:
            out[a + 1 : b] = True
    return out


def _fix_spikes(t, x, y, min_dev: float, max_dt: float) -> np.ndarray:
    """Fixes (time order) that are lone GPS jumps: farther than ``min_dev`` from where
    the neighbouring fixes put the car at its time (linear in time between them), both
    neighbours closer to each other than to it (out and back: the legs within 60° of
    each other) and at most ``max_dt`` seconds apart. The first and last fix are never
    spikes."""
    n = len(t)
    if n < 3:
        return np.zeros(0, dtype=np.int64)
    d1 = np.hypot(x[1:-1] - x[:-2], y[1:-1] - y[:-2])
    d2 = np.hypot(x[2:] - x[1:-1], y[2:] - y[1:-1])
    d0 = np.hypot(x[2:] - x[:-2], y[2:] - y[:-2])
    span = t[2:] - t[:-2]
    with np.errstate(invalid="ignore", divide="ignore"):
        f = np.where(span > 0, (t[1:-1] - t[:-2]) / span, 0.5)
    dev = np.hypot(
        x[1:-1] - (x[:-2] + f * (x[2:] - x[:-2])), y[1:-1] - (y[:-2] + f * (y[2:] - y[:-2]))
    )
    ok = (dev > min_dev) & (d0 < np.minimum(d1, d2)) & (span <= max_dt)
    return np.flatnonzero(ok) + 1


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


def _standing(t, x, y, window_s: float, radius: float, min_fixes: int = 2):
    """Whether the car stands at each fix (time order): the mean positions of the fixes
    in the ``window_s`` before and after it (each at least ``min_fixes`` fixes) are within
    ``radius`` of each other, i.e. a mean speed under about ``radius / window_s``; and
    the mean position of the fixes within ``window_s`` either side."""
    n = len(t)
    if n < 4:
        return np.zeros(n, dtype=bool), x, y
    cx = np.r_[0.0, np.cumsum(x)]
    cy = np.r_[0.0, np.cumsum(y)]
    i = np.arange(n)
    lo = np.searchsorted(t, t - window_s, side="left")
    hi = np.searchsorted(t, t + window_s, side="right")
    nb = i + 1 - lo
    na = hi - i
    bx = (cx[i + 1] - cx[lo]) / nb
    by = (cy[i + 1] - cy[lo]) / nb
    ax = (cx[hi] - cx[i]) / na
    ay = (cy[hi] - cy[i]) / na
    still = (
        (nb >= max(min_fixes, 2))
        & (na >= max(min_fixes, 2))
        & (np.hypot(ax - bx, ay - by) <= radius)
    )
    return still, (cx[hi] - cx[lo]) / (hi - lo), (cy[hi] - cy[lo]) / (hi - lo)


def _fill_segments(segv: np.ndarray, ts_us: np.ndarray) -> np.ndarray:
    """Unmatched fixes take the segment of the matched fix before them in time (or 0)."""
    order = np.argsort(
        np.where(ts_us == np.iinfo(np.int64).min, np.iinfo(np.int64).max, ts_us), kind="stable"
    )
    s = segv[order]
    idx = np.where(s >= 0, np.arange(len(s)), -1)
    np.maximum.accumulate(idx, out=idx)
    filled = np.where(idx >= 0, s[np.maximum(idx, 0)], 0)
    # before the first matched fix: the first segment
    out = np.empty_like(segv)
    out[order] = np.maximum(filled, 0)
    return out


def _empty_matched(trace: pd.DataFrame, n: int, ts_us: np.ndarray) -> pd.DataFrame:
    eid = pd.array([pd.NA] * n, dtype="Int64")
    nan = np.full(n, np.nan)
    return pd.DataFrame(
        {
            "ts": _ts_column(trace, n),
            "edge_id": eid,
            "offset_m": nan,
            "snap_lat": nan.copy(),
            "snap_lon": nan.copy(),
            "dist_m": nan.copy(),
            "segment": np.zeros(n, dtype=np.int32),
            "prob": nan.copy(),
        },
        columns=list(MATCHED_COLUMNS),
    )


def _route_frame(routes, edge_ids) -> pd.DataFrame:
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
    eid = np.concatenate([np.asarray(e, dtype=np.int64) for e in edge_ids])
    return pd.DataFrame({"segment": seg, "seq": seq, "edge_id": eid})


def _check_not_swapped(box, lat: np.ndarray, lon: np.ndarray, margin_deg: float = 0.05) -> None:
    """Refuse a trace that lies outside the graph's nodes' lon/lat ``box`` (``(min, max)``
    of ``node_lonlat``; ``None``: no nodes) only because lat and lon are swapped."""
    if len(lat) == 0 or box is None:
        return
    (lon0, lat0), (lon1, lat1) = box

    def inside(la: np.ndarray, lo: np.ndarray) -> int:
        return int(
            np.count_nonzero(
                (la >= lat0 - margin_deg)
                & (la <= lat1 + margin_deg)
                & (lo >= lon0 - margin_deg)
                & (lo <= lon1 + margin_deg)
            )
        )

    if inside(lat, lon) == 0 and inside(lon, lat) > len(lat) // 2:
        raise MatchError(
            "lat and lon look swapped (the trace is inside the graph's bounds only when swapped)"
        )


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
