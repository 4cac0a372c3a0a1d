"""Compiled inner loops of the HMM (numba), with the numpy loops as the fallback.

``route_loop`` gives the lattice's route distances and transition deviations
(:meth:`~mapfeat.match.lattice.Lattice.route_distances`): bounded Dijkstra searches
on the whole line graph, one per candidate edge of a step, reusing the previous step's
search from the same edge, instead of a cropped scipy search per window of steps. A
shortest distance is the same number whichever search finds it, so these, and the
Viterbi path, are the numpy path's to the bit: :func:`exact` gives them once loaded
whatever the trace.

The Viterbi recursion and the forward and backward passes are sequential over the
steps, and with at most 16 states a step is a few hundred flops: in numpy each step is
bound by the cost of its half-dozen calls (≈ 10 µs), in a compiled loop by the flops
(≈ 0.3 µs). ``viterbi_loop`` and ``forward_loop`` / ``backward_loop`` do exactly what the
numpy loops in :mod:`mapfeat.match.hmm` do, in the same order (first maximum wins a
tie), so the states are the same; sums are taken in index order, so posteriors can
differ from numpy's matrix products in the last bits.

Loading them costs ≈ 1.5 s once per process (importing numba, reading the compiled
code from ``__pycache__``; the first compile, once per installation, ≈ 4 s), which a
short trace would not earn back (numpy: ≈ 27 µs a step). So :func:`compiled` gives them
for HMMs of at least ``MIN_STEPS`` steps only, loading them on the first. The choice
depends on the HMM alone, never on what the process matched before: a drive's output is
the same bits in any worker (the two differ in the last bits of ``prob``). Where numba
cannot be imported, :mod:`~mapfeat.match.hmm` runs its numpy loops at every size.
"""

from __future__ import annotations

import functools
import types

import numpy as np

__all__ = ["EXACT_MIN_STEPS", "MIN_STEPS", "compiled", "contiguous", "exact", "load"]

#: Steps of the first HMM that is worth loading the compiled loops for (≈ 0.03 s of numpy,
#: and the routes of a lattice this long gain ≈ 0.1 s from them).
MIN_STEPS = 1000

#: Steps of the first lattice worth loading the compiled loops for, for the loops whose
#: numbers are the numpy path's to the bit (routes, Viterbi; numpy with cropped scipy
#: searches: ≈ 0.1 ms a step).
EXACT_MIN_STEPS = 1000


def _viterbi_loop(emit, trans, state, starts):
    """Viterbi with breaks: fills ``state`` and ``starts`` (a segment starts there)."""
    n, k = emit.shape
    back = np.zeros((n, k), dtype=np.int64)
    ends = np.zeros((n, 2), dtype=np.int64)
    delta = emit[0].copy()
    best = np.empty(k)
    nb = np.empty(k, dtype=np.int64)
    m = 0
    for t in range(n - 1):
        alive = False
        for j in range(k):
            bi = 0
            bv = delta[0] + np.float64(trans[t, 0, j])
            for i in range(1, k):
                v = delta[i] + np.float64(trans[t, i, j])
                if v > bv:
                    bv = v
                    bi = i
            nb[j] = bi
            best[j] = bv + emit[t + 1, j]
            if best[j] > -np.inf:
                alive = True
        if not alive:
            ends[m, 0] = t
            ends[m, 1] = np.argmax(delta)
            m += 1
            starts[t + 1] = True
            for j in range(k):
                delta[j] = emit[t + 1, j]
        else:
            for j in range(k):
                back[t + 1, j] = nb[j]
                delta[j] = best[j]
    ends[m, 0] = n - 1
    ends[m, 1] = np.argmax(delta)
    # backtrack each segment from its end
    for e in range(m + 1):
        t = ends[e, 0]
        state[t] = ends[e, 1]
        while not starts[t]:
            state[t - 1] = back[t, state[t]]
            t -= 1


def _forward_loop(tr, em, starts, alpha, t0):
    """Scaled forward pass from step ``t0`` (``alpha[t0 - 1]`` known); returns the first
    step whose message underflowed (the caller takes it in log space), or ``n``."""
    n, k = alpha.shape
    a = np.empty(k)
    for t in range(t0, n):
        if starts[t]:
            z = 0.0
            for j in range(k):
                z += em[t, j]
            for j in range(k):
                alpha[t, j] = em[t, j] / z
            continue
        z = 0.0
        for j in range(k):
            s = 0.0
            for i in range(k):
                s += alpha[t - 1, i] * np.float64(tr[t - 1, i, j])
            a[j] = s
            z += s
        if not z > 0:
            return t
        for j in range(k):
            alpha[t, j] = a[j] / z
    return n


