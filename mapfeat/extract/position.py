"""Along-route positions on the 0.1 s grid, from matched fixes and (optionally) CAN speed.

Every matched fix has an edge and an offset; its along-route distance is the start of
that edge's occurrence in the segment's route plus the offset. Positions between fixes
come from linear interpolation in time or, where CAN speed covers the interval, from the
integrated CAN speed reconciled to hit both fixes exactly (see ``docs/features.md``).
"""

from __future__ import annotations

import bisect

import numpy as np

from mapfeat.extract.route import RouteGeometry

__all__ = ["fix_positions", "grid_times", "grid_positions"]


def fix_positions(
    route: RouteGeometry, edge_idx: np.ndarray, offset_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Along-route distance of matched fixes (in time order).

    Each fix is placed on the first occurrence of its edge in the route at or after the
    occurrence of the previous fix (so loops that revisit an edge are followed in order);
    an edge seen only behind that point takes its last occurrence behind. Offsets are
    clamped to the edge. The distances are *not* made monotone here: that is done after
    noise and outliers are handled (:func:`grid_positions`, isotonic regression), so that
    noise ahead is not kept while noise behind is dropped. A U-turn is an explicit
    reversal in the route (edge, then its reverse), so it is forward along ``s`` too.

    Parameters
    ----------
    route
        The segment's route.
    edge_idx
        Edge index of each fix (−1 for unmatched fixes).
    offset_m
        Offset of each fix along its edge (metres on ``edge_len_xy``).

    Returns
    -------
    tuple of numpy.ndarray
        ``(s, ok)``: along-route distances (NaN where ``ok`` is False) and whether the fix
        lies on the route.
    """
    occ: dict[int, list[int]] = {}
    for p, e in enumerate(route.edges.tolist()):
        occ.setdefault(e, []).append(p)
    n = len(edge_idx)
    pos = np.full(n, -1, np.int64)
    ptr = 0
    for i, e in enumerate(np.asarray(edge_idx, np.int64).tolist()):
        lst = occ.get(e)
        if lst is None:
            continue
        j = bisect.bisect_left(lst, ptr)
        if j < len(lst):
            p = lst[j]
            ptr = p
        else:
            p = lst[-1]
        pos[i] = p
    ok = pos >= 0
    lens = np.diff(route.edge_start)
    pp = np.maximum(pos, 0)
    off = np.clip(np.nan_to_num(np.asarray(offset_m, np.float64)), 0.0, lens[pp])
    s = np.where(ok, route.edge_start[pp] + off, np.nan)
    return s, ok


def grid_times(t0_us: int, t1_us: int, step_us: int) -> np.ndarray:
    """Grid times: the multiples of ``step_us`` within ``[t0_us, t1_us]``.

    Parameters
    ----------
    t0_us, t1_us
        Span in integer microseconds since the epoch.
    step_us
        Grid step in microseconds.

    Returns
    -------
    numpy.ndarray
        int64 microseconds.
    """
    a = -(-t0_us // step_us)
    b = t1_us // step_us
    return np.arange(a, b + 1, dtype=np.int64) * step_us


def _local_linear(t: np.ndarray, r: np.ndarray, run: np.ndarray, half: float) -> np.ndarray:
    """Local linear regression of ``r`` on ``t`` at every ``t``, within ``±half`` seconds
    and the same ``run``; one robust pass drops points far off the first fit."""
    n = len(t)
    lo = np.searchsorted(t, t - half, side="left")
    hi = np.searchsorted(t, t + half, side="right")
    k = int(max((np.arange(n) - lo).max(), (hi - 1 - np.arange(n)).max(), 0))
    idx = np.arange(n)[:, None] + np.arange(-k, k + 1)[None, :]
    ok = (idx >= 0) & (idx < n)
    idx = np.clip(idx, 0, n - 1)
    dt = t[idx] - t[:, None]
    w = (ok & (np.abs(dt) <= half + 1e-9) & (run[idx] == run[:, None])).astype(np.float64)
    rr = r[idx]

    def fit(w: np.ndarray) -> np.ndarray:
        s0 = w.sum(1)
        s1 = (w * dt).sum(1)
        s2 = (w * dt * dt).sum(1)
        r0 = (w * rr).sum(1)
        r1 = (w * dt * rr).sum(1)
        det = s0 * s2 - s1 * s1
        with np.errstate(divide="ignore", invalid="ignore"):
            lin = (s2 * r0 - s1 * r1) / det
            mean = r0 / s0
        return np.where(det > 1e-9 * np.maximum(s0 * s2, 1e-300), lin, mean)

    first = fit(w)
    dev = np.abs(rr - first[:, None])
    scale = 1.4826 * np.median(np.abs(r - first))
    w2 = w * (dev <= max(3.0 * scale, 10.0))
    w2[np.arange(n), k] = np.maximum(w2[np.arange(n), k], 1e-6)  # never empty
    return fit(w2)


def _outliers(
    t: np.ndarray, s: np.ndarray, run: np.ndarray, half: float, min_m: float
) -> np.ndarray:
    """Fixes further than ``max(3 robust sigma, min_m)`` from a local linear fit."""
    if len(t) < 4:
        return np.zeros(len(t), bool)
    fit = _local_linear(t, s, run, half)
    dev = np.abs(s - fit)
    scale = 1.4826 * np.median(dev)
    return dev > max(3.0 * scale, min_m)


def grid_positions(
    t_fix: np.ndarray,
    s_fix: np.ndarray,
    t_grid: np.ndarray,
    can_t: np.ndarray | None = None,
    can_v: np.ndarray | None = None,
    can_max_gap: float = 1.0,
    smooth_s: float = 0.0,
    outlier_m: float = 15.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Along-route distance at grid times.

    1. *Outliers.* Fixes further than ``max(3 robust sigma, outlier_m)`` from a local
       linear fit (±3 s) of ``s`` over time are dropped (``outlier_m = inf``: none).
    2. *CAN.* A fix interval ``[t_i, t_i+1]`` is covered by CAN when CAN samples lie on
       both sides and none are further apart than ``can_max_gap``; ``D(t)`` is the
       trapezoid integral of CAN speed. With ``smooth_s > 0`` the fixes of each run of
       covered intervals are replaced by ``D(t_i) + r̂_i``, where ``r̂`` is a local linear
       regression (±``smooth_s`` s, one robust pass) of the GPS-minus-odometry residual
       ``s_i − D(t_i)``: CAN is precise but drifts, GPS is noisy but unbiased.
    3. *Monotone.* The fix distances are replaced by their isotonic (least-squares
       non-decreasing) regression: the car never moves backwards, and noise ahead is not
       favoured over noise behind (a running maximum would creep forward while stopped).
    4. *Grid.* On a covered interval ``s(t) = ŝ_i + (D(t) − D(t_i)) + (t − t_i)/(t_i+1 −
       t_i) · [(ŝ_i+1 − ŝ_i) − (D(t_i+1) − D(t_i))]``: the CAN shape with the remaining
       residual spread linearly, clamped to ``[ŝ_i, ŝ_i+1]``; elsewhere linear in time.
       The positions pass through every (cleaned) fix ``ŝ_i``.

    Parameters
    ----------
    t_fix
        Fix times in seconds (strictly increasing).
    s_fix
        Along-route distances of the fixes.
    t_grid
        Grid times in seconds, within ``[t_fix[0], t_fix[-1]]``.
    can_t, can_v
        CAN times (seconds, increasing) and speeds (m/s), or None.
    can_max_gap
        Largest CAN sample spacing (s) that still counts as coverage.
    smooth_s
        Half window (s) of the residual smoothing; 0 keeps the fixes as they are.
    outlier_m
        Smallest deviation (m) from the local fit that makes a fix an outlier.

    Returns
    -------
    tuple of numpy.ndarray
        ``(s_grid, used_can)``: distances at the grid times and, per grid time, whether
        CAN shaped it.
    """
    from scipy.optimize import isotonic_regression

    t_fix = np.asarray(t_fix, np.float64)
    s_fix = np.asarray(s_fix, np.float64)
    t_grid = np.asarray(t_grid, np.float64)
    if np.isfinite(outlier_m) and len(t_fix) >= 4:
        bad = _outliers(t_fix, s_fix, np.zeros(len(t_fix), np.int64), 3.0, outlier_m)
        if bad.any() and (~bad).sum() >= 2:
            t_fix, s_fix = t_fix[~bad], s_fix[~bad]
    used = np.zeros(len(t_grid), bool)
    have_can = can_t is not None and len(can_t) >= 2 and len(t_fix) >= 2 and len(t_grid) > 0
    if have_can:
        can_t = np.asarray(can_t, np.float64)
        can_v = np.clip(np.nan_to_num(np.asarray(can_v, np.float64)), 0.0, None)
        dist = np.concatenate([[0.0], np.cumsum(0.5 * (can_v[1:] + can_v[:-1]) * np.diff(can_t))])
        gaps = np.concatenate([[0], np.cumsum(np.diff(can_t) > can_max_gap)])
        # coverage of each fix interval
        j0 = np.searchsorted(can_t, t_fix[:-1], side="right") - 1
        j1 = np.searchsorted(can_t, t_fix[1:], side="left")
        covered = (j0 >= 0) & (j1 < len(can_t))
        j0c, j1c = np.clip(j0, 0, len(can_t) - 1), np.clip(j1, 0, len(can_t) - 1)
        covered &= gaps[j1c] - gaps[j0c] == 0
        have_can = bool(covered.any())
    if have_can:
        Df = np.interp(t_fix, can_t, dist)
        if smooth_s > 0:
            run = np.concatenate([[0], np.cumsum(~covered)])
            touch = np.zeros(len(t_fix), bool)
            touch[:-1] |= covered
            touch[1:] |= covered
            r_hat = _local_linear(t_fix, s_fix - Df, run, smooth_s)
            s_fix = np.where(touch, Df + r_hat, s_fix)
    if len(s_fix) > 1:
        s_fix = isotonic_regression(s_fix).x
    s = np.interp(t_grid, t_fix, s_fix)
    if not have_can:
        return s, used
    i = np.clip(np.searchsorted(t_fix, t_grid, side="right") - 1, 0, len(t_fix) - 2)
    c = covered[i]
    D = np.interp(t_grid, can_t, dist)
    ti, tj = t_fix[i], t_fix[i + 1]
    si, sj = s_fix[i], s_fix[i + 1]
    frac = (t_grid - ti) / (tj - ti)
    resid = (sj - si) - (Df[i + 1] - Df[i])
    s_can = np.clip(si + (D - Df[i]) + frac * resid, si, sj)
    s = np.where(c, s_can, s)
    return np.maximum.accumulate(s), c
