"""Dead reckoning from the CAN bus, and the along-route fit that uses it.

A drive log has the car's wheel speed and steering-wheel angle (its ``can`` log). The
speed integrates to the distance driven (an odometer) and, with a kinematic bicycle
model, the steering to the heading turned. Neither says where the car is, but between
two fixes both are far more precise than the GPS: the GPS bias (metres, correlated over
a minute) is what puts a fix on the wrong side of a node. The fit here
(:func:`fit_along_route`) places the fixes of one stretch of the matched route at once,
with the GPS bias as a 2-D first-order Gauss-Markov process: across the road the bias is
seen directly, a turn turns it into the bias along the road, and the heading turned
(from the steering) pins the time of every turn. See ``docs/match.md`` (step 10).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.linalg import solveh_banded
from scipy.ndimage import gaussian_filter1d

__all__ = [
    "DeadReckoning",
    "dead_reckoning",
    "CanOdometer",
    "can_odometer",
    "can_clock_offset",
    "can_times",
    "RouteGrid",
    "route_grid",
    "fit_along_route",
    "check_can",
    "clock_fit_rms",
    "speed_ratio",
    "scaled_odometer",
]


@dataclass(frozen=True)
class DeadReckoning:
    """Odometer and heading at each fix, from the CAN bus or the GPS's own speed.

    Attributes
    ----------
    odo
        Distance driven (m) at each fix since the first, float64[m].
    odo_gap
        Count of unknown stretches before each fix: where it changes between two fixes,
        the odometer says nothing about the distance between them, int64[m].
    yaw
        Heading turned (rad, left positive) at each fix, with the nominal steering
        ratio and wheelbase, float64[m]; ``None`` without steering.
    yaw_gap
        As ``odo_gap``, for ``yaw``.
    per_step
        The odometer's absolute noise is per step between fixes (the trace's own
        along-route steps, whose errors are the fixes'), not a random walk in time (a
        wheel speed integrated).
    """

    odo: np.ndarray
    odo_gap: np.ndarray
    yaw: np.ndarray | None
    yaw_gap: np.ndarray | None
    per_step: bool = False


def _cumulative(t: np.ndarray, rate: np.ndarray, max_dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Trapezoid integral of ``rate`` over ``t`` and the count of unknown steps (a NaN
    rate or a step longer than ``max_dt``) up to each sample."""
    dt = np.diff(t)
    inc = 0.5 * (rate[1:] + rate[:-1]) * dt
    bad = ~np.isfinite(inc) | (dt > max_dt)
    val = np.zeros(len(t))
    gap = np.zeros(len(t), dtype=np.int64)
    np.cumsum(np.where(bad, 0.0, inc), out=val[1:])
    np.cumsum(bad, out=gap[1:])
    return val, gap


@dataclass(frozen=True)
class CanOdometer:
    """The CAN bus's integrals on its own time axis, to be read at any fix times.

    Attributes
    ----------
    t
        CAN sample times (s, the matcher's time axis, increasing).
    odo, gap
        Distance driven (m) and the count of unknown steps up to each sample.
    yaw, yaw_gap
        Heading turned (rad, nominal vehicle) and its unknown steps; ``None`` without
        steering.
    """

    t: np.ndarray
    odo: np.ndarray
    gap: np.ndarray
    yaw: np.ndarray | None
    yaw_gap: np.ndarray | None

    def at(self, t_fix: np.ndarray) -> DeadReckoning:
        """The dead reckoning at the fix times ``t_fix`` (s, on the CAN's clock)."""
        t_fix = np.asarray(t_fix, dtype=np.float64)
        yaw = yaw_gap = None
        if self.yaw is not None:
            yaw = np.interp(t_fix, self.t, self.yaw)
            yaw_gap = _at(self.t, self.yaw_gap, t_fix)
        return DeadReckoning(
            np.interp(t_fix, self.t, self.odo), _at(self.t, self.gap, t_fix), yaw, yaw_gap
        )


