"""Compiled nearest-edge query (numba) behind :meth:`RoadGraph.nearest_edges`.

The numpy query builds every (point, grid cell, segment) triple of a chunk of points
and sorts all of them twice (nearest segment per edge, then nearest edge per point).
:func:`query` does the same per point in a compiled loop: it visits the point's cells
in the numpy order (x then y), projects onto their segments with the same floating
point operations, keeps per edge its nearest segment (the first one on a tie, as a
stable sort does), adds the twin direction of two-way roads, and orders the point's
edges by distance, then edge index. The rows are the numpy query's to the bit.

:func:`load` compiles it once per process (from ``__pycache__`` after the first time),
or gives ``None`` where numba cannot be imported; the numpy query is then used.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np

__all__ = ["MIN_POINTS", "load", "use"]

#: Points of a query worth loading numba for (once loaded, every query uses it).
MIN_POINTS = 2000


def _less(d, e, a, b):
    """Row ``a`` before row ``b``: nearer, or as near with the lower edge index."""
    return d[a] < d[b] or (d[a] == d[b] and e[a] < e[b])


def _query(
    x, y, r, ok, ix0, ix1, iy0, iy1, ny_total, ukeys, starts, dense, gseg, gedge,
    gxy, cum, edge_reverse, edge_len, k, n_edges,
):  # fmt: skip
    n = x.size
    cap = max(16, 4 * n)
    o_pt = np.empty(cap, np.int64)
    o_edge = np.empty(cap, np.int32)
    o_d = np.empty(cap, np.float64)
    o_off = np.empty(cap, np.float64)
    o_px = np.empty(cap, np.float64)
    o_py = np.empty(cap, np.float64)
    m = 0
    slot = np.full(n_edges, -1, np.int64)  # edge -> its row in the point's buffer
    bcap = 64
    b_edge = np.empty(bcap, np.int64)
    b_d = np.empty(bcap, np.float64)
    b_off = np.empty(bcap, np.float64)
    b_px = np.empty(bcap, np.float64)
    b_py = np.empty(bcap, np.float64)
    nk = ukeys.size
    for i in range(n):
        if not ok[i]:
            continue
        xi = x[i]
        yi = y[i]
        ri = r[i]
        nb = 0
        for ix in range(ix0[i], ix1[i] + 1):
            for iy in range(iy0[i], iy1[i] + 1):
                key = ix * ny_total + iy
                if dense.size:  # the cell's entries straight from the dense table
                    if key < 0 or key >= dense.size - 1:
                        continue
                    j0 = dense[key]
                    j1 = dense[key + 1]
                else:
                    p = np.searchsorted(ukeys, key)
                    if p >= nk or ukeys[p] != key:
                        continue
                    j0 = starts[p]
                    j1 = starts[p + 1]
                for j in range(j0, j1):
                    sg = gseg[j]
                    ax = gxy[sg, 0]
                    ay = gxy[sg, 1]
                    dx = gxy[sg + 1, 0] - ax
                    dy = gxy[sg + 1, 1] - ay
                    qx = xi - ax
                    qy = yi - ay
                    l2 = dx * dx + dy * dy
                    if l2 > 0:
                        tt = (qx * dx + qy * dy) / l2
                        if tt < 0.0:
                            tt = 0.0
                        elif tt > 1.0:
                            tt = 1.0
                    else:
                        tt = 0.0
                    ex = qx - tt * dx
                    ey = qy - tt * dy
                    d = math.hypot(ex, ey)
                    if not d <= ri:
                        continue
                    e = gedge[j]
                    s = slot[e]
                    if s >= 0 and not d < b_d[s]:
                        continue  # an as near or nearer segment of this edge came first
                    if s < 0:
                        if nb + 1 >= bcap:  # room for this row and its twin
                            bcap *= 2
                            b_edge = _grow_i(b_edge, bcap)
                            b_d = _grow_f(b_d, bcap)
                            b_off = _grow_f(b_off, bcap)
                            b_px = _grow_f(b_px, bcap)
                            b_py = _grow_f(b_py, bcap)
                        s = nb
                        nb += 1
                        slot[e] = s
                        b_edge[s] = e
                    c0 = cum[sg]
                    b_d[s] = d
                    b_px[s] = ax + tt * dx
                    b_py[s] = ay + tt * dy
                    b_off[s] = c0 + tt * (cum[sg + 1] - c0)
        if nb == 0:
            continue
        for s in range(nb):
            slot[b_edge[s]] = -1
        # the twin direction of every two-way road hit
        nt = nb
        for s in range(nb):
            te = edge_reverse[b_edge[s]]
            if te >= 0:
                if nt >= bcap:
                    bcap *= 2
                    b_edge = _grow_i(b_edge, bcap)
                    b_d = _grow_f(b_d, bcap)
                    b_off = _grow_f(b_off, bcap)
                    b_px = _grow_f(b_px, bcap)
                    b_py = _grow_f(b_py, bcap)
                b_edge[nt] = te
                b_d[nt] = b_d[s]
                b_px[nt] = b_px[s]
                b_py[nt] = b_py[s]
                b_off[nt] = max(edge_len[te] - b_off[s], 0.0)
                nt += 1
        # order by distance, then edge (a total order: the edges are distinct)
        order = np.arange(nt)
        for a in range(1, nt):
            v = order[a]
            b = a - 1
            while b >= 0 and _less(b_d, b_edge, v, order[b]):
                order[b + 1] = order[b]
                b -= 1
            order[b + 1] = v
        take = nt if k < 0 else min(nt, k)
        if m + take > cap:
            cap = max(2 * cap, m + take)
            o_pt = _grow_i(o_pt, cap)
            o_edge = _grow_i32(o_edge, cap)
            o_d = _grow_f(o_d, cap)
            o_off = _grow_f(o_off, cap)
            o_px = _grow_f(o_px, cap)
            o_py = _grow_f(o_py, cap)
        for a in range(take):
            s = order[a]
            o_pt[m] = i
            o_edge[m] = b_edge[s]
            o_d[m] = b_d[s]
            o_off[m] = b_off[s]
            o_px[m] = b_px[s]
            o_py[m] = b_py[s]
            m += 1
    return o_pt[:m], o_edge[:m], o_d[:m], o_off[:m], o_px[:m], o_py[:m]


def _grow_f(a, n):
    b = np.empty(n, np.float64)
    b[: a.size] = a
    return b


def _grow_i(a, n):
    b = np.empty(n, np.int64)
    b[: a.size] = a
    return b


def _grow_i32(a, n):
    b = np.empty(n, np.int32)
    b[: a.size] = a
    return b


#: The types the query is compiled for, eagerly at load (the wrapper passes these).
_SIG = (
    "(f8[::1], f8[::1], f8[::1], b1[::1], i8[::1], i8[::1], i8[::1], i8[::1], i8, i8[::1], "
    "i8[::1], i8[::1], i8[::1], i4[::1], f8[:, ::1], f8[::1], i4[::1], f8[::1], i8, i8)"
)


@functools.cache
def load() -> Callable | None:
    """The compiled query, or ``None`` where numba cannot be imported or compile."""
    try:
        from numba import njit
    except Exception:  # numba is a dependency; without it the numpy query still works
        return None
    g = globals()
    plain = {f: g[f] for f in ("_less", "_grow_f", "_grow_i", "_grow_i32")}
    for cache in (True, False):  # no writable __pycache__: compile in memory
        try:
            # the query calls its helpers by name: compiled ones while it compiles
            g.update({f: njit(cache=cache, nogil=True)(fn) for f, fn in plain.items()})
            return njit([_SIG], cache=cache, nogil=True)(_query)
        except Exception:
            g.update(plain)
            continue
    return None


def use(n_points: int) -> Callable | None:
    """The compiled query for ``n_points`` points: once loaded, or from ``MIN_POINTS``."""
    if n_points >= MIN_POINTS or load.cache_info().currsize:
        return load()
    return None
