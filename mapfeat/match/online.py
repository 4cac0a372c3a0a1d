"""Online (fixed-lag) map matching: fixes pushed one at a time, each emitted after a lag.

:class:`OnlineMatcher` runs the offline matcher's HMM (:mod:`mapfeat.match.lattice`:
the same candidates, emission, route bounds and transitions, on the same turn graph)
step by step. Each fix pushed extends a Viterbi trellis by one layer (and a forward
filter, for ``prob``); a fix is decided once every fix up to ``lag_s`` seconds after it
has been seen: its state is the one on the best path through the fixes seen so far,
backtracked to it, and its ``prob`` the fixed-lag smoothed posterior of its edge.

Guarantees:

* **Causal.** The record of a fix at time ``t`` depends only on the fixes with times up
  to ``t + lag_s``. With ``lag_s = 0`` a fix is emitted by its own :meth:`push`, and
  feeding a prefix of a stream gives exactly the records of that prefix.
* **Bounded lag.** A fix is emitted by the first push of a fix later than ``t + lag_s``
  (or by one at exactly ``t + lag_s``, which it then sees), or by :meth:`flush`.
* **Bounded memory.** Only the trellis layers of the fixes not yet emitted are kept
  (the last ``lag_s`` seconds, and the layer the next fix attaches to), and the last
  ``sigma_window`` distances of the running σ_z estimate.

What the offline matcher does with hindsight and this one does not: the whole trace's
σ_z (here a running estimate over the fixes seen so far, or ``sigma_z`` when set), the
stop model (a stop is one HMM step only offline; here its fixes within ``thin_factor``
× σ_z of the last step are thinned, as offline), dropping lone GPS jumps, the
along-route placement fit and dead reckoning (here a fix is placed at its own
projection onto its edge). Steps unreachable from their neighbour are skipped as
outliers only when the next fix arrives before the step was emitted (``lag_s`` > 0).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import pandas as pd

from mapfeat.errors import InputError
from mapfeat.match.config import MATCHED_COLUMNS, MatchConfig
from mapfeat.match.observe import fix_spikes, trace_times
from mapfeat.match.place import _side_probability
from mapfeat.match.trace import Matcher

__all__ = ["Emitted", "OnlineMatcher", "match_stream", "LAGS_S"]

#: The lags the online matcher is measured at (s).
LAGS_S = (0.0, 1.0, 2.0, 5.0, 10.0)

_MAD = 1.4826  # as the offline σ_z estimate (observe.estimate_sigma)
_LN2 = math.log(2.0)
_NAT = np.iinfo(np.int64).min
# the along-route smoothing of the placement: Gaussian weights of this width in time
# (s), over this many widths either side
_SMOOTH_TAU_S = 1.5
_SMOOTH_REACH = 2.0
_V_STOP = 0.6  # standing (m/s), as offline's stop snap on its fit's speed


@dataclass(frozen=True)
class Emitted:
    """The match of one pushed fix.

    Attributes
    ----------
    seq
        The fix's number in the stream (0 for the first push).
    ts_us
        Its time (epoch µs; ``int64`` minimum where unreadable).
    edge_id
        The matched edge (``None``: unmatched: no road within the search radius, or no
        usable position).
    offset_m
        Offset along the edge from its ``u`` (m; NaN where unmatched).
    snap_lat, snap_lon
        The fix's projection onto the edge (WGS84 degrees; NaN where unmatched).
    dist_m
        Distance from the fix to that point (m).
    prob
        Probability that the fix is on its edge, given the fixes up to the decision.
    segment
        Segment number (+1 at every break: a time gap, a jump, no route).
    break_reason
        Why the segment starts (``gap``, ``no_candidate``, ``speed``, ``unroutable``;
        ``None`` for the first segment).
    decided_us
        Time of the newest fix the decision saw (epoch µs): at most ``ts_us`` + the lag.
    flushed
        Whether :meth:`OnlineMatcher.flush` emitted it (before its lag had passed).
    """

    seq: int
    ts_us: int
    edge_id: int | None
    offset_m: float
    snap_lat: float
    snap_lon: float
    dist_m: float
    prob: float
    segment: int
    break_reason: str | None
    decided_us: int
    flushed: bool = False

    @property
    def ts(self) -> pd.Timestamp:
        """The fix's time (UTC)."""
        return pd.Timestamp(self.ts_us, unit="us", tz="UTC")

    @property
    def lag_s(self) -> float:
        """Seconds between the fix and the newest fix its decision saw."""
        return (self.decided_us - self.ts_us) / 1e6


class _Step:
    """One trellis layer: an HMM step (a fix kept, not thinned) and its candidates."""

    __slots__ = (
        "n",
        "t",
        "x",
        "y",
        "edge",
        "offset",
        "dist",
        "px",
        "py",
        "delta",
        "back",
        "lin",
        "alpha",
        "seg",
        "pending",
        "rd",
        "um",
        "stop",
    )

    def __init__(self, n, t, x, y, layer) -> None:
        self.n = n  # step number in the stream
        self.t, self.x, self.y = t, x, y
        self.edge = layer.edge[0]
        self.offset = layer.offset[0]
        self.dist = layer.dist[0]
        self.px = layer.cands.px
        self.py = layer.cands.py
        self.delta = None  # Viterbi log score (max-normalised)
        self.back = None  # best previous state per state; None: the HMM starts here
        self.lin = None  # linear transition x next emission, for the backward pass
        self.alpha = None  # forward filter
        self.seg = 0
        self.pending = 0  # fixes not yet emitted that this step decides
        self.rd = None  # route distance from the previous step's candidates (m)
        self.um = None  # whether that move is a mid-edge U-turn
        self.stop = False  # a stop: observed at its fixes' mean position