def can_odometer(
    can_t: np.ndarray,
    can_speed_kmh: np.ndarray,
    can_steering_deg: np.ndarray | None = None,
    *,
    steering_ratio: float = 15.0,
    wheelbase_m: float = 2.7,
    max_dt_s: float = 1.0,
) -> CanOdometer | None:
    """Integrate the CAN speed (and steering) at the CAN rate.

    Parameters
    ----------
    can_t, can_speed_kmh, can_steering_deg
        CAN samples (s on the matcher's time axis, any order; NaN: unreadable).
    steering_ratio, wheelbase_m
        Nominal vehicle: the fit estimates the true scale of the heading per stretch.
    max_dt_s
        A longer step between two samples is unknown (the CAN bus was silent).

    Returns
    -------
    CanOdometer or None
        ``None`` with fewer than two readable samples.
    """
    can_t = np.asarray(can_t, dtype=np.float64)
    o = np.flatnonzero(np.isfinite(can_t))  # an unreadable time: not a sample
    if len(o) < 2:
        return None
    o = o[np.argsort(can_t[o], kind="stable")]
    t = can_t[o]
    v = np.asarray(can_speed_kmh, dtype=np.float64)[o] / 3.6
    v = np.where(v >= 0, v, np.nan)
    odo, gap = _cumulative(t, v, max_dt_s)
    yaw = ygap = None
    if can_steering_deg is not None:
        d = np.radians(np.asarray(can_steering_deg, dtype=np.float64)[o]) / steering_ratio
        yaw, ygap = _cumulative(t, v * np.tan(d) / wheelbase_m, max_dt_s)
    return CanOdometer(t, odo, gap, yaw, ygap)


def dead_reckoning(
    t_fix: np.ndarray,
    can_t: np.ndarray | None = None,
    can_speed_kmh: np.ndarray | None = None,
    can_steering_deg: np.ndarray | None = None,
    gps_speed_kmh: np.ndarray | None = None,
    *,
    steering_ratio: float = 15.0,
    wheelbase_m: float = 2.7,
    max_dt_s: float = 1.0,
) -> DeadReckoning | None:
    """Integrate the CAN speed (and steering) and read them at the fix times.

    Parameters
    ----------
    t_fix
        Fix times (s, increasing; the matcher's time axis).
    can_t, can_speed_kmh, can_steering_deg, steering_ratio, wheelbase_m, max_dt_s
        As for :func:`can_odometer`; the integrals run at the CAN rate, so a turn's
        heading is not cut to the GPS rate.
    gps_speed_kmh
        The GPS's own speed at each fix: the odometer when there is no CAN.

    Returns
    -------
    DeadReckoning or None
        ``None`` when there is neither CAN nor a GPS speed.
    """
    t_fix = np.asarray(t_fix, dtype=np.float64)
    if can_t is not None and can_speed_kmh is not None:
        odometer = can_odometer(
            can_t,
            can_speed_kmh,
            can_steering_deg,
            steering_ratio=steering_ratio,
            wheelbase_m=wheelbase_m,
            max_dt_s=max_dt_s,
        )
        if odometer is not None:
            return odometer.at(t_fix)
    if gps_speed_kmh is not None and np.isfinite(gps_speed_kmh).any():
        v = np.asarray(gps_speed_kmh, dtype=np.float64) / 3.6
        odo, gap = _cumulative(t_fix, np.where(v >= 0, v, np.nan), np.inf)
        return DeadReckoning(odo, gap, None, None)
    return None


