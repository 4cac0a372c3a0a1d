"""The matcher's first phase: what the trace observes.

From a trace (and optionally its CAN log) this builds, for the valid fixes in time
order, their positions in the graph's projection, their road candidates, the GPS noise
σ_z, the dead reckoning, and the HMM's steps: the fixes the lattice decodes, after
lone GPS jumps and parked excursions are left out, dense stretches are thinned and
stops merged into one observation. Every record is frozen; the next phase
(:mod:`mapfeat.match.lattice`) reads them and changes nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
from numpy.lib.stride_tricks import sliding_window_view

from mapfeat.errors import InputError, MatchError, OffMapError, TraceSpeedError
from mapfeat.match.odometry import (
    CanOdometer,
    DeadReckoning,
    can_odometer,
    can_times,
    dead_reckoning,
)

__all__ = [
    "trace_times",
    "Fixes",
    "Candidates",
    "Steps",
    "Observation",
    "read_fixes",
    "find_candidates",
    "estimate_sigma",
    "observe",
    "read_dead_reckoning",
    "make_steps",
    "check_not_swapped",
    "check_extent",
    "check_speed",
    "to_datetime",
    "thin",
    "standing",
    "excursions",
    "fix_spikes",
]

_MAD = 1.4826
_NAT = np.iinfo(np.int64).min


@dataclass(frozen=True)
class Fixes:
    """The trace's valid fixes, in time order (stable), in the graph's projection.

    Attributes
    ----------
    n
        Rows of the input trace.
    ts_us
        Every input row's time (epoch µs; ``int64`` minimum where unreadable), int64[n].
    order
        The input row of each valid fix (a time, and finite, in-range coordinates), in
        time order, int64[m].
    t
        Seconds since the first valid fix, float64[m].
    lat, lon
        WGS84 degrees, float64[m].
    x, y
        Graph projection (m); 0 where the projection is not finite, float64[m].
    finite
        Whether the projection is finite, bool[m].
    radius
        Candidate search radius (m; 0 where the projection is not finite), float64[m].
    speed_kmh
        The GPS's own speed (km/h), float64[m], or ``None`` without that column.
    """

    n: int
    ts_us: np.ndarray
    order: np.ndarray
    t: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    x: np.ndarray
    y: np.ndarray
    finite: np.ndarray
    radius: np.ndarray
    speed_kmh: np.ndarray | None

    @property
    def m(self) -> int:
        """Number of valid fixes."""
        return len(self.order)


@dataclass(frozen=True)
class Candidates:
    """Road candidates of a set of points, nearest first per point (CSR layout).

    Attributes
    ----------
    point
        The point of each candidate (sorted), int64[c].
    edge, offset, dist, px, py
        Edge index, offset along it (m), distance from the point (m) and the snapped
        position (graph projection, m) of each candidate.
    first
        ``first[i]:first[i+1]`` are point ``i``'s candidates, int64[points + 1].
    """

    point: np.ndarray
    edge: np.ndarray
    offset: np.ndarray
    dist: np.ndarray
    px: np.ndarray
    py: np.ndarray
    first: np.ndarray

    @property
    def has(self) -> np.ndarray:
        """Whether each point has at least one candidate."""
        return np.diff(self.first) > 0


@dataclass(frozen=True)
class Steps:
    """The HMM's observations: one per kept fix, or per stop (its fixes merged).

    Attributes
    ----------
    used
        Valid fixes in the HMM's reach (with candidates, not a lone jump, not parked
        away from the car), time order, int64.
    kept
        The valid fix of each step (a stop's first fix), int64[s].
    x, y, t
        The step's observed position (m) and time (s): the fix itself, or a stop's
        median position at its fixes' mean time.
    single
        Whether the step is the fix itself (not a merged stop), bool[s].
    gap_fix
        Fixes followed by a time gap longer than ``max_gap_s``, int64.
    """

    used: np.ndarray
    kept: np.ndarray
    x: np.ndarray
    y: np.ndarray
    t: np.ndarray
    single: np.ndarray
    gap_fix: np.ndarray

    def without(self, drop: np.ndarray) -> Steps:
        """These steps less the steps ``drop`` (indices)."""
        keep = np.ones(len(self.kept), dtype=bool)
        keep[drop] = False
        return Steps(
            self.used,
            self.kept[keep],
            self.x[keep],
            self.y[keep],
            self.t[keep],
            self.single[keep],
            self.gap_fix,
        )


@dataclass(frozen=True)
class Observation:
    """Everything the lattice and the placement read about one trace.

    Attributes
    ----------
    fixes
        The valid fixes.
    cands
        Every valid fix's candidates.
    sigma
        GPS noise σ_z (m) used by the emission, the thinning and the stop model.
    steps
        The HMM's observations.
    odometer
        The CAN integrals, or ``None``.
    dr
        Dead reckoning at the fix times (from the CAN or the GPS speed), or ``None``.
    jumps, parked
        Fixes left out as lone GPS jumps, and as parked excursions.
    notes
        Warnings about the inputs (one line each) for the caller and the lineage.
    """

    fixes: Fixes
    cands: Candidates
    sigma: float
    steps: Steps
    odometer: CanOdometer | None
    dr: DeadReckoning | None
    jumps: int
    parked: int
    notes: tuple[str, ...] = ()


# ---------------------------------------------------------------------- columns, time
def to_datetime(col: pd.Series) -> pd.Series:
    """Timestamps as ``datetime64[us, UTC]``; numbers are epoch seconds; bad values NaT.

    Parameters
    ----------
    col
        A ``ts`` column.

    Returns
    -------
    pandas.Series
        The times, index reset.
    """
    if pd.api.types.is_numeric_dtype(col) and not pd.api.types.is_bool_dtype(col):
        ts = pd.to_datetime(col, unit="s", utc=True, errors="coerce")
    else:
        ts = pd.to_datetime(col, utc=True, errors="coerce")
    return ts.dt.as_unit("us").reset_index(drop=True)


def trace_times(trace: pd.DataFrame) -> tuple[pd.Series, np.ndarray]:
    """Check that ``trace`` is a DataFrame with ``ts``, ``lat``, ``lon``; its fix times.

    Parameters
    ----------
    trace
        The GPS trace.

    Returns
    -------
    ts : pandas.Series
        The ``ts`` column as UTC datetimes (NaT where unreadable).
    ts_us : numpy.ndarray
        The same as int64 microseconds since the epoch.

    Raises
    ------
    InputError
        If ``trace`` is not a DataFrame or lacks ``ts``, ``lat`` or ``lon``.
    """
    if not isinstance(trace, pd.DataFrame):
        raise InputError(f"trace must be a pandas DataFrame, got {type(trace).__name__}")
    missing = [c for c in ("ts", "lat", "lon") if c not in trace.columns]
    if missing:
        raise InputError(f"trace lacks column(s) {', '.join(missing)} (needs ts, lat, lon)")
    ts = to_datetime(trace["ts"])
    ts_us = ts.dt.tz_localize(None).to_numpy(dtype="datetime64[us]").view(np.int64).copy()
    return ts, ts_us


def _numeric(trace: pd.DataFrame, name: str) -> np.ndarray | None:
    if name not in trace.columns:
        return None
    return pd.to_numeric(trace[name], errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)


def read_fixes(graph, trace: pd.DataFrame, cfg) -> Fixes:
    """The valid fixes of ``trace`` in time order, projected, with their search radius.

    Parameters
    ----------
    graph
        The ``RoadGraph`` (its projection).
    trace
        Fixes with ``ts``, ``lat``, ``lon`` and optionally ``accuracy_m``, ``speed_kmh``.
    cfg
        The :class:`~mapfeat.match.config.CandidateConfig`.

    Returns
    -------
    Fixes
        The valid fixes.

    Raises
    ------
    InputError
        If ``trace`` is not a DataFrame or lacks ``ts``, ``lat`` or ``lon``.
    """
    ts, ts_us = trace_times(trace)
    lat, lon = _numeric(trace, "lat"), _numeric(trace, "lon")
    acc, spd = _numeric(trace, "accuracy_m"), _numeric(trace, "speed_kmh")
    valid = (
        (ts_us != _NAT)
        & np.isfinite(lat)
        & np.isfinite(lon)
        & (np.abs(lat) <= 90)
        & (np.abs(lon) <= 180)
    )
    order = np.flatnonzero(valid)
    order = order[np.argsort(ts_us[order], kind="stable")]
    m = len(order)
    t = (ts_us[order] - (ts_us[order[0]] if m else 0)) / 1e6
    x, y = graph.to_xy(lon[order], lat[order])
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    radius = np.full(m, cfg.search_radius_m)
    if acc is not None:
        a = acc[order]
        ok = np.isfinite(a) & (a > 0)
        radius[ok] = np.clip(cfg.accuracy_factor * a[ok], cfg.min_radius_m, cfg.max_radius_m)
    fin = np.isfinite(x) & np.isfinite(y)
    if m and not fin.all():
        radius[~fin] = 0.0
        x = np.where(fin, x, 0.0)
        y = np.where(fin, y, 0.0)
    return Fixes(
        len(ts_us),
        ts_us,
        order,
        t,
        lat[order],
        lon[order],
        x,
        y,
        fin,
        radius,
        spd[order] if spd is not None else None,
    )


def check_not_swapped(box, lat: np.ndarray, lon: np.ndarray, margin_deg: float = 0.05) -> None:
    """Refuse a trace that lies outside the graph's nodes' lon/lat ``box`` only because
    lat and lon are swapped.

    Parameters
    ----------
    box
        ``(min, max)`` of the graph's ``node_lonlat``; ``None``: no nodes.
    lat, lon
        The fixes (degrees).
    margin_deg
        Margin of the box.

    Raises
    ------
    MatchError
        If the fixes lie in the box only with lat and lon swapped.
    """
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


# ---------------------------------------------------------------------- candidates
def find_candidates(graph, x, y, radius, k: int, finite=None) -> Candidates:
    """The road candidates of points: at most ``k`` edges within ``radius``, nearest first.

    Parameters
    ----------
    graph
        The ``RoadGraph``.
    x, y, radius
        Points (graph projection, m) and their search radii (m).
    k
        Candidates per point at most.
    finite
        Whether each point is usable (others get no candidate); default all.

    Returns
    -------
    Candidates
        CSR per point.
    """
    x = np.asarray(x, dtype=np.float64)
    m = len(x)
    if m:
        cand = graph.nearest_edges(x, y, radius, k=k)
        pt = np.asarray(cand.point, dtype=np.int64)
        keep = finite[pt] if finite is not None and not finite.all() else slice(None)
        pt = pt[keep]
        edge = np.asarray(cand.edge, dtype=np.int64)[keep]
        dist = np.asarray(cand.dist, dtype=np.float64)[keep]
        off = np.asarray(cand.offset, dtype=np.float64)[keep]
        px = np.asarray(cand.px, dtype=np.float64)[keep]
        py = np.asarray(cand.py, dtype=np.float64)[keep]
    else:
        pt = edge = np.zeros(0, dtype=np.int64)
        dist = off = px = py = np.zeros(0)
    first = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(np.bincount(pt, minlength=m), out=first[1:])
    return Candidates(pt, edge, off, dist, px, py, first)


def estimate_sigma(cands: Candidates, cfg) -> float:
    """GPS noise σ_z: the configured one, else 1.4826 × the median distance of each fix
    to its nearest candidate, clipped to [``sigma_min``, ``sigma_max``].

    Parameters
    ----------
    cands
        The fixes' candidates.
    cfg
        The :class:`~mapfeat.match.config.EmissionConfig`.

    Returns
    -------
    float
        σ_z (m).
    """
    if cfg.sigma_z is not None:
        return float(cfg.sigma_z)
    has = cands.has
    if not has.any():
        return float(cfg.sigma_min)
    sigma = _MAD * float(np.median(cands.dist[cands.first[:-1][has]]))
    return float(np.clip(sigma, cfg.sigma_min, cfg.sigma_max))


# ---------------------------------------------------------------------- odometry
def read_dead_reckoning(fixes: Fixes, can: pd.DataFrame | None, cfg):
    """The CAN odometer and the dead reckoning at the fix times.

    Parameters
    ----------
    fixes
        The valid fixes.
    can
        The drive's CAN log (``ts``, ``speed_kmh``, optionally ``steering_deg``), or
        ``None``.
    cfg
        The :class:`~mapfeat.match.config.OdometryConfig`.

    Returns
    -------
    tuple
        ``(odometer, dr)``: the :class:`CanOdometer` (or ``None``) and the
        :class:`DeadReckoning` at the fix times from it or from the GPS speed (or
        ``None``).

    Raises
    ------
    InputError
        If ``can`` lacks ``ts`` or ``speed_kmh``.
    """
    if not cfg.enabled or fixes.m < 2:
        return None, None
    if can is not None and len(can):
        lack = [c for c in ("ts", "speed_kmh") if c not in can.columns]
        if lack:
            raise InputError(f"can lacks column(s) {', '.join(lack)} (needs ts, speed_kmh)")
        odom = can_odometer(
            can_times(can, int(fixes.ts_us[fixes.order[0]])),
            pd.to_numeric(can["speed_kmh"], errors="coerce").to_numpy(np.float64),
            pd.to_numeric(can["steering_deg"], errors="coerce").to_numpy(np.float64)
            if "steering_deg" in can.columns
            else None,
            steering_ratio=cfg.steering_ratio,
            wheelbase_m=cfg.wheelbase_m,
        )
        return odom, (odom.at(fixes.t) if odom is not None else None)
    if fixes.speed_kmh is not None:
        return None, dead_reckoning(fixes.t, gps_speed_kmh=fixes.speed_kmh)
    return None, None


# ---------------------------------------------------------------------- steps
def _drop_jumps(fixes: Fixes, used: np.ndarray, sigma: float, cfg) -> np.ndarray:
    """``used`` less its lone GPS jumps: a fix far from both of its neighbours, which lie
    close together and a few seconds apart; no car drives out and back that fast."""
    if not (cfg.outlier_skip and cfg.outlier_fix_max_dt_s > 0 and len(used) > 2):
        return used
    spk = fix_spikes(
        fixes.t[used], fixes.x[used], fixes.y[used], 6.0 * sigma, cfg.outlier_fix_max_dt_s
    )
    return np.delete(used, spk) if len(spk) else used


def _drop_excursions(fixes: Fixes, used: np.ndarray, dr, odom, cfg) -> tuple[np.ndarray, int]:
    """``used`` less the fixes of parked excursions (the car parked and the GPS went on
    without it, carried away on foot or drifting: they say nothing about the route),
    and the count of valid fixes in such excursions."""
    if not (cfg.excursion_min_s > 0 and len(used) > 4):
        return used, 0
    f = np.flatnonzero(fixes.finite)
    exc = np.zeros(fixes.m, dtype=bool)
    moved = None
    if odom is not None:  # the wheels say whether the car moved
        # (NaN outside the bus's span; a silent stretch counts nothing)
        moved = np.where(dr.odo_gap % 2 == 0, dr.odo, np.nan)[f]
    exc[f] = excursions(
        fixes.t[f],
        fixes.x[f],
        fixes.y[f],
        cfg.excursion_min_s,
        cfg.excursion_speed_mps,
        cfg.excursion_radius_m,
        odo=moved,
    )
    return (used[~exc[used]] if exc.any() else used), int(exc.sum())


def make_steps(fixes: Fixes, used: np.ndarray, sigma: float, cfg) -> Steps:
    """Thin the fixes in the HMM's reach into its steps, merging stops.

    Parameters
    ----------
    fixes
        The valid fixes.
    used
        The fixes in the HMM's reach (time order).
    sigma
        σ_z (m).
    cfg
        The :class:`~mapfeat.match.config.MatchConfig` (its ``stops`` and ``segments``).

    Returns
    -------
    Steps
        The HMM's observations.
    """
    x, y, t = fixes.x, fixes.y, fixes.t
    st, sg = cfg.stops, cfg.segments
    # a raw time gap (between any two consecutive valid fixes) follows this fix
    raw_gaps = np.zeros(fixes.m, dtype=np.int64)
    if fixes.m > 1:
        np.cumsum(np.diff(t) > sg.max_gap_s, out=raw_gaps[1:])
    gap_after = np.zeros(len(used), dtype=bool)
    gap_after[:-1] = np.diff(raw_gaps[used]) > 0
    min_dist = st.thin_factor * sigma
    kept = thin(used, x, y, min_dist, gap_after)
    merged = np.zeros(len(kept), dtype=bool)
    if st.stop_radius_factor > 0 and st.stop_window_s > 0 and len(kept) > 2:
        still, mx, my = standing(
            t[used],
            x[used],
            y[used],
            st.stop_window_s,
            st.stop_radius_factor * sigma,
            int(st.stop_min_fixes),
        )
        if still.any():
            kept, merged = thin(used, x, y, min_dist, gap_after, still=(still, mx, my))
    nk = len(kept)
    hx, hy, ht = x[kept], y[kept], t[kept]
    if nk and merged.any():
        # a stop is observed once: its fixes' median position (robust to GPS
        # outliers) at their mean time
        label = np.searchsorted(kept, used, side="right") - 1
        ccount = np.bincount(label, minlength=nk)
        mt = np.bincount(label, weights=t[used], minlength=nk) / ccount
        hx, hy = hx.copy(), hy.copy()
        bounds = np.searchsorted(used, np.r_[kept, used[-1] + 1])
        for j in np.flatnonzero(merged).tolist():
            pts = used[bounds[j] : bounds[j + 1]]
            hx[j] = np.median(x[pts])
            hy[j] = np.median(y[pts])
        ht = np.where(merged, mt, ht)
    return Steps(used, kept, hx, hy, ht, ~merged, used[gap_after])


def check_extent(fixes: Fixes, extent) -> None:
    """Refuse a trace none of whose fixes lies within the graph's extent (grown by the
    fix's search radius): cheaper than a candidate search, and the message says where
    each lies.

    Parameters
    ----------
    fixes
        The valid fixes.
    extent
        ``(xmin, ymin, xmax, ymax)`` of the graph's geometry (m), or ``None``.

    Raises
    ------
    OffMapError
        If no fix is within reach of the extent.
    """
    if extent is None or fixes.m == 0:
        return
    x0, y0, x1, y1 = extent
    r = fixes.radius
    ok = (
        fixes.finite
        & (fixes.x >= x0 - r)
        & (fixes.x <= x1 + r)
        & (fixes.y >= y0 - r)
        & (fixes.y <= y1 + r)
    )
    if not ok.any():
        raise OffMapError(
            f"the trace lies outside the road graph: its {fixes.m} fixes span lat "
            f"{fixes.lat.min():.5f}..{fixes.lat.max():.5f}, lon {fixes.lon.min():.5f}.."
            f"{fixes.lon.max():.5f}, none within {float(r.max()):g} m of the graph's extent"
        )


def check_speed(fixes: Fixes, warn_mps: float, refuse_mps: float) -> str | None:
    """Check a trace's median speed between consecutive fixes against a car's.

    Parameters
    ----------
    fixes
        The valid fixes.
    warn_mps, refuse_mps
        Above ``warn_mps`` (m/s) a warning, above ``refuse_mps`` an error (0: no check).

    Returns
    -------
    str or None
        The warning, if any.

    Raises
    ------
    TraceSpeedError
        If the median straight-line speed between fixes (those with Δt > 0) exceeds
        ``refuse_mps``.
    """
    if fixes.m < 3 or not (warn_mps > 0 or refuse_mps > 0):
        return None
    ok = fixes.finite[1:] & fixes.finite[:-1]
    dt = np.diff(fixes.t)[ok]
    d = np.hypot(np.diff(fixes.x), np.diff(fixes.y))[ok]
    moving = dt > 0
    if moving.sum() < 2:
        return None
    v = float(np.median(d[moving] / dt[moving]))
    said = f"the trace moves at a median {v:,.0f} m/s between fixes"
    if refuse_mps > 0 and v > refuse_mps:
        raise TraceSpeedError(
            f"{said} (refused above {refuse_mps:g} m/s): a wrong time unit, or not a drive"
        )
    if warn_mps > 0 and v > warn_mps:
        return f"{said}: faster than a car (over {warn_mps:g} m/s); is the time unit right?"
    return None


def observe(graph, trace: pd.DataFrame, can: pd.DataFrame | None, config, box=None, extent=None):
    """The observation phase of one trace.

    Parameters
    ----------
    graph
        The ``RoadGraph``.
    trace
        The fixes.
    can
        The drive's CAN log, or ``None``.
    config
        The :class:`~mapfeat.match.config.MatchConfig`.
    box
        The graph nodes' lon/lat box (``(min, max)``) for the swapped-columns check.
    extent
        The graph's ``(xmin, ymin, xmax, ymax)`` (m) for the off-map check.

    Returns
    -------
    Observation
        The fixes, candidates, σ_z, dead reckoning and steps.

    Raises
    ------
    OffMapError
        If the trace has rows but no fix within reach of a road.
    TraceSpeedError
        If the trace moves faster than a car.
    MatchError
        If lat and lon look swapped, or no row has a readable time and position.
    """
    fixes = read_fixes(graph, trace, config.candidates)
    check_not_swapped(box, fixes.lat, fixes.lon)
    if fixes.n and not fixes.m:
        raise MatchError(f"no usable fix: none of the {fixes.n} rows has a time and a position")
    check_extent(fixes, extent)
    cc = config.candidates
    fast = check_speed(fixes, cc.max_trace_speed_mps, cc.refuse_trace_speed_mps)
    odom, dr = read_dead_reckoning(fixes, can, config.odometry)
    cands = find_candidates(
        graph, fixes.x, fixes.y, fixes.radius, config.candidates.k, fixes.finite
    )
    sigma = estimate_sigma(cands, config.emission)
    used = np.flatnonzero(cands.has)
    notes = [fast] if fast else []
    if fixes.m and not len(used):
        raise OffMapError(
            f"no fix within {float(fixes.radius.max()):g} m of a road of the graph "
            f"({fixes.m} fixes)"
        )
    share = len(used) / max(fixes.m, 1)
    if fixes.m and share < config.candidates.min_matched_share:
        notes.append(
            f"only {share:.0%} of the fixes ({len(used)} of {fixes.m}) lie within "
            f"{float(fixes.radius.max()):g} m of a road of the graph"
        )
    n0 = len(used)
    used = _drop_jumps(fixes, used, sigma, config.outliers)
    jumps = n0 - len(used)
    used, parked = _drop_excursions(fixes, used, dr, odom, config.outliers)
    steps = make_steps(fixes, used, sigma, config)
    return Observation(fixes, cands, sigma, steps, odom, dr, jumps, parked, tuple(notes))


# ---------------------------------------------------------------------- helpers
def thin(cand_pts: np.ndarray, x, y, min_dist: float, gap_after: np.ndarray, still=None):
    """Keep the first and last fix, both fixes around a time gap, and every fix farther
    than ``min_dist`` from the last kept one.

    With ``still`` (from :func:`standing`: whether the car stands at each fix, and the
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


def excursions(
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


def fix_spikes(t, x, y, min_dev: float, max_dt: float) -> np.ndarray:
    """Fixes (time order) that are lone GPS jumps: farther than ``min_dev`` from where
    the neighbouring fixes put the car at its time (linear in time between them), both
    neighbours closer to each other than to it (out and back) and at most ``max_dt``
    seconds apart. The first and last fix are never spikes."""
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


def standing(t, x, y, window_s: float, radius: float, min_fixes: int = 2):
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