class _Layer1:
    """A step's candidates in the shape of a one-row layer (for :meth:`_Fix.thin`)."""

    def __init__(self, st) -> None:
        self.edge, self.offset, self.dist = st.edge[None], st.offset[None], st.dist[None]


class _Fix:
    """A fix waiting for its lag."""

    __slots__ = ("seq", "ts", "x", "y", "step", "seg", "thinned", "t", "cand")

    def __init__(self, seq, ts, x, y, step, layer, seg, thinned=False, t=0.0) -> None:
        self.seq, self.ts, self.x, self.y, self.t = seq, ts, x, y, t
        self.step = step  # the step deciding it (its own, or the one it was thinned to)
        self.seg = seg
        self.thinned = False
        self.cand = None
        if thinned:
            self.thin(layer)

    def thin(self, layer) -> None:
        """Make it a thinned fix, placed with its own candidates: edge -> (offset, d)."""
        self.thinned = True
        self.cand = {
            int(e): (float(o), float(d))
            for e, o, d in zip(layer.edge[0], layer.offset[0], layer.dist[0], strict=True)
            if e >= 0
        }


class OnlineMatcher:
    """A fixed-lag HMM map matcher for one stream of fixes.

    Parameters
    ----------
    graph
        A ``mapfeat.graph.RoadGraph``.
    config
        Matcher parameters (default ``MatchConfig()``): the same as the offline
        matcher's.
    lag_s
        Seconds of fixes after a fix that its decision waits for (>= 0; 0: causal, each
        fix decided by its own push).
    sigma_window
        With ``sigma_z`` unset: σ_z is 1.4826 × the median distance of the last
        ``sigma_window`` fixes to their nearest road, clipped as offline; until that
        many fixes have been seen, the missing ones count as fixes at the distance a σ_z
        of ``sigma_prior_m`` gives.
    sigma_prior_m
        That prior σ_z (m): a typical consumer GPS.
    matcher
        A :class:`~mapfeat.match.Matcher` of the same graph and config to reuse (its
        turn graph and spatial index), e.g. one per graph for many streams.

    Raises
    ------
    InputError
        If ``lag_s`` is negative or not finite.
    EmptyGraphError
        If the graph has no edge.

    Examples
    --------
    >>> om = OnlineMatcher(graph, lag_s=2.0)            # doctest: +SKIP
    >>> for fix in stream:                               # doctest: +SKIP
    ...     for rec in om.push(fix.ts, fix.lat, fix.lon):
    ...         use(rec.edge_id, rec.offset_m, rec.prob)
    >>> tail = om.flush()                                # doctest: +SKIP
    """

    def __init__(
        self,
        graph,
        config: MatchConfig | None = None,
        lag_s: float = 0.0,
        sigma_window: int = 300,
        sigma_prior_m: float = 4.0,
        matcher: Matcher | None = None,
    ) -> None:
        lag = float(lag_s)
        if not math.isfinite(lag) or lag < 0:
            raise InputError(f"lag_s must be a finite number >= 0, got {lag_s!r}")
        if int(sigma_window) < 1:
            raise InputError(f"sigma_window must be >= 1, got {sigma_window!r}")
        if not (math.isfinite(float(sigma_prior_m)) and float(sigma_prior_m) > 0):
            raise InputError(f"sigma_prior_m must be a number > 0, got {sigma_prior_m!r}")
        self._m = matcher if matcher is not None else Matcher(graph, config)
        self.graph = graph
        self.config = self._m.config
        self.lag_s = lag
        self._lag_us = int(round(lag * 1e6))
        self._lat = self._m.lattice
        self._edge_ids = self._m.edge_ids
        self._edge_len = self._m.edge_len
        self._stop_node = self._m.stop_node
        self._last_pos = None  # (step, edge, offset) of the last fix emitted on a step
        # the σ_z estimate: the window starts full of a prior's distances, which the
        # fixes' own push out (the first fixes share one GPS bias: alone they say little)
        d0 = float(sigma_prior_m) / _MAD
        self._dists: deque = deque([d0] * int(sigma_window), maxlen=int(sigma_window))
        self._recent: deque = deque()  # (t, x, y) of the last 2 stop windows
        self._sig = self._estimate_sigma()
        self._raw: deque = deque()  # (t, x, y) of the fixes near the waiting ones
        self._near: deque = deque()  # thinned fixes near the waiting ones (smoothing)
        self._cand_fixes: deque = deque(maxlen=3)  # (t, x, y) of the last fixes on a road
        self._spike = None  # the newest step's fix, and how to take it out again
        self._devs: deque = deque(maxlen=int(sigma_window))  # β estimate (beta=None)
        self._steps: deque[_Step] = deque()  # trellis layers still needed
        self._fixes: deque[_Fix] = deque()  # fixes not yet emitted, in time order
        self._reasons: dict[int, str | None] = {0: None}  # break_reason per segment
        self._seq = 0
        self._nstep = 0
        self._t0_us: int | None = None
        self._last_us: int | None = None  # newest valid fix time
        self._clock_us: int | None = None  # newest readable time
        self._gap = False  # a time gap before the next step
        self._nocand = False  # fixes without candidates since the last step
        self._seg = 0

    # ------------------------------------------------------------------ public
    @property
    def buffered(self) -> dict[str, int]:
        """Sizes of the internal buffers (for monitoring memory): ``steps`` (trellis
        layers), ``fixes`` (fixes waiting for their lag), ``sigma`` (distances of the
        σ_z estimate), ``recent`` (positions of the stop test), ``raw`` (positions of
        the speed estimate), ``near`` (thinned fixes of the smoothing), ``segments``
        (break reasons kept)."""
        return {
            "steps": len(self._steps),
            "fixes": len(self._fixes),
            "sigma": len(self._dists),
            "recent": len(self._recent),
            "raw": len(self._raw),
            "near": len(self._near),
            "segments": len(self._reasons),
        }

    def push(self, ts, lat, lon, speed=None, heading=None, accuracy_m=None) -> list[Emitted]:
        """Add one fix; return the fixes decided now (in time order, maybe none).

        Parameters
        ----------
        ts
            The fix's time: a ``datetime``/``pandas.Timestamp`` (naive is UTC), a
            ``numpy.datetime64``, or epoch seconds.
        lat, lon
            WGS84 degrees. NaN or out of range: the fix is emitted unmatched.
        speed, heading
            The GPS's speed (km/h) and heading (degrees); accepted for the interface,
            not used by the HMM (the offline matcher's route does not use them either).
        accuracy_m
            The fix's horizontal accuracy (m): its search radius, as offline.

        Returns
        -------
        list of Emitted
            The fixes decided by this push.

        Raises
        ------
        InputError
            If ``ts`` is earlier than the previous fix's time (a stream is in time
            order; :func:`match_stream` sorts a trace first).
        """
        del speed, heading  # see the docstring
        return self._push_us(_epoch_us(ts), lat, lon, accuracy_m)

    def _push_us(self, ts_us: int, lat, lon, accuracy_m=None) -> list[Emitted]:
        seq = self._seq
        if ts_us != _NAT and self._clock_us is not None and ts_us < self._clock_us:
            raise InputError(
                f"fix {seq}: time {pd.Timestamp(ts_us, unit='us', tz='UTC')} is before the "
                f"previous fix's {pd.Timestamp(self._clock_us, unit='us', tz='UTC')} (a stream "
                "must be in time order)"
            )
        self._seq += 1
        lat, lon = float(lat), float(lon)
        ok = ts_us != _NAT and math.isfinite(lat) and math.isfinite(lon)
        ok = ok and abs(lat) <= 90 and abs(lon) <= 180
        out: list[Emitted] = []
        if ts_us != _NAT:
            self._clock_us = ts_us
            # the fixes whose lag ends before this one are decided without it
            out.extend(self._emit_due(ts_us - 1))
        if not ok:
            # unusable: nothing to decide, but emitted in time order, behind the fixes
            # still waiting
            if self._fixes:
                self._fixes.append(_Fix(seq, ts_us, 0.0, 0.0, None, None, self._seg))
            else:
                out.append(self._unmatched(seq, ts_us, self._seg, self._last_us or ts_us))
            return out
        self._add(seq, ts_us, lat, lon, accuracy_m)
        out.extend(self._emit_due(ts_us))
        return out

    def flush(self) -> list[Emitted]:
        """Decide every fix still waiting (end of the stream), with what has been seen.

        Returns
        -------
        list of Emitted
            The remaining fixes, in time order, ``flushed=True``.
        """
        return self._emit(len(self._fixes), self._last_us or 0, flushed=True)

    # ------------------------------------------------------------------ adding a fix
    def _sigma(self) -> float:
        """σ_z now (m): as estimated at the last fix on a road."""
        return self._sig

    def _estimate_sigma(self) -> float:
        cfg = self.config.emission
        if cfg.sigma_z is not None:
            return float(cfg.sigma_z)
        if not self._dists:
            return float(cfg.sigma_min)
        return float(np.clip(_MAD * float(np.median(self._dists)), cfg.sigma_min, cfg.sigma_max))

    def _beta(self) -> float:
        cfg = self.config.transition
        if cfg.beta is not None:
            return float(cfg.beta)
        if not self._devs:
            return float(cfg.beta_min)
        return float(np.clip(float(np.median(self._devs)) / _LN2, cfg.beta_min, cfg.beta_max))

    def _add(self, seq: int, ts_us: int, lat: float, lon: float, accuracy_m) -> None:
        cfg = self.config
        if self._t0_us is None:
            self._t0_us = ts_us
        if self._last_us is not None and (ts_us - self._last_us) / 1e6 > cfg.segments.max_gap_s:
            self._gap = True
        self._last_us = ts_us
        t = (ts_us - self._t0_us) / 1e6  # s since the first fix, as offline
        x, y = self.graph.to_xy(np.array([lon]), np.array([lat]))
        x, y = float(x[0]), float(y[0])
        radius = cfg.candidates.search_radius_m
        if accuracy_m is not None and math.isfinite(float(accuracy_m)) and accuracy_m > 0:
            c = cfg.candidates
            radius = min(max(c.accuracy_factor * float(accuracy_m), c.min_radius_m), c.max_radius_m)
        if not (math.isfinite(x) and math.isfinite(y)):
            self._fixes.append(_Fix(seq, ts_us, 0.0, 0.0, None, None, self._seg))
            return
        layer = self._lat.layer(x, y, radius)
        if layer.edge[0, 0] < 0:  # no road within the radius
            self._nocand = True
            self._fixes.append(_Fix(seq, ts_us, x, y, None, None, self._seg))
            return
        self._dists.append(float(layer.dist[0, 0]))
        sigma = self._sig = self._estimate_sigma()
        self._drop_spike(t, x, y, sigma)
        cur = self._steps[-1] if self._steps else None
        thin = cfg.stops.thin_factor * sigma
        standing = self._standing(t, x, y, sigma)
        if (
            cur is not None
            and not self._gap
            and ((standing and cur.stop) or (thin > 0 and math.hypot(x - cur.x, y - cur.y) <= thin))
        ):
            # within 2σ_z of the last step: no new evidence of the route (Newson &
            # Krumm's pre-filter, as offline), or the car stands at a stop already
            # observed; decided with that step
            cur.pending += 1
            fix = _Fix(seq, ts_us, x, y, cur, layer, cur.seg, thinned=True, t=t)
            self._fixes.append(fix)
            self._near.append(fix)
            return
        sx, sy, slayer = x, y, layer
        if standing and not self._gap:
            # the car came to a stop: one step, observed at the mean of the last stop
            # window's fixes (offline: the stop's median), robust to a GPS jump; its
            # jitter afterwards is no route
            sx, sy = self._stop_xy
            slayer = self._lat.layer(sx, sy, radius)
            if slayer.edge[0, 0] < 0:
                sx, sy, slayer = x, y, layer
        step = _Step(self._nstep, t, sx, sy, slayer)
        step.stop = standing and not self._gap
        self._nstep += 1
        undo = (cur.lin if cur is not None else None, self._seg, self._gap, self._nocand)
        self._link(cur, step, sigma)
        step.pending = 1
        self._steps.append(step)
        fix = _Fix(seq, ts_us, x, y, step, layer, step.seg, t=t)
        self._fixes.append(fix)
        self._spike = (fix, undo)
        self._gap = False
        self._nocand = False
        self._trim()

    def _drop_spike(self, t: float, x: float, y: float, sigma: float) -> None:
        """Take the newest step out of the trellis if the fix just pushed shows it a lone
        GPS jump (offline's test, :func:`~mapfeat.match.observe.fix_spikes`: far from
        where its neighbours put the car, which lie close together), while its fix still
        waits: it is then decided as a thinned fix of the step before."""
        prev = self._cand_fixes
        spike, self._spike = self._spike, None
        prev.append((t, x, y))
        oc = self.config.outliers
        if not (oc.outlier_skip and oc.outlier_fix_max_dt_s > 0) or len(prev) < 3:
            return
        if spike is None or len(self._steps) < 2:
            return
        fix, (lin, seg, gap, nocand) = spike
        st = self._steps[-1]
        if fix.step is not st or fix not in self._fixes or (fix.x, fix.y) != prev[-2][1:]:
            return
        (t0, x0, y0), (t1, x1, y1), (t2, x2, y2) = prev[-3], prev[-2], prev[-1]
        if not len(
            fix_spikes(
                np.array([t0, t1, t2]),
                np.array([x0, x1, x2]),
                np.array([y0, y1, y2]),
                6.0 * sigma,
                oc.outlier_fix_max_dt_s,
            )
        ):
            return
        st_layer = _Layer1(st)
        self._steps.pop()
        self._nstep -= 1
        cur = self._steps[-1]
        cur.lin = lin
        for k in range(seg + 1, self._seg + 1):
            self._reasons.pop(k, None)
        self._seg, self._gap, self._nocand = seg, gap, nocand
        fix.step, fix.seg = cur, cur.seg
        fix.thin(st_layer)
        self._near.append(fix)
        cur.pending += 1
        prev.remove(prev[-2])  # no longer a neighbour: as offline, out of the HMM's reach

    def _standing(self, t: float, x: float, y: float, sigma: float) -> bool:
        """Whether the car stands: the mean positions of the fixes in the last
        ``stop_window_s`` and in the ``stop_window_s`` before, each of at least
        ``stop_min_fixes`` fixes (dense traces only), lie within
        ``stop_radius_factor`` × σ_z of each other (offline's test, on past fixes)."""
        st = self.config.stops
        w = st.stop_window_s
        recent = self._recent
        recent.append((t, x, y))
        self._raw.append((t, x, y))
        while recent and recent[0][0] < t - 2 * w:
            recent.popleft()
        if st.stop_radius_factor <= 0 or w <= 0:
            return False
        a = [(px, py) for pt, px, py in recent if pt > t - w]
        b = [(px, py) for pt, px, py in recent if pt <= t - w]
        need = max(int(st.stop_min_fixes), 2)
        if len(a) < need or len(b) < need:
            return False
        ax, ay = np.mean(a, axis=0)
        bx, by = np.mean(b, axis=0)
        self._stop_xy = (float(ax), float(ay))
        return math.hypot(ax - bx, ay - by) <= st.stop_radius_factor * sigma

    def _link(self, cur: _Step | None, step: _Step, sigma: float) -> None:
        """Extend the trellis by ``step``: Viterbi, forward filter, break or not."""
        lat, cfg = self._lat, self.config
        near = cur is not None and (step.t - cur.t) <= cfg.emission.floor_max_dt_s
        emit = lat.emission(step.dist[None, :], sigma, np.array([near]))[0]
        emit[step.edge < 0] = -np.inf
        reason = None
        trans = None
        still = False
        if cur is not None:
            gc, bound = lat.bounds(step.x - cur.x, step.y - cur.y, step.t - cur.t)
            gc, bound = float(gc), float(bound)
            still = self._gap and gc <= cfg.segments.gap_still_factor * sigma
            forced = (self._gap and not still) or gc > cfg.segments.breakage_distance_m
            if forced:
                reason = "gap"
            else:
                rd, um = lat.route_distances(
                    cur.edge[None],
                    cur.offset[None],
                    step.edge[None],
                    step.offset[None],
                    np.array([bound]),
                    np.zeros(1, dtype=bool),
                )
                step.rd, step.um = rd[0], um[0]
                dev = np.abs(rd[0] - gc)
                best_dev = float(dev.min())
                if math.isfinite(best_dev):
                    self._devs.append(best_dev)
                trans = dev * (-1.0 / self._beta())
                s = cur.delta[:, None] + trans
                back = s.argmax(axis=0)
                best = s[back, np.arange(len(back))] + emit
                if best.max() == -np.inf:
                    trans = None
                    reason = self._reason(cur, step, gc)
                else:
                    step.back = back
                    step.delta = best - best.max()
                    # forward filter and the linear messages for the backward pass
                    tmax = float(trans.max())
                    em = np.exp(emit - emit.max())
                    lin = np.exp(trans - tmax) * em[None, :]
                    a = cur.alpha @ lin
                    z = a.sum()
                    if z > 0 and math.isfinite(z):
                        step.alpha = a / z
                    else:  # underflow: log space
                        la = _lse0(np.log(np.maximum(cur.alpha, 1e-300))[:, None] + trans) + emit
                        step.alpha = _normalise_log(la)
                    cur.lin = lin
        if step.delta is None:  # the HMM (re)starts here
            step.delta = emit - emit.max()
            em = np.exp(step.delta)
            step.alpha = em / em.sum()
            if cur is not None:
                cur.lin = None  # no message across a break
        if cur is None:
            step.seg = self._seg
        elif reason is not None or still:
            self._seg += 1
            self._reasons[self._seg] = reason if reason is not None else "gap"
            step.seg = self._seg
        else:
            step.seg = self._seg

    def _reason(self, cur: _Step, step: _Step, gc: float) -> str:
        """Why no route joins ``cur`` to ``step`` (as the offline break reasons)."""
        if self._nocand:
            return "no_candidate"
        tc = self.config.transition
        wide = np.array([tc.route_factor * gc + tc.route_slack_m])
        rd, _ = self._lat.route_distances(
            cur.edge[None],
            cur.offset[None],
            step.edge[None],
            step.offset[None],
            wide,
            np.zeros(1, dtype=bool),
        )
        return "speed" if np.isfinite(rd).any() else "unroutable"

    def _trim(self) -> None:
        """Drop the layers no waiting fix needs: those decided, older than the
        smoothing window before the oldest waiting fix, but for two (the current one
        stays)."""
        steps = self._steps
        if self._fixes:
            need = (self._fixes[0].ts - self._t0_us) / 1e6 - _SMOOTH_REACH * _SMOOTH_TAU_S
        else:
            need = steps[-1].t - _SMOOTH_REACH * _SMOOTH_TAU_S if steps else 0.0
        # (and two more before: the path's edges into the waiting fixes' edges)
        while len(steps) > 3 and steps[2].pending == 0 and steps[2].t < need:
            steps.popleft()
        raw = self._raw
        while raw and raw[0][0] < need:
            raw.popleft()
        near = self._near
        while near and near[0].t < need:
            near.popleft()
        # the break reasons: only those of the current segment and of waiting fixes are
        # still read
        lo = self._fixes[0].seg if self._fixes else self._seg
        for k in [k for k in self._reasons if k < lo]:
            del self._reasons[k]

    # ------------------------------------------------------------------ deciding
    def _emit_due(self, now_us: int) -> list[Emitted]:
        """Emit the waiting fixes whose lag has passed at ``now_us``."""
        lim = now_us - self._lag_us
        n = 0
        for f in self._fixes:
            if f.ts > lim:
                break
            n += 1
        if not n:
            return []
        return self._emit(n, self._last_us if self._last_us is not None else now_us)

    def _emit(self, n: int, decided_us: int, flushed: bool = False) -> list[Emitted]:
        if n == 0:
            return []
        fixes = [self._fixes.popleft() for _ in range(n)]
        path = _Path.of(self._steps) if any(f.step is not None for f in fixes) else None
        out = []
        for f in fixes:
            if f.step is None:
                out.append(self._unmatched(f.seq, f.ts, f.seg, decided_us, flushed))
                continue
            out.append(self._place(f, path, decided_us, flushed))
            f.step.pending -= 1
        self._trim()
        return out

    def _place(self, f: _Fix, path: _Path, decided_us: int, flushed: bool) -> Emitted:
        """Place a fix on the best path: its along-route position smoothed over the
        steps around it (as offline: the HMM's own positions are noisy along the road,
        which near a node puts the fix on the wrong side of it), then ``prob``."""
        j = f.step.n - path.n0
        t = (f.ts - self._t0_us) / 1e6
        if f.thinned:
            # its own nearest projection onto the path near its step, as an observation
            s_own, e_own, o_own = path.project(j, f.cand)
        else:
            s_own, e_own, o_own = path.s[j], int(path.e[j]), float(path.o[j])
        # the other thinned fixes within reach observe the road too (as offline: a
        # stop's fixes pool into their mean)
        reach = _SMOOTH_REACH * _SMOOTH_TAU_S
        extra_t, extra_s = [], []
        pj = path.piece[j]
        for g in self._near:
            if g is f or abs(g.t - t) > reach:
                continue
            jg = g.step.n - path.n0
            if 0 <= jg < len(path.e) and path.piece[jg] == pj:
                extra_t.append(g.t)
                extra_s.append(path.project(jg, g.cand)[0])
        s_hat, _ = path.smooth(j, t, s_own, not f.thinned, extra_t, extra_s)
        last = self._last_pos
        if last is not None:
            # never behind the fix emitted before it on the same path (as offline's
            # monotone fit)
            i = last[0] - path.n0
            if 0 <= i <= j and path.piece[i] == path.piece[j] and path.e[i] == last[1]:
                s_hat = max(s_hat, path.s[i] + (last[2] - path.o[i]))
        e, off = path.locate(j, s_hat, e_own, o_own, s_own, self._edge_len)
        # standing: from the fixes themselves (the path's steps jitter at a stop)
        e, off = self._before_stop(path, j, e, off, self._raw_speed(t))
        self._last_pos = (f.step.n, e, off) if e == int(path.e[j]) else None
        px, py, _ = self.graph.interpolate(np.array([e]), np.array([off]))
        px, py = float(px[0]), float(py[0])
        dist = math.hypot(f.x - px, f.y - py)
        # prob: the posterior mass on this edge and on the path's edges just before and
        # after the step (as offline: near a node the mass splits between the two edges
        # of one road), times the chance that the position along the road is on this
        # side of the edge's ends
        st = f.step
        near = {e, int(path.e[j])}
        if j > 0 and path.piece[j - 1] == path.piece[j]:
            near.add(int(path.e[j - 1]))
        if j + 1 < len(path.e) and path.piece[j + 1] == path.piece[j]:
            near.add(int(path.e[j + 1]))
        p = path.posterior(j)
        mass = float(sum(float(p[k]) for k in range(len(st.edge)) if int(st.edge[k]) in near))
        side = _side_probability(
            np.array([off]),
            np.array([self._edge_len[e]]),
            np.array([self._sigma() * self.config.placement.along_sigma_gps]),
        )[0]
        lon, lat = self.graph.to_lonlat(np.array([px]), np.array([py]))
        return Emitted(
            f.seq,
            f.ts,
            int(self._edge_ids[e]),
            float(off),
            float(lat[0]),
            float(lon[0]),
            float(dist),
            float(min(max(mass * side, 0.0), 1.0)),
            int(f.seg),
            self._reason_of(f.seg),
            int(decided_us),
            flushed,
        )

    def _raw_speed(self, t: float) -> float:
        """The car's speed at ``t`` from the fixes themselves (m/s): a straight-line fit
        in time of their positions within the smoothing reach (``inf``: too few)."""
        reach = _SMOOTH_REACH * _SMOOTH_TAU_S
        pts = np.array([p for p in self._raw if abs(p[0] - t) <= reach])
        if len(pts) < 4:
            return math.inf
        tt = pts[:, 0] - pts[:, 0].mean()
        var = float((tt * tt).sum())
        if var <= 1e-9:
            return math.inf
        vx = float((tt * (pts[:, 1] - pts[:, 1].mean())).sum()) / var
        vy = float((tt * (pts[:, 2] - pts[:, 2].mean())).sum()) / var
        return math.hypot(vx, vy)

    def _before_stop(self, path: _Path, j: int, e: int, off: float, v: float):
        """A car standing less than ``stop_snap_m`` past a stop node (signal, sign,
        crossing) waits before it: placed ``stop_gap_m`` before it on the path's edge
        into it, as offline."""
        st = self.config.stops
        if st.stop_snap_m <= 0 or abs(v) >= _V_STOP or off >= st.stop_snap_m:
            return e, off
        u = int(self.graph.edge_u[e])
        if not self._stop_node[u]:
            return e, off
        for i in range(j, -1, -1):  # the path's edge before this one
            if path.piece[i] != path.piece[j]:
                break
            ep = int(path.e[i])
            if ep != e:
                if int(self.graph.edge_v[ep]) == u:
                    return ep, max(float(self._edge_len[ep]) - st.stop_gap_m, 0.0)
                break
        return e, off

    def _reason_of(self, seg: int) -> str | None:
        return self._reasons.get(seg)

    def _unmatched(self, seq, ts_us, seg, decided_us, flushed=False) -> Emitted:
        nan = math.nan
        reason = self._reason_of(seg)
        return Emitted(seq, ts_us, None, nan, nan, nan, nan, nan, seg, reason, decided_us, flushed)