def can_clock_offset(
    odometer: CanOdometer,
    t: np.ndarray,
    s: np.ndarray,
    piece: np.ndarray,
    max_offset_s: float,
    step_s: float = 0.05,
    window_s: float = 20.0,
) -> float | None:
    """The offset of the CAN clock against the GPS clock, from the fixes' along-route
    positions.

    Where the CAN stamps its samples ``δ`` seconds late, the odometer read at a fix's
    time lags the car by ``v·δ``: the positions the GPS gives along the route, less the
    odometer, grow with the speed. This finds the ``δ`` in ``±max_offset_s`` for which
    the odometer read at ``t + δ`` fits the positions best (least squares, a grid of
    ``step_s`` refined by a parabola). Each unbroken stretch of odometer and route has
    its own scale, and each ``window_s`` of it its own level: the GPS bias, which drifts
    over a minute, stays out of the estimate, while the lag, which follows the speed
    over seconds, stays in. On simulated drives the estimate is within about 0.1 s.

    Parameters
    ----------
    odometer
        The CAN integrals.
    t, s, piece
        Fix times (s), along-route positions (m, a fit without the odometer) and the
        stretch of route each lies on (positions of different stretches are not
        comparable).
    max_offset_s, step_s, window_s
        Search range, grid step and the window of one level of the GPS bias (s).

    Returns
    -------
    float or None
        ``δ`` (s; read the CAN at ``t + δ``), or ``None`` where the data do not fix it:
        too few fixes with the odometer known over the whole range, too little change
        of speed, or the best fit at the end of the range.
    """
    t = np.asarray(t, dtype=np.float64)
    # fixes with the odometer known, and unbroken, at every offset searched
    g_lo = _at(odometer.t, odometer.gap, t - max_offset_s)
    g_hi = _at(odometer.t, odometer.gap, t + max_offset_s)
    ok = (g_lo == g_hi) & (g_lo % 2 == 0) & np.isfinite(s)
    if ok.sum() < 30:
        return None
    _, grp = np.unique(
        np.column_stack([np.asarray(piece)[ok], g_lo[ok]]), axis=0, return_inverse=True
    )
    grp = grp.ravel()
    ng = int(grp.max()) + 1
    tt, y = t[ok], np.asarray(s, dtype=np.float64)[ok]
    # the lag shows only where the speed changes
    v = (
        np.interp(tt + step_s, odometer.t, odometer.odo)
        - np.interp(tt - step_s, odometer.t, odometer.odo)
    ) / (2 * step_s)
    if (v > 1.0).sum() < 30 or float(np.std(v)) < 1.0:
        return None
    # each stretch's odometer scale, at no offset
    n = np.bincount(grp, minlength=ng).astype(np.float64)
    x = np.interp(tt, odometer.t, odometer.odo)
    xc = x - (np.bincount(grp, x, ng) / n)[grp]
    yc = y - (np.bincount(grp, y, ng) / n)[grp]
    sxx = np.bincount(grp, xc * xc, ng)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.where(sxx > 1e-9, np.bincount(grp, xc * yc, ng) / sxx, 1.0)
    k = np.clip(k, 0.8, 1.25)[grp]
    # the GPS bias drifts over a minute: each window of window_s has its own level, so
    # that only the lag's signature (it follows the speed, over seconds) is left
    _, win = np.unique(np.column_stack([grp, np.floor(tt / window_s)]), axis=0, return_inverse=True)
    win = win.ravel()
    nw = int(win.max()) + 1
    cnt = np.bincount(win, minlength=nw).astype(np.float64)
    offs = np.arange(-max_offset_s, max_offset_s + 0.5 * step_s, step_s)
    sse = np.empty(len(offs))
    for j, d in enumerate(offs.tolist()):
        r = y - k * np.interp(tt + d, odometer.t, odometer.odo)
        r = r - (np.bincount(win, r, nw) / cnt)[win]
        sse[j] = float(r @ r)
    j = int(np.argmin(sse))
    if j == 0 or j == len(offs) - 1:
        return None
    a, b, c = sse[j - 1], sse[j], sse[j + 1]
    curv = a - 2 * b + c
    if not curv > 0:
        return None
    return float(offs[j] + 0.5 * step_s * (a - c) / curv)


def _at(t: np.ndarray, gap: np.ndarray, t_fix: np.ndarray) -> np.ndarray:
    """The gap count at each fix time, doubled; a fix outside the samples' span, or
    inside an unknown step, gets an odd count of its own, so that both steps beside it
    are unknown."""
    k = np.searchsorted(t, t_fix, side="right") - 1
    kc = np.clip(k, 0, len(t) - 1)
    g = gap[kc] * 2
    inside_bad = (k >= 0) & (k < len(t) - 1) & (gap[np.minimum(kc + 1, len(t) - 1)] != gap[kc])
    out = (k < 0) | (t_fix > t[-1]) | (inside_bad & (t_fix > t[kc]))
    g[out] = 2 * (gap[-1] + 1 + np.arange(int(out.sum()))) + 1
    return g


def can_times(can: pd.DataFrame, origin_us: int) -> np.ndarray:
    """CAN ``ts`` as seconds since ``origin_us`` (epoch µs), NaN where unreadable."""
    from mapfeat.match.observe import to_datetime

    us = to_datetime(can["ts"]).dt.tz_localize(None).to_numpy(dtype="datetime64[us]")
    us = us.view(np.int64)
    ok = us != np.iinfo(np.int64).min
    return np.where(ok, (us - origin_us) / 1e6, np.nan)


