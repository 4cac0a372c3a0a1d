"""The matcher's second phase: the HMM lattice and its decoding.

A *layer* is the candidate set of one step (padded to ``K`` columns); the lattice is
the layers of every step, the emission score of each candidate and the transition
score between the candidates of consecutive layers. :meth:`Lattice.decode` runs the
whole offline matcher's part (candidates of every step, emission, transitions, the
retry without outlier steps, Viterbi, forward–backward, the route and the reason of
every segment break).

The same pieces serve a matcher that runs step by step (fixed lag)::

    lat = Lattice(graph, config)
    layer = lat.layer(x, y, radius)                  # candidates of one fix
    e = lat.emission(layer.dist, sigma, near=True)   # its emission scores (K,)
    gc, bound = lat.bounds(x1 - x0, y1 - y0, t1 - t0)
    score, _ = lat.transition(prev, layer, gc, bound, beta)   # (K_prev, K)

``score`` is ``-|route − gc| / β`` (``-inf`` where no route is within ``bound``),
so a Viterbi step is ``delta = max(prev_delta[:, None] + score) + e``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mapfeat.match import _kernels
from mapfeat.match.hmm import posterior_matrix, viterbi
from mapfeat.match.observe import Candidates, Observation, Steps, find_candidates

__all__ = ["Layers", "Decoded", "Lattice"]

_BLOCK = 2048  # HMM steps per block of transition computation (bounds memory)
_LN2 = math.log(2.0)


@dataclass(frozen=True)
class Layers:
    """Candidates of a run of steps, padded to ``(steps, K)``.

    Attributes
    ----------
    edge
        Edge index (-1: padding), int64[s, K].
    offset, dist
        Offset along the edge (m) and distance from the step's observed position (m,
        ``inf`` on padding), float64[s, K].
    index
        Row of the candidate in ``cands`` (-1: padding), int64[s, K].
    cands
        The candidates themselves (their snapped points), one CSR row per step.
    """

    edge: np.ndarray
    offset: np.ndarray
    dist: np.ndarray
    index: np.ndarray
    cands: Candidates

    @classmethod
    def from_candidates(cls, c: Candidates, steps: int) -> Layers:
        """Pad CSR candidates (one row per step) into layers."""
        cnt = np.diff(c.first)
        kmax = max(int(cnt.max()) if len(cnt) else 0, 1)
        rank = np.arange(len(c.point)) - c.first[c.point]
        edge = np.full((steps, kmax), -1, dtype=np.int64)
        off = np.zeros((steps, kmax))
        dist = np.full((steps, kmax), np.inf)
        idx = np.full((steps, kmax), -1, dtype=np.int64)
        edge[c.point, rank] = c.edge
        off[c.point, rank] = c.offset
        dist[c.point, rank] = c.dist
        idx[c.point, rank] = np.arange(len(c.point))
        return cls(edge, off, dist, idx, c)


@dataclass(frozen=True)
class Decoded:
    """The decoded lattice of one trace.

    Attributes
    ----------
    steps
        The steps decoded (outlier steps left out).
    layers
        Their candidates.
    state
        Chosen candidate (column of ``layers``) per step, int64[s].
    segment
        Segment per step (a new one at every break), int64[s].
    posterior
        Forward–backward posterior of every candidate, float64[s, K].
    uturn_mid
        Whether the move between candidates of steps ``i`` and ``i+1`` is a mid-edge
        U-turn, bool[s-1, K, K].
    bound
        The route bound of each move (m), float64[s-1].
    beta
        β used (m).
    outliers
        Steps left out as outliers (unreachable from their neighbours).
    routes
        Edge indices driven per segment, in order.
    route_pos
        Each step's position in its segment's route, int64[s].
    break_reason
        Why each segment starts where it does (``None`` for the first).
    """

    steps: Steps
    layers: Layers
    state: np.ndarray
    segment: np.ndarray
    posterior: np.ndarray
    uturn_mid: np.ndarray
    bound: np.ndarray
    beta: float
    outliers: int
    routes: list
    route_pos: np.ndarray
    break_reason: tuple


class Lattice:
    """The HMM lattice of one graph: candidates, emission, transitions, decoding.

    Parameters
    ----------
    graph
        The ``RoadGraph``.
    lines
        Its :class:`~mapfeat.match.routing.LineGraph` (turn graph).
    config
        The :class:`~mapfeat.match.config.MatchConfig`.
    """

    def __init__(self, graph, lines, config) -> None:
        self.graph = graph
        self.lines = lines
        self.config = config
        self.edge_len = np.ascontiguousarray(graph.edge_len_xy, dtype=np.float64)

    # ------------------------------------------------------------------ one step
    def layer(self, x, y, radius) -> Layers:
        """Candidates of points (one layer each), nearest first.

        Parameters
        ----------
        x, y, radius
            Positions (graph projection, m) and search radii (m); scalars or arrays.

        Returns
        -------
        Layers
            One layer per point.
        """
        x = np.atleast_1d(np.asarray(x, dtype=np.float64))
        y = np.atleast_1d(np.asarray(y, dtype=np.float64))
        r = np.broadcast_to(np.asarray(radius, dtype=np.float64), x.shape)
        c = find_candidates(self.graph, x, y, r, self.config.candidates.k)
        return Layers.from_candidates(c, len(x))

    def emission(self, dist: np.ndarray, sigma: float, near) -> np.ndarray:
        """Log emission score of candidates at ``dist`` (m) from their fix.

        Parameters
        ----------
        dist
            Distances, any shape (``inf``: padding).
        sigma
            σ_z (m).
        near
            Whether the fix has a neighbour within ``floor_max_dt_s``: only then the
            outlier floor applies (broadcast against the rows of ``dist``).

        Returns
        -------
        numpy.ndarray
            ``-d²/2σ²``, with the floor ``logaddexp(·, -k²/2)`` where ``near``;
            ``-inf`` on padding.
        """
        cfg = self.config.emission
        emit = -0.5 * (np.asarray(dist, dtype=np.float64) / sigma) ** 2
        if cfg.floor_sigma > 0:
            near = np.broadcast_to(np.asarray(near, dtype=bool), emit.shape[:1])
            emit[near] = np.logaddexp(emit[near], -0.5 * cfg.floor_sigma**2)
        emit[~np.isfinite(dist)] = -np.inf
        return emit

    def bounds(self, dx, dy, dt) -> tuple[np.ndarray, np.ndarray]:
        """Straight-line distance and route bound of moves.

        Parameters
        ----------
        dx, dy, dt
            The move between two steps' observed positions (m) and times (s).

        Returns
        -------
        tuple of numpy.ndarray
            ``gc`` (m) and the bound (m): min(max_speed × Δt, route_factor × gc) +
            slack.
        """
        cfg = self.config.transition
        gc = np.hypot(dx, dy)
        dt = np.asarray(dt, dtype=np.float64)
        bound = np.minimum(np.where(dt > 0, cfg.max_speed_mps * dt, np.inf), cfg.route_factor * gc)
        return gc, bound + cfg.route_slack_m

    def transition(self, a: Layers, b: Layers, gc, bound, beta: float):
        """Transition scores between consecutive layers ``a[i]`` and ``b[i]``.

        Parameters
        ----------
        a, b
            Layers of the steps before and after each move (same number of rows).
        gc, bound
            Straight-line distance and route bound of each move (m), from
            :meth:`bounds`.
        beta
            β (m).

        Returns
        -------
        tuple of numpy.ndarray
            ``-|route − gc| / β`` (``(s, K_a, K_b)``; ``-inf`` where no route is within
            the bound), and whether each move is a mid-edge U-turn.
        """
        gc = np.atleast_1d(np.asarray(gc, dtype=np.float64))
        bound = np.atleast_1d(np.asarray(bound, dtype=np.float64))
        rd, um = self.route_distances(
            a.edge, a.offset, b.edge, b.offset, bound, np.zeros(len(gc), dtype=bool)
        )
        return -np.abs(rd - gc[:, None, None]) / beta, um

    # ------------------------------------------------------------------ whole trace
    def decode(self, obs: Observation) -> Decoded | None:
        """Decode the lattice of a trace's steps.

        Parameters
        ----------
        obs
            The observation phase's result.

        Returns
        -------
        Decoded or None
            ``None`` when there is no step.
        """
        steps = obs.steps
        if not len(steps.kept):
            return None
        sigma = obs.sigma
        outliers = 0
        for attempt in (0, 1):
            steps, layers = self._layers(obs, steps)
            emit = self._emission(layers, steps, sigma)
            trans, um, best, bound, forced, still_gap, gc = self._transitions(layers, steps, sigma)
            beta = self._beta(best)
            trans *= np.float32(-1.0 / beta)
            if attempt == 1 or not self.config.outliers.outlier_skip:
                break
            # an isolated step that no route reaches from its neighbours, while they
            # reach each other, is an outlier: leave it out of the HMM (it is placed on
            # the route afterwards, like a thinned fix) instead of breaking twice
            stuck = np.flatnonzero(~forced & ~np.isfinite(best))
            out = self._outliers(stuck, steps, layers, forced)
            if not len(out):
                break
            outliers += len(out)
            steps = steps.without(out)
        state, seg = viterbi(emit, trans)
        post = posterior_matrix(emit, trans, seg)
        reasons = self._break_reasons(obs, steps, layers, seg, forced, still_gap, gc)
        if len(state) > 1 and still_gap.any():
            seg = seg + np.r_[0, np.cumsum(still_gap)]
        rows = np.arange(len(state))
        routes, pos = self._reconstruct(
            layers.edge[rows, state], layers.offset[rows, state], seg, um, state, bound
        )
        return Decoded(
            steps, layers, state, seg, post, um, bound, beta, outliers, routes, pos, reasons
        )

    def _layers(self, obs: Observation, steps: Steps) -> tuple[Steps, Layers]:
        """The candidates of every step: the fix's own for a single-fix step, else
        queried at the stop's observed position; a stop without candidates is dropped."""
        c = obs.cands
        nk = len(steps.kept)
        step_of_pt = np.full(obs.fixes.m, -1, dtype=np.int64)
        step_of_pt[steps.kept[steps.single]] = np.flatnonzero(steps.single)
        sel = np.flatnonzero(step_of_pt[c.point] >= 0)
        pt = step_of_pt[c.point[sel]]
        cols = [c.edge[sel], c.offset[sel], c.dist[sel], c.px[sel], c.py[sel]]
        multi = np.flatnonzero(~steps.single)
        if len(multi):
            q = self.graph.nearest_edges(
                steps.x[multi],
                steps.y[multi],
                obs.fixes.radius[steps.kept[multi]],
                k=self.config.candidates.k,
            )
            pt = np.concatenate([pt, multi[np.asarray(q.point, dtype=np.int64)]])
            qcols = [np.asarray(q.edge, dtype=np.int64), q.offset, q.dist, q.px, q.py]
            cols = [np.concatenate([a, b]) for a, b in zip(cols, qcols, strict=True)]
            o = np.argsort(pt, kind="stable")
            pt = pt[o]
            cols = [a[o] for a in cols]
        cnt = np.bincount(pt, minlength=nk)
        if (cnt == 0).any():  # a stop without candidates: drop that step
            empty = np.flatnonzero(cnt == 0)
            keep = cnt > 0
            steps = steps.without(empty)
            pt = (np.cumsum(keep) - 1)[pt]
            cnt = cnt[keep]
            nk = len(steps.kept)
        first = np.zeros(nk + 1, dtype=np.int64)
        np.cumsum(cnt, out=first[1:])
        cands = Candidates(pt, cols[0], cols[1], cols[2], cols[3], cols[4], first)
        return steps, Layers.from_candidates(cands, nk)

    def _emission(self, layers: Layers, steps: Steps, sigma: float) -> np.ndarray:
        nk = len(steps.t)
        near = np.zeros(nk, dtype=bool)
        if nk > 1:
            # the floor only where a neighbour close in time lets the route judge the
            # fix (a sparse trace's fixes are each its only evidence)
            gap = np.diff(steps.t)
            near = np.minimum(np.r_[np.inf, gap], np.r_[gap, np.inf])
            near = near <= self.config.emission.floor_max_dt_s
        emit = self.emission(layers.dist, sigma, near)
        emit[layers.edge < 0] = -np.inf
        return emit

    def _transitions(self, layers: Layers, steps: Steps, sigma: float):
        """|route − gc| (float32, before β) of every move, by blocks of steps so that
        memory stays bounded on long traces, with each move's bound and break flags."""
        sg = self.config.segments
        nk = len(steps.kept)
        gc, bound = self.bounds(np.diff(steps.x), np.diff(steps.y), np.diff(steps.t))
        # a gap after which the car is found where it stood starts a new segment too,
        # but the HMM runs on across it, so that the car stands on the same edge, in
        # the same direction, either side of the gap
        timegap = np.isin(steps.kept[:-1], steps.gap_fix)
        still_gap = timegap & (gc <= sg.gap_still_factor * sigma)
        forced = (timegap & ~still_gap) | (gc > sg.breakage_distance_m)
        ns = max(nk - 1, 0)
        kmax = layers.edge.shape[1]
        trans = np.empty((ns, kmax, kmax), dtype=np.float32)
        uturn_mid = np.zeros((ns, kmax, kmax), dtype=bool)
        best = np.full(ns, np.inf)
        E, Off = layers.edge, layers.offset
        kern = _kernels.exact(ns)
        if kern is not None:  # compiled: no intermediate arrays, so no blocks
            self._route_kernel(
                kern, E[:-1], Off[:-1], E[1:], Off[1:], bound, forced, gc, trans, uturn_mid, best
            )
            return trans, uturn_mid, best, bound, forced, still_gap, gc
        for b0 in range(0, ns, _BLOCK):
            b1 = min(b0 + _BLOCK, ns)
            rd, um = self.route_distances(
                E[b0:b1],
                Off[b0:b1],
                E[b0 + 1 : b1 + 1],
                Off[b0 + 1 : b1 + 1],
                bound[b0:b1],
                forced[b0:b1],
            )
            dev = np.abs(rd - gc[b0:b1, None, None])
            best[b0:b1] = dev.min(axis=(1, 2))
            trans[b0:b1] = dev
            uturn_mid[b0:b1] = um
        return trans, uturn_mid, best, bound, forced, still_gap, gc

    def _beta(self, best: np.ndarray) -> float:
        cfg = self.config.transition
        if cfg.beta is not None:
            return float(cfg.beta)
        fb = best[np.isfinite(best)]
        beta = float(np.median(fb)) / _LN2 if len(fb) else cfg.beta_min
        return float(np.clip(beta, cfg.beta_min, cfg.beta_max))

    def _outliers(self, stuck, steps: Steps, layers: Layers, forced) -> np.ndarray:
        """Steps to drop as outliers, given the steps ``s`` with no move to ``s+1``."""
        nk = len(steps.kept)
        if not len(stuck):
            return np.zeros(0, dtype=np.int64)
        E, Off = layers.edge, layers.offset
        out = set()

        def reach(i, j):
            _, bound = self.bounds(
                steps.x[j] - steps.x[i], steps.y[j] - steps.y[i], steps.t[j] - steps.t[i]
            )
            rd, _ = self.route_distances(E[i], Off[i], E[j], Off[j], bound, np.zeros(len(i), bool))
            return np.isfinite(rd).any(axis=(1, 2))

        # the step after the stuck one: can s reach s+2 directly?
        s = stuck[stuck + 2 < nk]
        s = s[~forced[s + 1]]
        ok_after = np.zeros(len(s), dtype=bool)
        if len(s):
            ok_after = reach(s, s + 2)
            out.update((s[ok_after] + 1).tolist())
        # else the stuck step's own fix: can s-1 reach s+1 directly?
        s2 = np.setdiff1d(stuck, s[ok_after])
        s2 = s2[(s2 >= 1) & (s2 + 1 < nk)]
        s2 = s2[~forced[s2 - 1]]
        if len(s2):
            out.update(s2[reach(s2 - 1, s2 + 1)].tolist())
        return np.asarray(sorted(out), dtype=np.int64)

    def _break_reasons(self, obs, steps, layers, seg, forced, still_gap, gc) -> tuple:
        """Why each segment starts: ``gap`` (a time gap or a jump of more than
        ``breakage_distance_m``), ``no_candidate`` (fixes with no road within their
        radius lie between the two steps: the car left the graph), ``speed`` (a route
        exists, but not within ``max_speed_mps`` × Δt), ``unroutable`` (no route)."""
        reasons: list = [None]
        if len(seg) < 2:
            return tuple(reasons)
        vbreak = np.diff(seg) > 0
        has = obs.cands.has
        for b in np.flatnonzero(vbreak | still_gap).tolist():
            if vbreak[b]:
                reasons.append(self._reason(b, steps.kept, has, layers, forced, gc))
            if still_gap[b]:  # the car stood across a time gap: the HMM ran on
                reasons.append("gap")
        return tuple(reasons)

    def _reason(self, b, k, has, layers, forced, gc) -> str:
        cfg = self.config.transition
        if forced[b]:
            return "gap"
        lo, hi = int(k[b]), int(k[b + 1])
        if hi - lo > 1 and not has[lo + 1 : hi].all():
            return "no_candidate"
        # no route within the bound: is one there without the speed limit?
        wide = cfg.route_factor * gc[b : b + 1] + cfg.route_slack_m
        rd, _ = self.route_distances(
            layers.edge[b : b + 1],
            layers.offset[b : b + 1],
            layers.edge[b + 1 : b + 2],
            layers.offset[b + 1 : b + 2],
            wide,
            np.zeros(1, dtype=bool),
        )
        return "speed" if np.isfinite(rd).any() else "unroutable"

    # ------------------------------------------------------------------ routing
    def route_distances(self, Ef, Of, Et, Ot, bound, forced) -> tuple[np.ndarray, np.ndarray]:
        """Route distance ``(s, K, K)`` from candidates ``Ef/Of[s, K]`` to ``Et/Ot[s, K]``
        (inf where no route within ``bound[s]`` or where ``forced[s]``), and whether it
        is a mid-edge U-turn.

        Parameters
        ----------
        Ef, Of, Et, Ot
            Edges (-1: padding) and offsets (m) of the candidates before and after.
        bound
            Route bound per move (m).
        forced
            Moves that are breaks whatever the route.

        Returns
        -------
        tuple of numpy.ndarray
            Route distances (m) and the mid-edge U-turn flags.
        """
        cfg = self.config.transition
        ns, k = Ef.shape
        kern = _kernels.exact(ns)
        if kern is not None:
            route = np.empty((ns, k, Et.shape[1]))
            um = np.empty(route.shape, dtype=bool)
            self._route_kernel(kern, Ef, Of, Et, Ot, bound, forced, None, route, um, None)
            return route, um
        L = self.edge_len
        ei = Ef[:, :, None]
        ej = Et[:, None, :]
        oi = Of[:, :, None]
        oj = Ot[:, None, :]
        valid = (ei >= 0) & (ej >= 0) & ~forced[:, None, None]
        efs = np.where(Ef >= 0, Ef, 0)
        ets = np.where(Et >= 0, Et, 0)
        leni = L[efs][:, :, None]
        tail = leni - oi  # rest of the source edge after the candidate
        head = (L[ets] - Ot)[:, None, :]  # rest of the target edge after the candidate
        lines = self.lines
        # network distances, by windows of steps
        net = np.full((ns, k, Et.shape[1]), np.inf)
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
            bmax = float(bound[a:b][~forced[a:b]].max())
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
        # transition costs the straight-line step itself; never a U-turn)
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
        return route, use_mid & np.isfinite(route)

    def _route_kernel(self, kern, Ef, Of, Et, Ot, bound, forced, gc, out, um, best):
        """:meth:`route_distances` compiled (``gc`` given: the deviations from it, and
        their minimum per move into ``best``), into ``out`` and ``um``."""
        lines = self.lines
        c = np.ascontiguousarray
        none = np.zeros(0)
        kern.route_loop(
            c(Ef, dtype=np.int64),
            c(Of, dtype=np.float64),
            c(Et, dtype=np.int64),
            c(Ot, dtype=np.float64),
            np.array(np.broadcast_to(bound, len(Ef)), dtype=np.float64),
            np.array(np.broadcast_to(forced, len(Ef)), dtype=bool),
            none if gc is None else c(gc, dtype=np.float64),
            self.edge_len,
            c(lines.edge_reverse),
            c(lines.edge_u),
            c(lines.edge_v),
            c(lines.turn_offsets),
            c(lines.turn_to),
            c(lines.turn_w),
            lines.turn_in_offsets,
            lines.turn_in,
            lines.turn_from,
            float(self.config.transition.uturn_penalty_m),
            out,
            um,
            none if best is None else best,
        )

    def _reconstruct(self, ch_edge, ch_off, seg, uturn_mid, state, bound):
        """Edge sequence per segment and each step's position in it."""
        nk = len(ch_edge)
        lines = self.lines
        # which moves need a path search
        need = []
        if nk > 1:
            t = np.arange(nk - 1)
            cont = seg[1:] == seg[:-1]
            ea, eb = ch_edge[:-1], ch_edge[1:]
            direct = (lines.edge_v[ea] == lines.edge_u[eb]) & ~lines.is_uturn(ea, eb)
            mid = uturn_mid[t, state[:-1], state[1:]]
            need = np.flatnonzero(cont & (ea != eb) & ~direct & ~mid)
        paths: dict[int, np.ndarray] = {}
        w = int(self.config.transition.window)
        pool = None  # as in route_distances
        if len(need) > w:
            ends = np.unique(np.concatenate([ch_edge[need], ch_edge[need + 1]]))
            pool = lines.pool(ends, float(bound[need].max()))
        for a in range(0, len(need), w):
            steps = need[a : a + w]
            pairs = np.column_stack([ch_edge[steps], ch_edge[steps + 1]])
            bmax = float(bound[steps].max())
            limit = bmax + float(self.edge_len[pairs[:, 1]].max())  # as in route_distances
            for s, p in zip(steps, lines.paths(pairs, limit, bmax, pool), strict=True):
                paths[int(s)] = p
        if nk == 0:
            return [[]], np.zeros(0, dtype=np.int64)
        # each step adds to its segment's route: its edge where the segment starts, else
        # the path from the step before (which ends on its edge), else its edge where it
        # differs from the step before's
        start = np.ones(nk, dtype=bool)
        start[1:] = seg[1:] != seg[:-1]
        add = np.ones(nk, dtype=np.int64)
        add[1:] = (ch_edge[1:] != ch_edge[:-1]) | start[1:]
        full = {s + 1: p for s, p in paths.items() if len(p) and not start[s + 1]}
        for i, p in full.items():
            add[i] = len(p)
        end = np.cumsum(add)
        flat = np.repeat(np.asarray(ch_edge, dtype=np.int64), add)
        for i, p in full.items():
            flat[end[i] - add[i] : end[i]] = p
        first = (end - add)[start]  # where each segment's route starts in flat
        pos = end - 1 - first[np.cumsum(start) - 1]
        bounds = np.append(first, end[-1]).tolist()
        flat = flat.tolist()
        routes = [flat[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        return routes, pos