def _backward_loop(tr, starts, beta, t0):
    """Scaled backward pass from step ``t0`` down (``beta[t0 + 1]`` known); returns the
    first step whose message underflowed, or -1."""
    n, k = beta.shape
    b = np.empty(k)
    for t in range(t0, -1, -1):
        if starts[t + 1]:
            for j in range(k):
                beta[t, j] = 1.0
            continue
        z = 0.0
        for i in range(k):
            s = 0.0
            for j in range(k):
                s += np.float64(tr[t, i, j]) * beta[t + 1, j]
            b[i] = s
            z += s
        if not z > 0:
            return t
        for i in range(k):
            beta[t, i] = b[i] / z
    return -1


#: Metres a search of the route kernel goes beyond what its step needs, so that the next
#: step's search from the same edge (most are: 85-90 % at 1 Hz) reads it instead
_ROUTE_SLACK_M = 25.0


def _route_loop(
    Ef,
    Of,
    Et,
    Ot,
    bound,
    forced,
    gc,
    L,
    erev,
    eu,
    ev,
    toff,
    tto,
    tw,
    ioff,
    iarc,
    tfrom,
    pen,
    out,
    um,
    best,
):
    """Route distances of moves: a bounded Dijkstra on the whole line graph per source
    edge of a step, or the previous step's search from the same edge where that went
    far enough.

    ``out[s, i, j]`` is what :meth:`~mapfeat.match.lattice.Lattice.route_distances`
    gives (route, m), or, where ``gc`` has a row per move, ``|route - gc[s]|`` (the
    transition's deviation) and ``best[s]`` its minimum; ``um`` the mid-edge U-turn
    flags. A distance within a search's limit is the minimum over paths of their
    left-to-right sums of arc weights whichever Dijkstra finds it (rounding is
    monotone), so the routes are the same numbers as the cropped searches of the numpy
    path. A search settles every edge within the step's bound, less the rest of the
    source edge, plus a metre; a target's distance is the least over its turns from
    settled edges (the edge before it on a route within the bound is among them, as the
    target's own length is in its distance; a route beyond the bound is ``inf`` either
    way)."""
    ns, ka = Ef.shape
    kb = Et.shape[1]
    ne = L.shape[0]
    dev = gc.shape[0] > 0
    dist = np.empty(ne)
    seen = np.zeros(ne, dtype=np.int64)  # search id that last reached the edge
    done = np.zeros(ne, dtype=np.int64)  # search id that settled it
    cap = tto.shape[0] + 1
    hk = np.empty(cap)
    hv = np.empty(cap, dtype=np.int64)
    dd = np.empty((ka, kb))
    # the searches of the previous and of this step: source edge, reach, and the edges
    # they settled with their distances (a slice of a buffer)
    p_e = np.full(ka, -1, dtype=np.int64)
    p_r = np.zeros(ka)
    p_a = np.zeros(ka, dtype=np.int64)
    p_n = np.zeros(ka, dtype=np.int64)
    c_e = np.full(ka, -1, dtype=np.int64)
    c_r = np.zeros(ka)
    c_a = np.zeros(ka, dtype=np.int64)
    c_n = np.zeros(ka, dtype=np.int64)
    p_bv = np.empty(1024, dtype=np.int64)
    p_bd = np.empty(1024)
    c_bv = np.empty(1024, dtype=np.int64)
    c_bd = np.empty(1024)
    sid = 0
    for s in range(ns):
        if dev:
            best[s] = np.inf
        # this step's searches become the previous ones
        p_e, c_e = c_e, p_e
        p_r, c_r = c_r, p_r
        p_a, c_a = c_a, p_a
        p_n, c_n = c_n, p_n
        p_bv, c_bv = c_bv, p_bv
        p_bd, c_bd = c_bd, p_bd
        for i in range(ka):
            c_e[i] = -1
        nb = 0
        if forced[s]:
            for i in range(ka):
                for j in range(kb):
                    out[s, i, j] = np.inf
                    um[s, i, j] = False
            continue
        ntg = 0
        for j in range(kb):
            if Et[s, j] >= 0:
                ntg += 1
        for i in range(ka):
            src = Ef[s, i]
            for j in range(kb):
                dd[i, j] = np.inf
            if src < 0 or ntg == 0:
                continue
            # a route within the bound has tail + dd - head <= bound
            need = bound[s] - (L[src] - Of[s, i]) + 1.0
            sid += 1
            hit = -1
            for q in range(ka):
                if p_e[q] == src and p_r[q] >= need:
                    hit = q
                    break
            if hit >= 0:
                cnt = p_n[hit]
                a0 = p_a[hit]
                reach = p_r[hit]
                if nb + cnt > c_bv.shape[0]:
                    m = max(2 * c_bv.shape[0], nb + cnt)
                    nv_ = np.empty(m, dtype=np.int64)
                    nd_ = np.empty(m)
                    nv_[:nb] = c_bv[:nb]
                    nd_[:nb] = c_bd[:nb]
                    c_bv = nv_
                    c_bd = nd_
                for q in range(cnt):
                    v = p_bv[a0 + q]
                    done[v] = sid
                    dist[v] = p_bd[a0 + q]
                    c_bv[nb + q] = v
                    c_bd[nb + q] = p_bd[a0 + q]
                c_e[i] = src
                c_r[i] = reach
                c_a[i] = nb
                c_n[i] = cnt
                nb += cnt
            else:
                limit = need + _ROUTE_SLACK_M
                c_e[i] = src
                c_r[i] = limit
                c_a[i] = nb
                dist[src] = 0.0
                seen[src] = sid
                hk[0] = 0.0
                hv[0] = src
                hn = 1
                while hn > 0:
                    d = hk[0]
                    v = hv[0]
                    # pop the heap's minimum
                    hn -= 1
                    if hn > 0:
                        kk = hk[hn]
                        vv = hv[hn]
                        p = 0
                        while True:
                            c = 2 * p + 1
                            if c >= hn:
                                break
                            if c + 1 < hn and hk[c + 1] < hk[c]:
                                c += 1
                            if hk[c] < kk:
                                hk[p] = hk[c]
                                hv[p] = hv[c]
                                p = c
                            else:
                                break
                        hk[p] = kk
                        hv[p] = vv
                    if done[v] == sid or d > dist[v]:
                        continue
                    done[v] = sid
                    if nb >= c_bv.shape[0]:
                        m = 2 * c_bv.shape[0]
                        nv_ = np.empty(m, dtype=np.int64)
                        nd_ = np.empty(m)
                        nv_[:nb] = c_bv[:nb]
                        nd_[:nb] = c_bd[:nb]
                        c_bv = nv_
                        c_bd = nd_
                    c_bv[nb] = v
                    c_bd[nb] = d
                    nb += 1
                    for a in range(toff[v], toff[v + 1]):
                        w = tto[a]
                        if done[w] == sid:
                            continue
                        nv = d + tw[a]
                        if nv <= limit and (seen[w] != sid or nv < dist[w]):
                            seen[w] = sid
                            dist[w] = nv
                            # push
                            p = hn
                            hn += 1
                            while p > 0:
                                q = (p - 1) // 2
                                if hk[q] > nv:
                                    hk[p] = hk[q]
                                    hv[p] = hv[q]
                                    p = q
                                else:
                                    break
                            hk[p] = nv
                            hv[p] = w
                c_n[i] = nb - c_a[i]
            for j in range(kb):
                e = Et[s, j]
                if e < 0 or e == src:  # the same edge's route is not a path's
                    continue
                m = np.inf
                for a in range(ioff[e], ioff[e + 1]):
                    q = tfrom[iarc[a]]
                    if done[q] == sid:
                        v = dist[q] + tw[iarc[a]]
                        if v < m:
                            m = v
                dd[i, j] = m
        # the routes, as the numpy path computes them, operation for operation
        for i in range(ka):
            ei = Ef[s, i]
            oi = Of[s, i]
            efs = ei if ei >= 0 else 0
            leni = L[efs]
            tail = leni - oi
            for j in range(kb):
                ej = Et[s, j]
                if ei < 0 or ej < 0:  # padding: no move
                    out[s, i, j] = np.inf
                    um[s, i, j] = False
                    continue
                oj = Ot[s, j]
                ets = ej
                if ei == ej:
                    r = oj - oi
                    if not r > 0.0:
                        r = 0.0
                else:
                    r = tail + dd[i, j] - (L[ets] - oj)
                rev = (erev[efs] == ej) or ((ev[efs] == eu[ets]) and (eu[efs] == ev[ets]))
                mid = abs((leni - oj) - oi) + pen
                use_mid = rev and mid < r
                if use_mid:
                    r = mid
                if not (ei >= 0 and ej >= 0 and r <= bound[s]):
                    r = np.inf
                um[s, i, j] = use_mid and r < np.inf
                if dev:
                    r = abs(r - gc[s])
                    if r < best[s]:
                        best[s] = r
                out[s, i, j] = r