@dataclass(frozen=True)
class RouteGrid:
    """One stretch of the matched route, sampled every metre, as the car drives it.

    Attributes
    ----------
    s
        Along-route distance of each sample (m).
    x, y
        The centre line with its corners rounded (m, graph projection).
    rx, ry
        The unit normal to the right of travel on two-way roads (0 on one-way roads),
        rounded alike: the lane offset's direction.
    heading
        Heading of the rounded path, unwrapped (rad).
    turn_rate
        Its derivative along the route (rad/m).
    reversal
        Count of reversals (a U-turn at a node) up to each sample.
    """

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    rx: np.ndarray
    ry: np.ndarray
    heading: np.ndarray
    turn_rate: np.ndarray
    reversal: np.ndarray

    def at(self, s: np.ndarray):
        """Path point, lane direction, heading and turn rate at each ``s``."""
        g = self.s
        return (
            np.interp(s, g, self.x),
            np.interp(s, g, self.y),
            np.interp(s, g, self.rx),
            np.interp(s, g, self.ry),
            np.interp(s, g, self.heading),
            np.interp(s, g, self.turn_rate),
        )


def route_grid(graph, edges: np.ndarray, cum: np.ndarray, corner_sigma_m: float) -> RouteGrid:
    """Sample the route ``edges`` (driven in order; ``cum`` their cumulative lengths,
    ``len(edges) + 1``) every metre and round its corners with a Gaussian of
    ``corner_sigma_m`` along the route: cars do not drive the polyline's corners."""
    L = np.diff(cum)
    lo, hi = float(cum[0]), float(cum[-1])
    s = np.linspace(lo, hi, max(int(np.ceil(hi - lo)) + 1, 2))
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(edges) - 1)
    e = edges[k]
    px, py, h = graph.interpolate(e, np.clip(s - cum[k], 0.0, L[k]))
    lane = (np.asarray(graph.edge_reverse)[e] >= 0).astype(np.float64)
    rx, ry = np.sin(h) * lane, -np.cos(h) * lane
    step = s[1] - s[0]
    if corner_sigma_m > 0 and step > 0:
        px, py, rx, ry = (
            gaussian_filter1d(v, corner_sigma_m / step, mode="nearest") for v in (px, py, rx, ry)
        )
    dx, dy = np.gradient(px, s), np.gradient(py, s)
    raw = np.arctan2(dy, dx)
    jump = np.abs(np.angle(np.exp(1j * np.diff(raw))))
    rev = np.zeros(len(s), dtype=np.int64)
    np.cumsum(jump > 2.0, out=rev[1:])  # a U-turn at a node: the heading flips
    heading = np.unwrap(raw)
    return RouteGrid(s, px, py, rx, ry, heading, np.gradient(heading, s), rev)


def fit_along_route(
    s0: np.ndarray,
    t: np.ndarray,
    zx: np.ndarray,
    zy: np.ndarray,
    w: np.ndarray,
    dr: DeadReckoning,
    idx: np.ndarray,
    grid: RouteGrid,
    config,
    iters: int = 4,
) -> np.ndarray:
    """Along-route distance of each fix of one stretch, with dead reckoning.

    Gauss-Newton on a sparse linear least-squares problem, linearised on the route's
    path at the current positions (``s0`` to start). Unknowns: per fix the along-route
    distance ``s`` and the 2-D GPS bias ``b``, and, with steering, a heading offset
    (drifting slowly); per stretch the lane offset ``l`` to the right of two-way roads,
    the odometer's scale, the length the car cuts off a turn and the steering's scale.

    - a fix at ``z`` observes ``p(s) + l·r(s) + b``, white noise ``gps_white_sigma_m``,
      weighted by ``w``;
    - ``b`` is first-order Gauss-Markov (``gps_bias_sigma_m``, ``gps_bias_tau_s``);
    - the odometer observes ``s[i+1] - s[i]`` (``odometry_rel``, ``odometry_abs_m``),
      less what a turn of ``Δθ`` changes: ``l·Δθ`` longer on a left turn, a cut
      ``c·|Δθ|`` shorter on both (``odometry_turn_m`` of slack per radian);
    - the heading turned observes the path's heading at ``s`` (``yaw_sigma_rad``), up to
      the offset.

    Parameters
    ----------
    s0
        Starting along-route positions (m, the monotone fit).
    t, zx, zy, w
        Fix times (s, increasing), positions (m) and weights (0..1).
    dr, idx
        Dead reckoning of the trace and the fixes' indices into it.
    grid
        The route stretch (:func:`route_grid`).
    config
        An :class:`~mapfeat.match.config.OdometryConfig`.
    iters
        Most Gauss-Newton steps (it stops when no fix moves by 5 cm).

    Returns
    -------
    numpy.ndarray
        Along-route distance of each fix (m), within the grid.
    """
    cfg = config
    o_ok = np.diff(dr.odo_gap[idx]) == 0
    s0 = np.clip(np.asarray(s0, dtype=np.float64), grid.s[0], grid.s[-1])
    if not o_ok.any():  # no distance known between any two of these fixes
        return s0
    s = _solve(s0, t, zx, zy, w, dr, idx, grid, cfg, iters, None)
    if dr.yaw is None or cfg.yaw_sigma_rad <= 0:
        return s
    # the steering only where it agrees with the route the odometer placed the car on:
    # a stuck sensor, a flipped sign or a far-off steering ratio would bend the fit
    yaw = dr.yaw[idx]
    h = grid.at(s)[4]
    ok = (np.diff(dr.yaw_gap[idx]) == 0) & np.isfinite(np.diff(yaw))
    ok &= np.diff(grid.reversal[np.searchsorted(grid.s, s)]) == 0
    dh, dy = np.diff(h)[ok], np.diff(yaw)[ok]
    turned, yy = float(np.abs(dh).sum()), float(dy @ dy)
    if turned < 0.5 or yy <= 0:  # nothing to learn from the heading
        return s
    k = float(dh @ dy) / yy
    if not 0.5 <= k <= 2.0 or float(((dh - k * dy) ** 2).sum()) > 0.25 * float(dh @ dh):
        return s
    return _solve(s, t, zx, zy, w, dr, idx, grid, cfg, iters, k)


