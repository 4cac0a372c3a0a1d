"""Make every road of a graph a simple edge: two distinct ends, no parallel road.

A closed way (a test track, a roundabout drawn as one way) or a way that crosses itself
gives an edge whose two ends are the same node; two roads joining the same two nodes
give parallel edges. Both break anything that tells roads apart by their end nodes: a
route that drives a loop three times is the same edge sequence as one that drives it
once, and the second half of a loop looks like a U-turn on the first. So the graph build
cuts such roads at interior vertices:

- a road from a node to itself is cut into three roads at the vertices nearest to a
  third and two thirds of its length;
- of several roads joining the same two nodes, all but the one with the fewest vertices
  (the first, among equals) are cut in two at the vertex nearest to half their length.

A road with too few interior vertices for its cut gets a vertex at the middle of its
longest segment first. A cut vertex becomes a graph node: with the id of the input's
vertex where it has one (an OSM node id), else a new id below every id in use
(negative for ordinary inputs). Twins (the two directions of a two-way road) are cut at
the same points, so the pieces stay twins.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["SplitResult", "split_loops"]


class SplitResult(NamedTuple):
    """The edges after :func:`split_loops`, in the order of their source edges.

    Attributes
    ----------
    src
        ``int64[E']``: the input edge each output edge was cut from; the pieces of one
        edge follow each other in driving order.
    piece
        ``int64[E']``: the piece's position in driving order along its source edge
        (0 for an edge that was not cut).
    n_pieces
        ``int64[E']``: how many pieces its source edge was cut into (1: not cut).
    u, v
        ``int64[E']`` node ids of the ends.
    coords, offsets
        The geometry: vertices of edge ``i`` are ``coords[offsets[i]:offsets[i+1]]``.
    rev
        ``int64[E']`` twin index, −1 where none.
    loops
        Roads (twins once) that started and ended at the same node and were cut.
    parallel
        Roads (twins once) that joined the same two nodes as another road and were cut.
    vertices_added
        Vertices inserted because a road had too few interior vertices for its cut.
    """

    src: np.ndarray
    piece: np.ndarray
    n_pieces: np.ndarray
    u: np.ndarray
    v: np.ndarray
    coords: np.ndarray
    offsets: np.ndarray
    rev: np.ndarray
    loops: int
    parallel: int
    vertices_added: int


def _pieces_needed(u: np.ndarray, v: np.ndarray, counts: np.ndarray, canon: np.ndarray):
    """Number of pieces each canonical edge must be cut into (1, 2 or 3)."""
    e = u.size
    need = np.ones(e, dtype=np.int64)
    loop = canon & (u == v)
    need[loop] = 3
    cand = np.flatnonzero(canon & (u != v))
    if cand.size > 1:
        a = np.minimum(u[cand], v[cand])
        b = np.maximum(u[cand], v[cand])
        # one sort of a hash of the pair finds the candidates (a country: millions of
        # edges, a few parallel roads); equal hashes are then checked exactly
        with np.errstate(over="ignore"):
            h = a.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15) + b.astype(np.uint64)
        order = np.argsort(h)
        hs = h[order]
        same = hs[1:] == hs[:-1]
        if same.any():  # rare: sort the groups of parallel roads only
            member = np.zeros(order.size, dtype=bool)
            member[1:] |= same
            member[:-1] |= same
            sub = order[member]
            c, a, b = cand[sub], a[sub], b[sub]
            # inside a group keep the simplest road whole (fewest vertices, then first)
            o = np.lexsort((c, counts[c], b, a))
            c, a, b = c[o], a[o], b[o]
            dup = np.zeros(c.size, dtype=bool)
            dup[1:] = (a[1:] == a[:-1]) & (b[1:] == b[:-1])
            need[c[dup]] = 2
    return need, int(loop.sum()), int((need == 2).sum())


def _planar_cum(xy: np.ndarray) -> np.ndarray:
    """Cumulative length of lon/lat vertices in locally scaled degrees (for choosing cuts)."""
    k = np.cos(np.radians(float(np.mean(xy[:, 1]))))
    d = np.hypot(np.diff(xy[:, 0]) * k, np.diff(xy[:, 1]))
    return np.concatenate([[0.0], np.cumsum(d)])


def _densify(xy: np.ndarray, ids: np.ndarray, need_interior: int):
    """Insert vertices in the middle of the longest segments until there are enough."""
    added = 0
    while xy.shape[0] - 2 < need_interior:
        seg = np.hypot(*np.diff(xy, axis=0).T)
        j = int(np.argmax(seg))
        xy = np.insert(xy, j + 1, (xy[j] + xy[j + 1]) / 2.0, axis=0)
        ids = np.insert(ids, j + 1, -1)
        added += 1
    return xy, ids, added


def _cut_positions(cum: np.ndarray, pieces: int) -> list[int]:
    """Interior vertex indices nearest to ``1/pieces, 2/pieces, ...`` of the length."""
    n = cum.size
    total = cum[-1]
    cuts: list[int] = []
    prev = 0
    for j in range(1, pieces):
        lo, hi = prev + 1, n - 1 - (pieces - j)  # leave room for the cuts still to come
        target = total * j / pieces
        k = lo + int(np.argmin(np.abs(cum[lo : hi + 1] - target)))
        cuts.append(k)
        prev = k
    return cuts


def split_loops(
    u: np.ndarray,
    v: np.ndarray,
    coords: np.ndarray,
    offsets: np.ndarray,
    rev: np.ndarray,
    *,
    vertex_ids: np.ndarray | None = None,
    used_ids: np.ndarray | None = None,
) -> SplitResult:
    """Cut self-loops and parallel roads so that every edge joins two distinct nodes.

    Parameters
    ----------
    u, v
        ``int64[E]`` node ids of each directed edge's ends.
    coords, offsets
        Lon/lat vertices of the edges (``offsets`` has ``E + 1`` entries).
    rev
        ``int64[E]`` index of each edge's twin (same road, vertices reversed), −1 none.
    vertex_ids
        Optional ``int64[V]`` node id of every vertex (−1 where it has none): a cut at a
        vertex with an id uses that id (OSM builds pass the OSM node ids).
    used_ids
        Every node id in use besides ``u``/``v`` (e.g. a nodes table), so that new ids
        are below all of them.

    Returns
    -------
    SplitResult
        The cut edges. Where nothing needs cutting, ``src`` is ``arange(E)`` and the
        geometry is the input's.
    """
    u = np.asarray(u, dtype=np.int64)
    v = np.asarray(v, dtype=np.int64)
    rev = np.asarray(rev, dtype=np.int64)
    e = u.size
    idx = np.arange(e, dtype=np.int64)
    counts = np.diff(offsets)
    canon = (rev < 0) | (idx < rev)
    need, n_loops, n_par = _pieces_needed(u, v, counts, canon)
    todo = np.flatnonzero(need > 1)
    if todo.size == 0:
        one = np.ones(e, dtype=np.int64)
        return SplitResult(idx, np.zeros(e, np.int64), one, u, v, coords, offsets, rev, 0, 0, 0)

    lows = [u.min(), v.min(), 0]
    if used_ids is not None and len(used_ids):
        lows.append(np.min(used_ids))
    next_id = int(min(lows)) - 1

    extra_xy: list[np.ndarray] = []  # geometries of the cut edges, appended after coords
    nxt = coords.shape[0]  # index the next appended geometry starts at
    # per piece: source edge, piece number, first and last vertex (extended index), ends
    p_src, p_k, p_n, p_first, p_last, p_u, p_v = [], [], [], [], [], [], []
    added = 0
    for c in todo.tolist():
        pieces = int(need[c])
        xy = coords[offsets[c] : offsets[c + 1]]
        ids = (
            vertex_ids[offsets[c] : offsets[c + 1]].astype(np.int64)
            if vertex_ids is not None
            else np.full(xy.shape[0], -1, dtype=np.int64)
        )
        xy, ids, k_added = _densify(xy, ids, pieces - 1)
        added += k_added
        cuts = _cut_positions(_planar_cum(xy), pieces)
        bounds = [0, *cuts, xy.shape[0] - 1]
        ends = [int(u[c])]
        for k in cuts:
            if ids[k] >= 0:
                ends.append(int(ids[k]))
            else:
                ends.append(next_id)
                next_id -= 1
        ends.append(int(v[c]))
        start = nxt
        extra_xy.append(xy)
        nxt += xy.shape[0]
        for k in range(pieces):
            p_src.append(c)
            p_k.append(k)
            p_n.append(pieces)
            p_first.append(start + bounds[k])
            p_last.append(start + bounds[k + 1])
            p_u.append(ends[k])
            p_v.append(ends[k + 1])
        t = int(rev[c])
        if t >= 0:  # the twin: the same cuts, reversed
            n = xy.shape[0]
            start_t = nxt
            extra_xy.append(xy[::-1])
            nxt += n
            for k in range(pieces):
                j = pieces - 1 - k  # the canonical piece this one reverses
                p_src.append(t)
                p_k.append(k)
                p_n.append(pieces)
                p_first.append(start_t + (n - 1 - bounds[j + 1]))
                p_last.append(start_t + (n - 1 - bounds[j]))
                p_u.append(ends[j + 1])
                p_v.append(ends[j])

    cut = np.zeros(e, dtype=bool)
    cut[np.asarray(p_src, dtype=np.int64)] = True
    keep = np.flatnonzero(~cut)
    src = np.concatenate([keep, np.asarray(p_src, dtype=np.int64)])
    piece = np.concatenate([np.zeros(keep.size, np.int64), np.asarray(p_k, dtype=np.int64)])
    n_pieces = np.concatenate([np.ones(keep.size, np.int64), np.asarray(p_n, dtype=np.int64)])
    first = np.concatenate([offsets[keep], np.asarray(p_first, dtype=np.int64)])
    last = np.concatenate([offsets[keep + 1] - 1, np.asarray(p_last, dtype=np.int64)])
    nu = np.concatenate([u[keep], np.asarray(p_u, dtype=np.int64)])
    nv = np.concatenate([v[keep], np.asarray(p_v, dtype=np.int64)])
    order = np.lexsort((piece, src))
    src, piece, n_pieces = src[order], piece[order], n_pieces[order]
    first, last, nu, nv = first[order], last[order], nu[order], nv[order]

    ext = np.concatenate([coords, *extra_xy]) if extra_xy else coords
    cnt = last - first + 1
    new_off = np.zeros(src.size + 1, dtype=np.int64)
    np.cumsum(cnt, out=new_off[1:])
    loc = np.arange(new_off[-1], dtype=np.int64) - np.repeat(new_off[:-1], cnt)
    new_coords = ext[np.repeat(first, cnt) + loc]

    # twins: piece k of an edge <-> piece (n - 1 - k) of its twin
    head = np.flatnonzero(piece == 0)  # output index of piece 0 of each source edge
    pos_of_src = np.empty(e, dtype=np.int64)
    pos_of_src[src[head]] = head
    r = rev[src]
    new_rev = np.where(r >= 0, pos_of_src[np.maximum(r, 0)] + (n_pieces - 1 - piece), -1)
    return SplitResult(
        src, piece, n_pieces, nu, nv, new_coords, new_off, new_rev, n_loops, n_par, added
    )