#: The types the loops are compiled for, eagerly at load, so that no compile ever lands
#: in the middle of a match (:func:`contiguous` gives the arrays these types).
_SIGS = {
    # the transitions as float32 (the lattice's) or float64
    "viterbi": [f"void(f8[:, ::1], {t}[:, :, ::1], i8[::1], b1[::1])" for t in ("f4", "f8")],
    "forward": [f"i8({t}[:, :, ::1], f8[:, ::1], b1[::1], f8[:, ::1], i8)" for t in ("f4", "f8")],
    "backward": [f"i8({t}[:, :, ::1], b1[::1], f8[:, ::1], i8)" for t in ("f4", "f8")],
    "route": [
        "void(i8[:, ::1], f8[:, ::1], i8[:, ::1], f8[:, ::1], f8[::1], b1[::1], f8[::1], "
        f"f8[::1], i8[::1], i8[::1], i8[::1], i8[::1], i8[::1], f8[::1], i8[::1], i8[::1], "
        f"i8[::1], f8, {o}[:, :, ::1], "
        "b1[:, :, ::1], f8[::1])"
        for o in ("f8", "f4")
    ],
}


@functools.cache
def load() -> types.SimpleNamespace | None:
    """The compiled loops (``viterbi_loop``, ``forward_loop``, ``backward_loop``), or
    ``None`` where numba cannot be imported. Loaded once per process."""
    try:
        from numba import njit
    except Exception:  # numba is a dependency; without it the numpy loops still work
        return None

    def jit(name, fn, cache):
        # cache=True: compiled once per installation (into __pycache__), not per process
        sigs = _SIGS[name]
        return njit(sigs if isinstance(sigs, list) else [sigs], cache=cache, nogil=True)(fn)

    # no writable cache location (a read-only install without a home): compile in
    # memory; a compiler that fails: the numpy loops
    for cache in (True, False):
        try:
            return types.SimpleNamespace(
                viterbi_loop=jit("viterbi", _viterbi_loop, cache),
                forward_loop=jit("forward", _forward_loop, cache),
                backward_loop=jit("backward", _backward_loop, cache),
                route_loop=jit("route", _route_loop, cache),
            )
        except Exception:
            continue
    return None


def contiguous(a: np.ndarray) -> np.ndarray:
    """``a`` as a C-contiguous float32 or float64 array, the compiled loops' types (they
    widen a float32 transition exactly: they compute in float64 either way)."""
    if a.dtype == np.float32:
        return np.ascontiguousarray(a)
    return np.ascontiguousarray(a, dtype=np.float64)


def exact(n_steps: int) -> types.SimpleNamespace | None:
    """The compiled loops for the route distances and the Viterbi path of ``n_steps``
    steps: once loaded, or for ``EXACT_MIN_STEPS`` or more (``None`` otherwise, or
    without numba). These give the numpy path's numbers to the bit (unlike the forward
    and backward passes), so the choice may depend on what the process ran before."""
    if n_steps >= EXACT_MIN_STEPS or load.cache_info().currsize:
        # through compiled(), so that whatever stands in for it (a run on the numpy
        # loops only) stands in here too
        return compiled(max(n_steps, MIN_STEPS))
    return None


def compiled(n_steps: int) -> types.SimpleNamespace | None:
    """The compiled loops for an HMM of ``n_steps`` steps: for ``MIN_STEPS`` or more
    (``None`` below, or without numba: the numpy loops)."""
    return load() if n_steps >= MIN_STEPS else None