def _solve(s, t, zx, zy, w, dr, idx, grid, cfg, iters: int, kappa: float | None) -> np.ndarray:
    """Gauss-Newton of :func:`fit_along_route` from ``s``; with the heading when
    ``kappa`` (the steering's scale, estimated beforehand) is given."""
    n = len(s)
    use_yaw = kappa is not None
    # unknowns: per fix (s, bx, by[, theta]) interleaved, so that the normal matrix is
    # banded; then per stretch (lane, odometer scale, cut[, steering scale])
    P = 4 if use_yaw else 3
    f = np.arange(n) * P
    fa, fb = f[:-1], f[1:]  # fix i, fix i + 1
    iL, iK, iC, iY = n * P, n * P + 1, n * P + 2, n * P + 3
    nl, nu = n * P, n * P + (4 if use_yaw else 3)
    phi = np.exp(-np.diff(t) / cfg.gps_bias_tau_s)
    wb = 1.0 / (cfg.gps_bias_sigma_m**2 * np.maximum(1.0 - phi * phi, 1e-9))
    o_ok = np.diff(dr.odo_gap[idx]) == 0
    dodo = np.where(o_ok, np.diff(dr.odo[idx]), 0.0)
    # an integrated wheel speed drifts as a random walk in time: its absolute variance
    # grows with the step's duration (per second at 1 Hz, a tenth of it per 10 Hz step)
    vo = (cfg.rel * dodo) ** 2 + cfg.abs_m**2 * (1.0 if dr.per_step else np.diff(t))
    wg = w / cfg.gps_white_sigma_m**2
    if use_yaw:
        yaw = dr.yaw[idx]
        dyaw = np.diff(yaw)
        y_ok = (np.diff(dr.yaw_gap[idx]) == 0) & np.isfinite(dyaw)
        yaw = np.where(np.isfinite(yaw), yaw, 0.0)
        vq = cfg.yaw_drift_rad_per_s**2 * np.diff(t) + (0.05 * np.nan_to_num(dyaw)) ** 2
    one = np.ones(n)
    lo, hi = grid.s[0], grid.s[-1]
    for _ in range(iters):
        px, py, rx, ry, h, dh_ds = grid.at(s)
        tx, ty = np.cos(h), np.sin(h)
        dhs = np.diff(h)
        dh = np.abs(dhs)
        lane_i = np.hypot(rx, ry)[:-1]
        wo = np.where(o_ok, 1.0 / (vo + (cfg.turn_m * dh) ** 2), 0.0)
        eqs = _Normal(nl, nu - nl, 2 * P - 1)
        add = eqs.add
        # the fixes
        add([(f, tx), (f + 1, one), (iL, rx)], zx - px + tx * s, wg, n)
        add([(f, ty), (f + 2, one), (iL, ry)], zy - py + ty * s, wg, n)
        # odometer
        add([(fb, 1.0), (fa, -1.0), (iK, -dodo), (iL, dhs * lane_i), (iC, -dh)], 0.0, wo, n - 1)
        # GPS bias, both axes
        for j in (1, 2):
            add([(fb + j, 1.0), (fa + j, -phi)], 0.0, wb, n - 1)
            add([(j, 1.0)], 0.0, 1.0 / cfg.gps_bias_sigma_m**2, 1)
        # weak priors: odometer scale 1 (±5 %), lane offset and corner cut 0 (±3 m)
        add([(iK, 1.0)], 1.0, 1.0 / 0.05**2, 1)
        add([(iL, 1.0)], 0.0, 1.0 / 9.0, 1)
        add([(iC, 1.0)], 0.0, 1.0 / 9.0, 1)
        if use_yaw:
            # heading: h(s) - k·yaw - theta = 0, linearised in s; theta drifts slowly and
            # is free across a U-turn at a node
            add([(f, dh_ds), (iY, -yaw), (f + 3, -1.0)], dh_ds * s - h, 1 / cfg.yaw_sigma_rad**2, n)
            same = y_ok & (np.diff(grid.reversal[np.searchsorted(grid.s, s)]) == 0)
            add([(fb + 3, 1.0), (fa + 3, -1.0)], 0.0, np.where(same, 1.0 / vq, 0.0), n - 1)
            add([(iY, 1.0)], kappa, 1.0 / 0.1**2, 1)
        sol = eqs.solve()
        s_new = np.clip(sol[f], lo, hi)
        moved = float(np.max(np.abs(s_new - s)))
        s = s_new
        if moved < 0.05:
            break
    return s