class _Path:
    """The best path through the trellis window: per step its state, edge, offset,
    along-route distance ``s`` (m, from the start of its piece) and piece (a new one at
    every HMM restart and mid-edge U-turn, across which ``s`` is not comparable)."""

    def __init__(self, steps, state, n0) -> None:
        self.steps = steps
        self.state = state
        self.n0 = n0
        n = len(steps)
        self.e = np.array([int(st.edge[k]) for st, k in zip(steps, state, strict=True)])
        self.o = np.array([float(st.offset[k]) for st, k in zip(steps, state, strict=True)])
        self.t = np.array([st.t for st in steps])
        self.s = np.zeros(n)
        self.piece = np.zeros(n, dtype=np.int64)
        for j in range(1, n):
            st = steps[j]
            a, b = state[j - 1], state[j]
            r = float(st.rd[a, b]) if st.back is not None else math.inf
            if math.isfinite(r) and not st.um[a, b]:
                self.piece[j] = self.piece[j - 1]
                self.s[j] = self.s[j - 1] + r
            else:
                self.piece[j] = self.piece[j - 1] + 1
        self._post: dict[int, np.ndarray] = {}

    @classmethod
    def of(cls, steps) -> _Path:
        """Backtrack the best path from the newest layer's best state."""
        win = list(steps)
        state = [0] * len(win)
        k = int(win[-1].delta.argmax())
        for j in range(len(win) - 1, -1, -1):
            state[j] = k
            if j:
                st = win[j]
                k = int(st.back[k]) if st.back is not None else int(win[j - 1].delta.argmax())
        return cls(win, state, win[0].n)

    def posterior(self, j: int) -> np.ndarray:
        """Fixed-lag smoothed posterior of step ``j``'s candidates (forward filter x
        the backward message from the newest layer, reset at HMM restarts)."""
        if j in self._post:
            return self._post[j]
        win = self.steps
        b = np.ones(len(win[-1].edge))
        for i in range(len(win) - 2, j - 1, -1):
            st = win[i]
            if st.lin is None:
                b = np.ones(len(st.edge))
            else:
                nb = st.lin @ b
                z = nb.sum()
                b = nb / z if z > 0 else np.ones(len(st.edge))
        p = win[j].alpha * b
        z = p.sum()
        self._post[j] = p / z if z > 0 else win[j].alpha
        return self._post[j]

    def project(self, j: int, cand: dict):
        """A thinned fix's own nearest candidate on the edges of the path's steps
        ``j - 2 .. j + 2`` (same piece): its along-route distance, edge, offset; the
        step's own position where none is."""
        best = None
        for i in (j, j + 1, j - 1, j + 2, j - 2):
            if not 0 <= i < len(self.e) or self.piece[i] != self.piece[j]:
                continue
            od = cand.get(int(self.e[i]))
            if od is not None and (best is None or od[1] < best[0]):
                o = od[0]
                best = (od[1], self.s[i] + (o - self.o[i]), int(self.e[i]), o)
        if best is None:
            return self.s[j], int(self.e[j]), float(self.o[j])
        return best[1], best[2], best[3]

    def smooth(self, j, t, s_own, is_step, extra_t=(), extra_s=()) -> tuple[float, float]:
        """Along-route distance at time ``t`` near step ``j``: a local linear fit, in
        time, of the path's steps of ``j``'s piece within reach and of the fix's own
        observation ``s_own`` (a thinned fix's) and of ``extra_t``/``extra_s`` (other
        thinned fixes' own), Gaussian weights of width
        ``_SMOOTH_TAU_S``; and the fit's speed (m/s; ``inf`` where unknown)."""
        reach = _SMOOTH_REACH * _SMOOTH_TAU_S
        m = (self.piece == self.piece[j]) & (np.abs(self.t - t) <= reach)
        tt, ss = self.t[m] - t, self.s[m]
        if not is_step:
            tt, ss = np.r_[tt, 0.0], np.r_[ss, s_own]
        if len(extra_t):
            tt = np.r_[tt, np.asarray(extra_t) - t]
            ss = np.r_[ss, extra_s]
        w = np.exp(-0.5 * (tt / _SMOOTH_TAU_S) ** 2)
        sw = w.sum()
        mt = (w * tt).sum() / sw
        ms = (w * ss).sum() / sw
        var = (w * (tt - mt) ** 2).sum()
        if var <= 1e-9 * sw:
            return float(ms), math.inf
        slope = (w * (tt - mt) * (ss - ms)).sum() / var
        return float(ms - slope * mt), float(slope)

    def locate(self, j, s_hat, e_own, o_own, s_own, edge_len):
        """Edge and offset of along-route distance ``s_hat`` near step ``j``: on the
        fix's own edge as long as it stays within it, else on the edge of the path's
        step before or after that holds it (the route's edges between two steps that
        are neither are not known here: the position stays at its own edge's end)."""
        o = o_own + (s_hat - s_own)
        L = float(edge_len[e_own])
        if 0.0 <= o <= L:
            return e_own, o
        step = -1 if o < 0 else 1
        i = j
        while 0 <= i + step < len(self.e) and self.piece[i + step] == self.piece[j]:
            i += step
            e = int(self.e[i])
            if e == e_own:
                continue
            oi = float(self.o[i]) + (s_hat - self.s[i])
            if 0.0 <= oi <= float(edge_len[e]):
                return e, oi
            if (step < 0 and oi < 0) or (step > 0 and oi > float(edge_len[e])):
                continue  # beyond that step's edge too
            break
        return e_own, min(max(o, 0.0), L)


