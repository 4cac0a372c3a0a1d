"""Point-in-time positions along the route: from fixes and CAN samples up to t only.

The causal extraction mode places the car on the route (the driven route, standing in for
the planned route) with a forward filter: fixes matched by the online matcher with lag 0
(:func:`causal_matched`) are placed on the route one by one, each one corrects the
prediction from the previous ones (a one-dimensional Kalman filter along ``s``), and the
position between fixes is dead-reckoned forward from the last fix used: with the CAN
distance driven since then (odometry on) or at the filter's speed (odometry off). Nothing
is interpolated towards the next fix and nothing is smoothed with later samples, so the
row at grid time t is a function of the fixes with time ``<= t``, the CAN samples with
time ``<= t`` and the route.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from mapfeat.extract.config import ExtractConfig
from mapfeat.extract.route import RouteGeometry

__all__ = ["causal_matched", "CanOdometry", "causal_positions", "V_STOP_MPS", "MIN_STOP_S"]

#: Below this CAN speed (m/s) the car stands: fixes do not move it.
V_STOP_MPS = 0.3
#: A stop placed before a stop node needs CAN standing for this long (s).
MIN_STOP_S = 1.0
_REJECTS_TO_RESTART = 3


def causal_matched(graph, gps: pd.DataFrame, match_config=None) -> pd.DataFrame:
    """Match a trace causally: every fix from the fixes up to its own time only.

    Parameters
    ----------
    graph
        The road graph.
    gps
        Fixes with ``ts``, ``lat``, ``lon`` (optionally ``accuracy_m``).
    match_config
        A :class:`~mapfeat.match.MatchConfig` (default: its defaults).

    Returns
    -------
    pandas.DataFrame
        The ``matched`` columns of the online matcher at lag 0 (``ts``, ``edge_id``,
        ``offset_m``, ``segment``, ...).
    """
    from mapfeat.match import match_stream

    return match_stream(graph, gps, match_config, lag_s=0.0)


@dataclass(frozen=True)
class CanOdometry:
    """Distance driven from CAN speed, as known at each time (left Riemann sum).

    The distance at ``t`` uses only the samples at or before ``t``: the last sample's
    speed is held until the next one arrives.

    Attributes
    ----------
    t
        Sample times (s, strictly increasing).
    v
        Speeds (m/s, clipped at 0).
    dist
        Distance at each sample time (m).
    gap_id
        Number of the run of samples no more than ``max_gap`` apart.
    max_gap
        Largest sample spacing (s) that still counts as coverage.
    """

    t: np.ndarray
    v: np.ndarray
    dist: np.ndarray
    gap_id: np.ndarray
    max_gap: float

    @classmethod
    def of(cls, can_t: np.ndarray, can_v: np.ndarray, max_gap: float) -> CanOdometry:
        """Build from sample times (s) and speeds (m/s)."""
        t = np.asarray(can_t, np.float64)
        v = np.clip(np.nan_to_num(np.asarray(can_v, np.float64)), 0.0, None)
        dt = np.diff(t)
        dist = np.concatenate([[0.0], np.cumsum(v[:-1] * dt)])
        gap_id = np.concatenate([[0], np.cumsum(dt > max_gap)])
        return cls(t, v, dist, gap_id, float(max_gap))

    def last(self, t: np.ndarray) -> np.ndarray:
        """Index of the last sample at or before each time (−1: none)."""
        return np.searchsorted(self.t, t, side="right") - 1

    def fresh(self, t: np.ndarray) -> np.ndarray:
        """Whether a sample at most ``max_gap`` old exists at each time."""
        j = self.last(t)
        jj = np.maximum(j, 0)
        return (j >= 0) & (np.asarray(t) - self.t[jj] <= self.max_gap)

    def distance(self, t: np.ndarray) -> np.ndarray:
        """Distance driven at each time (held speed after the last sample)."""
        jj = np.maximum(self.last(t), 0)
        return self.dist[jj] + self.v[jj] * np.maximum(np.asarray(t) - self.t[jj], 0.0)

    def covers(self, t0: np.ndarray, t1: np.ndarray) -> np.ndarray:
        """Whether CAN is fresh at both times and has no gap between them."""
        j0, j1 = np.maximum(self.last(t0), 0), np.maximum(self.last(t1), 0)
        return self.fresh(t0) & self.fresh(t1) & (self.gap_id[j0] == self.gap_id[j1])

    def standing(self, t: float, for_s: float) -> bool:
        """Whether CAN is fresh at ``t`` and every sample in force during
        ``[t - for_s, t]`` is below :data:`V_STOP_MPS`."""
        j = int(self.last(np.array([t]))[0])
        if j < 0 or t - self.t[j] > self.max_gap or self.t[0] > t - for_s:
            return False
        i = max(int(np.searchsorted(self.t, t - for_s, side="right")) - 1, 0)
        return bool(self.v[i : j + 1].max() < V_STOP_MPS)


class _Filter:
    """State ``(s, v)`` along one route with covariance ``P``."""

    def __init__(self, k: int, s: float, v: float, r: float) -> None:
        self.k, self.s, self.v = k, s, v
        self.P = np.diag([r, 100.0])

    def predict_can(self, ds: float, v: float, dt: float, drift: float) -> None:
        self.s += ds
        self.v = v
        self.P = np.diag([self.P[0, 0] + (drift * ds) ** 2 + 0.01 * dt, 1.0])

    def predict_cv(self, dt: float, q: float) -> None:
        F = np.array([[1.0, dt], [0.0, 1.0]])
        Q = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        self.s += self.v * dt
        self.P = F @ self.P @ F.T + Q

    def update(self, z: float, r: float) -> None:
        S = self.P[0, 0] + r
        K = self.P[:, 0] / S
        innov = z - self.s
        self.s += K[0] * innov
        self.v = max(self.v + K[1] * innov, 0.0)
        self.P = self.P - np.outer(K, self.P[0, :])


def _occurrences(routes: list[RouteGeometry]) -> dict[int, list[tuple[int, int]]]:
    """Edge index → ``(route number, position in it)`` of every occurrence, in order."""
    occ: dict[int, list[tuple[int, int]]] = {}
    for k, R in enumerate(routes):
        for p, e in enumerate(R.edges.tolist()):
            occ.setdefault(e, []).append((k, p))
    return occ


def _snap_stop(s: float, stop_s: np.ndarray, snap_m: float, gap_m: float) -> float | None:
    """Where a standing car less than ``snap_m`` past a stop node is placed (None: no)."""
    if snap_m <= 0 or len(stop_s) == 0:
        return None
    j = int(np.searchsorted(stop_s, s, side="right")) - 1
    if j < 0 or s - stop_s[j] >= snap_m:
        return None
    if j + 1 < len(stop_s) and stop_s[j + 1] - s < snap_m:
        return None  # another stop node close ahead: it may be the one waited for
    return float(stop_s[j] - gap_m)


@dataclass
class _Track:
    """The fixes the filter used: time, route, position, speed, monotone group."""

    t: list
    k: list
    s: list
    v: list
    group: list


def _place(cands, state: _Filter | None, last_k: int, last_s: float, gate: float):
    """Route number and position of a fix: on the current route the occurrence closest
    to the prediction; else the first one on a later route."""
    same = [z for k, z in cands if k == last_k]
    if same:
        ref = state.s if state is not None else last_s
        if state is not None or max(same) >= last_s - gate:
            return last_k, min(same, key=lambda z: abs(z - ref)), True
    later = [(k, z) for k, z in cands if k > last_k]
    if later:
        return later[0][0], later[0][1], False
    return None


def _run_filter(
    routes, stop_s, t_fix, e_fix, off_fix, run_fix, odo: CanOdometry | None, cfg: ExtractConfig
) -> _Track:
    """The forward filter over the fixes, in time order (see :func:`causal_positions`)."""
    occ = _occurrences(routes)
    r = cfg.gps_sigma_m**2
    q = cfg.accel_sigma_mps2**2
    tr = _Track([], [], [], [], [])
    st: _Filter | None = None
    # the last fix used (route, position, time, online segment) and the time the state
    # is predicted to (a skipped fix moves the latter only)
    last_k, last_s, t_used, run_last = -1, -np.inf, -np.inf, None
    t_state = -np.inf
    rejects, group = 0, 0
    slow_since: float | None = None
    for i in range(len(t_fix)):
        lst = occ.get(int(e_fix[i]))
        if not lst:
            continue
        ti = float(t_fix[i])
        cands = []
        for k, p in lst:
            R = routes[k]
            z = R.edge_start[p] + min(
                max(float(off_fix[i]), 0.0), R.edge_start[p + 1] - R.edge_start[p]
            )
            cands.append((k, float(z)))
        horizon = cfg.dead_reckon_max_s
        if odo is not None and st is not None and odo.covers(np.array([t_used]), np.array([ti]))[0]:
            horizon = max(horizon, cfg.dead_reckon_can_s)  # CAN carries it through an outage
        alive = st is not None and ti - t_used <= horizon and run_fix[i] == run_last
        if not alive:
            st = None
        can_ok = odo is not None and bool(odo.covers(np.array([t_state]), np.array([ti]))[0])
        standing = False
        if st is not None:
            dt = ti - t_state
            if can_ok:
                ds = float(odo.distance(np.array([ti]))[0] - odo.distance(np.array([t_state]))[0])
                v_now = float(odo.v[odo.last(np.array([ti]))[0]])
                standing = odo.standing(ti, dt)
                st.predict_can(ds, v_now, dt, cfg.odometry_drift)
            else:
                st.predict_cv(dt, q)
            t_state = ti
        where = _place(cands, st, last_k, last_s, cfg.gate_m)
        if where is None:
            continue
        k, z, same = where
        restart = st is None or not same
        if not restart:
            gate = max(cfg.gate_m, 4.0 * float(np.sqrt(st.P[0, 0] + r)))
            if abs(z - st.s) > gate:
                rejects += 1
                if rejects < _REJECTS_TO_RESTART:
                    continue  # the prediction stands; this fix is an outlier
                restart = True
        if restart:
            if odo is not None and odo.fresh(np.array([ti]))[0]:
                v0 = float(odo.v[odo.last(np.array([ti]))[0]])
            elif k == last_k and ti > t_used:  # back after an outage: its mean speed
                v0 = float(np.clip((z - last_s) / (ti - t_used), 0.0, 70.0))
            else:
                v0 = 0.0
            st = _Filter(k, z, v0, r)
            t_state = ti
            group += 1
        elif not standing:  # while CAN says the car stands, fixes do not move it
            s_before, slow = st.s, st.v < 2 * V_STOP_MPS
            st.update(z, r)
            if odo is None and slow and st.v < 2 * V_STOP_MPS:
                # no CAN: the filter's speed says it stands; GPS noise would otherwise
                # creep the (never decreasing) position past the line it waits at
                st.s = s_before
        rejects = 0
        if odo is None:  # no CAN: standing is the filter's speed staying low
            slow_since = (
                (ti if slow_since is None else slow_since) if st.v < 2 * V_STOP_MPS else None
            )
        stood = (
            odo.standing(ti, MIN_STOP_S)
            if odo is not None
            else slow_since is not None and ti - slow_since >= MIN_STOP_S
        )
        if stood:
            snapped = _snap_stop(st.s, stop_s[st.k], cfg.stop_snap_m, cfg.stop_gap_m)
            if snapped is not None and abs(snapped - st.s) > 1e-9:
                st.s = snapped
                group += 1  # the one step back allowed: the stop is before the node
        st.s = min(max(st.s, 0.0), routes[st.k].length)
        last_k, last_s, t_used, run_last = st.k, st.s, ti, run_fix[i]
        tr.t.append(ti)
        tr.k.append(st.k)
        tr.s.append(st.s)
        tr.v.append(st.v)
        tr.group.append(group)
    return tr


def causal_positions(
    routes: list[RouteGeometry],
    stop_s: list[np.ndarray],
    t_fix: np.ndarray,
    edge_idx: np.ndarray,
    offset_m: np.ndarray,
    run: np.ndarray,
    t_grid: np.ndarray,
    odometry: CanOdometry | None,
    config: ExtractConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Route and along-route distance at grid times, from the past only.

    1. *Fixes.* In time order, each matched fix is placed on the routes: on the current
       route at the occurrence of its edge closest to the prediction; on a later route
       (a new matched segment) where its edge is only there. Fixes whose edge is not on
       the routes are skipped.
    2. *Filter.* A Kalman filter along ``s``: predicted with the CAN distance since the
       last fix (odometry on, CAN covering the interval), else at constant velocity;
       corrected by the fix (σ ``gps_sigma_m``). A fix off the prediction by more than
       ``max(gate_m, 4σ)`` is skipped, three in a row restart the filter at the fix, as
       does a new online segment or a fix more than ``dead_reckon_max_s`` after the last
       one used. While CAN says the car stands (all samples since the last fix below
       :data:`V_STOP_MPS`), fixes do not move it; after standing for :data:`MIN_STOP_S`
       less than ``stop_snap_m`` past a stop node, it is placed ``stop_gap_m`` before it.
    3. *Grid.* At grid time t, the last fix used at or before t (if at most
       ``dead_reckon_max_s`` old, ``dead_reckon_can_s`` where CAN covers ``[t_i, t]``, and CAN
       still fresh at t when there is CAN) gives ``s = s_i + (D(t) − D(t_i))`` (CAN distance,
       when it covers ``[t_i, t]``) or ``s_i + v_i (t − t_i)``; positions never go back
       (a running maximum, restarted only where the filter restarts or a stop is placed
       before its node).

    Parameters
    ----------
    routes
        The route of every matched segment, in order.
    stop_s
        Per route, the sorted along-route distances of its stop nodes.
    t_fix
        Fix times (s), increasing.
    edge_idx, offset_m
        Each fix's edge index (−1: unmatched) and offset along it (m).
    run
        Each fix's online segment number.
    t_grid
        Grid times (s), increasing.
    odometry
        CAN distance (None: no CAN, or odometry off).
    config
        Extraction parameters.

    Returns
    -------
    tuple of numpy.ndarray
        ``(route, s)``: per grid time the route number (−1: no row) and the distance.
    """
    tr = _run_filter(routes, stop_s, t_fix, edge_idx, offset_m, run, odometry, config)
    t_grid = np.asarray(t_grid, np.float64)
    k_out = np.full(len(t_grid), -1, np.int64)
    s_out = np.zeros(len(t_grid))
    if not tr.t:
        return k_out, s_out
    ta, ka, sa, va, ga = (np.asarray(x) for x in (tr.t, tr.k, tr.s, tr.v, tr.group))
    i = np.searchsorted(ta, t_grid, side="right") - 1
    ii = np.maximum(i, 0)
    dt = np.maximum(t_grid - ta[ii], 0.0)
    cov = np.zeros(len(t_grid), bool)
    if odometry is not None:
        cov = odometry.covers(ta[ii], t_grid)
    horizon = np.where(
        cov, max(config.dead_reckon_max_s, config.dead_reckon_can_s), config.dead_reckon_max_s
    )
    ok = (i >= 0) & (dt <= horizon + 1e-9)
    if odometry is not None:  # after the logs stop there is nothing to dead-reckon with
        ok &= odometry.fresh(t_grid) | (dt <= odometry.max_gap)
    s = sa[ii] + np.maximum(va[ii], 0.0) * dt
    if odometry is not None:
        s = np.where(cov, sa[ii] + odometry.distance(t_grid) - odometry.distance(ta[ii]), s)
    lens = np.array([R.length for R in routes])
    s = np.clip(s, 0.0, lens[ka[ii]])
    # never back: a running maximum per monotone group
    s = pd.Series(np.where(ok, s, -np.inf)).groupby(ga[ii]).cummax().to_numpy()
    k_out[ok] = ka[ii][ok]
    s_out[ok] = s[ok]
    return k_out, s_out