class _Normal:
    """The normal equations ``N x = g`` of a weighted linear least-squares problem,
    summed a block of equations at a time: banded (half-bandwidth ``bw``) in the first
    ``nl`` unknowns, dense in the ``ng`` others. The same sums as ``Aᵀ W A`` and
    ``Aᵀ W b`` of the stacked rows, without building the sparse ``A``: each pair of a
    row's terms adds ``w·v·v'`` to one cell, in half the time of building ``A`` and
    its sparse products (docs/match.md, step 12)."""

    def __init__(self, nl: int, ng: int, bw: int) -> None:
        self.nl, self.ng, self.bw = nl, ng, bw
        self.band: list = []  # (flat index into the upper band, value)
        self.cross: list = []  # (flat index into N[nl:, :nl], value)
        self.rhs: list = []  # (local unknown, value)
        self.Ngg = np.zeros((ng, ng))
        self.gg = np.zeros(ng)

    def add(self, cols_vals, b, wt, m: int) -> None:
        """``m`` equations ``sum(v * x[c]) = b`` of weight ``wt`` (each broadcast to m);
        a column is an array (one unknown of the band per row) or one unknown."""
        nl, bw = self.nl, self.bw
        # the weights as an m-vector carry every product below to m rows (a value may
        # stay a scalar: no broadcast views to build)
        wt = wt if np.ndim(wt) else np.full(m, float(wt))
        wb = wt * b
        terms = []
        for c, v in cols_vals:
            local = np.ndim(c) > 0 or c < nl
            if local:
                c = c if np.ndim(c) else np.full(m, c)
            else:
                c = int(c) - nl
            terms.append((c, v, local))
        for k, (ck, vk, lk) in enumerate(terms):
            wv = wt * vk
            if lk:
                self.rhs.append((ck, wv * b))
            else:
                self.gg[ck] += float((vk * wb).sum())
            for j in range(k, len(terms)):
                cl, vl, ll = terms[j]
                q = wv * vl
                if lk and ll:
                    if j > k:  # two terms: their cross term, twice on one cell
                        q = np.where(ck == cl, 2.0 * q, q)
                    r, c = np.minimum(ck, cl), np.maximum(ck, cl)
                    self.band.append(((bw + r - c) * nl + c, q))
                elif lk or ll:
                    g, c = (cl, ck) if lk else (ck, cl)
                    self.cross.append((g * nl + c, q))
                else:
                    v = float(q.sum())
                    if j == k:
                        self.Ngg[ck, ck] += v
                    else:
                        self.Ngg[ck, cl] += v
                        self.Ngg[cl, ck] += v

    def solve(self) -> np.ndarray:
        """The least-squares solution: banded Cholesky for the first ``nl`` unknowns,
        a Schur complement for the few others."""
        nl, ng, bw = self.nl, self.ng, self.bw

        def total(parts, size):
            idx = np.concatenate([p[0] for p in parts])
            val = np.concatenate([p[1] for p in parts])
            return np.bincount(idx, weights=val, minlength=size)

        ab = total(self.band, (bw + 1) * nl).reshape(bw + 1, nl)
        Ngl = total(self.cross, ng * nl).reshape(ng, nl)
        gl = total(self.rhs, nl)
        X = solveh_banded(ab, np.column_stack([gl, Ngl.T]), check_finite=False)
        S = self.Ngg - Ngl @ X[:, 1:]
        xg = np.linalg.solve(S, self.gg - Ngl @ X[:, 0])
        return np.concatenate([X[:, 0] - X[:, 1:] @ xg, xg])