# ---------------------------------------------------------------------- helpers
def _epoch_us(ts) -> int:
    """Epoch µs of a time (numbers are epoch seconds); ``int64`` minimum if unreadable."""
    if isinstance(ts, int | float | np.integer | np.floating) and not isinstance(ts, bool):
        v = float(ts)
        return int(round(v * 1e6)) if math.isfinite(v) else _NAT
    try:
        t = pd.Timestamp(ts)
    except (TypeError, ValueError):
        return _NAT
    if t is pd.NaT or pd.isna(t):
        return _NAT
    if t.tzinfo is None:
        t = t.tz_localize("UTC")
    return int(t.value // 1000)


def _lse0(x: np.ndarray) -> np.ndarray:
    m = x.max(axis=0)
    ms = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        return np.log(np.exp(x - ms).sum(axis=0)) + ms


def _normalise_log(la: np.ndarray) -> np.ndarray:
    m = la.max()
    if not np.isfinite(m):
        return np.full(la.shape, 1.0 / la.size)
    p = np.exp(la - m)
    return p / p.sum()


def match_stream(
    graph, trace: pd.DataFrame, config: MatchConfig | None = None, lag_s: float = 0.0
) -> pd.DataFrame:
    """Match a whole trace with the online matcher, as if its fixes came one by one.

    Parameters
    ----------
    graph
        A ``mapfeat.graph.RoadGraph``.
    trace
        Fixes with ``ts``, ``lat``, ``lon`` and optionally ``accuracy_m`` and
        ``speed_kmh``, in any order: they are pushed in time order (stable), and
        reported in input order.
    config
        Matcher parameters (default ``MatchConfig()``).
    lag_s
        The lag (s).

    Returns
    -------
    pandas.DataFrame
        One row per input fix, the offline ``matched`` columns (``ts``, ``edge_id``,
        ``offset_m``, ``snap_lat``, ``snap_lon``, ``dist_m``, ``segment``, ``prob``,
        ``break_reason``).

    Raises
    ------
    InputError
        If ``trace`` is not a DataFrame or lacks ``ts``, ``lat`` or ``lon``.
    """
    ts, ts_us = trace_times(trace)
    n = len(trace)
    lat = pd.to_numeric(trace["lat"], errors="coerce").to_numpy(np.float64, na_value=np.nan)
    lon = pd.to_numeric(trace["lon"], errors="coerce").to_numpy(np.float64, na_value=np.nan)
    acc = None
    if "accuracy_m" in trace.columns:
        acc = pd.to_numeric(trace["accuracy_m"], errors="coerce").to_numpy(np.float64)
    valid = np.flatnonzero(ts_us != _NAT)
    order = valid[np.argsort(ts_us[valid], kind="stable")]
    om = OnlineMatcher(graph, config, lag_s=lag_s)
    recs: list[Emitted] = []
    for i in order.tolist():
        a = None if acc is None else float(acc[i])
        recs.extend(om._push_us(int(ts_us[i]), float(lat[i]), float(lon[i]), a))
    recs.extend(om.flush())
    return emitted_frame(graph, recs, order, ts, n)


def emitted_frame(graph, recs: list[Emitted], order, ts: pd.Series, n: int) -> pd.DataFrame:
    """The offline ``matched`` frame of emitted records (``recs[k]`` is pushed row
    ``order[k]``); rows never pushed (no readable time) are unmatched, segment 0."""
    del graph
    edge = np.full(n, -1, dtype=np.int64)
    off, slat, slon, dist, prob = (np.full(n, np.nan) for _ in range(5))
    seg = np.zeros(n, dtype=np.int32)
    reason = np.full(n, None, dtype=object)
    rows = np.asarray(order, dtype=np.int64)
    for r in recs:
        i = rows[r.seq]
        if r.edge_id is not None:
            edge[i] = r.edge_id
        off[i], slat[i], slon[i], dist[i], prob[i] = (
            r.offset_m,
            r.snap_lat,
            r.snap_lon,
            r.dist_m,
            r.prob,
        )
        seg[i] = r.segment
        reason[i] = r.break_reason
    eid = pd.array(np.where(edge >= 0, edge, 0), dtype="Int64")
    eid[edge < 0] = pd.NA
    return pd.DataFrame(
        {
            "ts": ts.rename(None),
            "edge_id": eid,
            "offset_m": off,
            "snap_lat": slat,
            "snap_lon": slon,
            "dist_m": dist,
            "segment": seg,
            "prob": prob,
            "break_reason": pd.Series(reason, dtype="string"),
        },
        columns=list(MATCHED_COLUMNS),
    )