def _shifted(odometer: CanOdometer, by_s: float) -> CanOdometer:
    """The odometer read ``by_s`` seconds later: ``at(t)`` gives the original's
    ``at(t + by_s)``."""
    if by_s == 0:
        return odometer
    return CanOdometer(
        odometer.t - by_s, odometer.odo, odometer.gap, odometer.yaw, odometer.yaw_gap
    )


def scaled_odometer(odometer: CanOdometer, factor: float) -> CanOdometer:
    """The odometer with its speed multiplied by ``factor`` (a unit conversion).

    Parameters
    ----------
    odometer
        The CAN integrals.
    factor
        Speed factor (3.6: m/s logged as km/h).

    Returns
    -------
    CanOdometer
        Distance and heading turned, both proportional to the speed, scaled.
    """
    yaw = odometer.yaw * factor if odometer.yaw is not None else None
    return CanOdometer(odometer.t, odometer.odo * factor, odometer.gap, yaw, odometer.yaw_gap)


def clock_fit_rms(
    odometer: CanOdometer, t, s, piece, offset_s: float, window_s: float = 20.0
) -> tuple[float, int]:
    """How well the odometer read at ``t + offset_s`` follows the fixes' along-route
    positions: the RMS (m) of the residual after each unbroken stretch's scale (clipped
    to 0.8–1.25) and each ``window_s`` window's level (the GPS bias) are taken out.

    Parameters
    ----------
    odometer
        The CAN integrals.
    t, s, piece
        Fix times (s), along-route positions (m) and stretch of route of each.
    offset_s
        Offset tried (s).
    window_s
        Window of one level of the GPS bias (s).

    Returns
    -------
    tuple
        RMS (m; ``inf`` with fewer than 30 fixes under the odometer) and the number of
        fixes it is over.
    """
    tt = np.asarray(t, dtype=np.float64) + offset_s
    g = _at(odometer.t, odometer.gap, tt)
    s = np.asarray(s, dtype=np.float64)
    ok = (g % 2 == 0) & np.isfinite(s)
    if ok.sum() < 30:
        return float("inf"), int(ok.sum())
    # one-dimensional keys (same groups, same order): np.unique over rows is slow
    gk = g[ok].astype(np.int64)
    pk = np.asarray(piece, dtype=np.int64)[ok]
    _, grp = np.unique(pk * (int(gk.max()) + 1) + gk, return_inverse=True)
    grp = grp.ravel()
    ng = int(grp.max()) + 1
    x = np.interp(tt[ok], odometer.t, odometer.odo)
    y = s[ok]
    n = np.bincount(grp, minlength=ng).astype(np.float64)
    xc = x - (np.bincount(grp, x, ng) / n)[grp]
    yc = y - (np.bincount(grp, y, ng) / n)[grp]
    sxx = np.bincount(grp, xc * xc, ng)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.where(sxx > 1e-9, np.bincount(grp, xc * yc, ng) / sxx, 1.0)
    r = y - np.clip(k, 0.8, 1.25)[grp] * x
    wk = np.floor(tt[ok] / window_s).astype(np.int64)
    wk -= wk.min()
    _, win = np.unique(grp * (int(wk.max()) + 1) + wk, return_inverse=True)
    win = win.ravel()
    nw = int(win.max()) + 1
    r = r - (np.bincount(win, r, nw) / np.bincount(win, minlength=nw))[win]
    return float(np.sqrt(np.mean(r * r))), int(ok.sum())


def speed_ratio(odometer: CanOdometer, t, s, piece) -> float | None:
    """The whole distance the CAN speed integrates to, against the whole distance along
    the matched route (``None`` where the route covers under 200 m). Over whole logs,
    the ratio does not depend on the clocks' offset.

    Parameters
    ----------
    odometer
        The CAN integrals.
    t, s, piece
        Fix times (s), along-route positions (m) and stretch of route of each.

    Returns
    -------
    float or None
        1 for a CAN speed in km/h; 1/3.6 for m/s logged as km/h.
    """
    s = np.asarray(s, dtype=np.float64)
    piece = np.asarray(piece)
    ok = np.flatnonzero(np.isfinite(s))
    if len(ok) < 2:
        return None
    cut = np.r_[0, np.flatnonzero(np.diff(piece[ok])) + 1, len(ok)]
    ds = float(np.sum(s[ok[cut[1:] - 1]] - s[ok[cut[:-1]]]))
    if ds < 200.0:
        return None
    return float(odometer.odo[-1] - odometer.odo[0]) / ds


def check_can(odometer: CanOdometer, t, s, piece, cfg):
    """Check a CAN log against the drive's GPS before its dead reckoning is used: the
    speed's unit, then the clock's offset (the leap-second offsets tried first, then a
    search over ± ``offset_max_s``), then the fit at that offset.

    Parameters
    ----------
    odometer
        The CAN integrals.
    t, s, piece
        The reliable fixes' times (s), along-route positions without the odometer (m)
        and stretches of route.
    cfg
        The :class:`~mapfeat.match.config.CanConfig`.

    Returns
    -------
    tuple
        ``(odometer, offset, notes)``: the odometer to use (converted where its unit
        was wrong; ``None``: dropped), the clock offset (s; ``None``: not estimated)
        and warnings, one line each.
    """
    notes: list[str] = []
    ratio = speed_ratio(odometer, t, s, piece)
    if ratio is not None and cfg.speed_ratio_min <= ratio * 3.6 <= cfg.speed_ratio_max:
        odometer = scaled_odometer(odometer, 3.6)
        notes.append(
            f"CAN speed_kmh looks like m/s (the log's distance is {ratio:.2f} x the "
            "route's): converted to km/h"
        )
    offset = None
    if cfg.offset_max_s > 0:
        offset = _search_offset(odometer, t, s, piece, cfg)
    rms, n = clock_fit_rms(odometer, t, s, piece, offset or 0.0)
    if offset is not None and n < max(30, len(t) // 2):
        rms = float("inf")  # the logs barely overlap at that offset: not a fit
    if n >= 30 and rms > cfg.max_fit_m:
        at = f"{offset:+.1f} s" if offset is not None else "any offset within the search"
        return (
            None,
            None,
            (
                *notes,
                f"CAN log dropped: it does not fit the GPS at {at} (RMS {rms:.1f} m along the "
                f"route, limit {cfg.max_fit_m:g} m): another drive's log, or a clock offset "
                f"beyond ±{cfg.offset_max_s:g} s",
            ),
        )
    if offset is not None and abs(offset) > cfg.offset_fine_s:
        notes.append(f"CAN clock offset {offset:+.2f} s against the GPS: corrected")
    return odometer, offset, tuple(notes)


def _search_offset(odometer: CanOdometer, t, s, piece, cfg) -> float | None:
    """The CAN clock's offset: the prior offsets are tried first (in the order of how
    well the log fits at each), each refined within ± ``offset_fine_s`` until one fits;
    a search over the whole range only where none does."""
    fine = min(cfg.offset_fine_s, cfg.offset_max_s)
    # an offset is judged only where the odometer covers half the fixes or more: over a
    # few fixes at the ends of the logs, noise fits by chance
    least = max(30, len(t) // 2)

    def rms(d: float) -> float:
        r, n = clock_fit_rms(odometer, t, s, piece, d)
        return r if n >= least else float("inf")

    found = []
    # the priors in the order of their fit as they are; each refined until one fits
    priors = [p for p in cfg.offset_prior_s if abs(p) <= cfg.offset_max_s]
    for p in sorted(priors, key=rms):
        d = can_clock_offset(_shifted(odometer, p), t, s, piece, fine)
        if d is not None:
            found.append((rms(p + d), p + d))
            if found[-1][0] <= cfg.max_fit_m:
                break
    if not any(r <= cfg.max_fit_m for r, _ in found) and cfg.offset_max_s > fine:
        grid = np.arange(-cfg.offset_max_s, cfg.offset_max_s + 0.5, 1.0)
        fit = np.array([rms(float(g)) for g in grid])
        if np.isfinite(fit).any():
            g = float(grid[int(np.argmin(fit))])
            d = can_clock_offset(_shifted(odometer, g), t, s, piece, fine)
            d = g + d if d is not None else g
            found.append((rms(d), d))
    found = [f for f in found if np.isfinite(f[0])]
    if not found:
        return None
    return min(found)[1]
