"""Bounded shortest paths between candidate edges on the edge-based (line) graph.

The search runs on the *line graph* of the road graph: one vertex per directed edge, one
arc per allowed turn ``a -> b`` (``b`` leaves the node where ``a`` ends), weighted by the
length of ``b`` plus a penalty when ``b`` is the reverse of ``a`` (a U-turn at the node).
On this graph one-ways and the direction of travel are respected by construction, and a
U-turn anywhere on a path costs its penalty (on a node graph it would be invisible).

Searches are batched: for a window of HMM steps the line graph is cropped to the edges
whose bounding box lies within the route bound of the window's candidates (no path of
that length can leave it), and one ``scipy.sparse.csgraph.dijkstra`` call with every
distinct source candidate edge of the window and ``limit`` gives all the distances of
the window at once (the reuse across consecutive steps is the distinct-sources step).
A caller with many windows crops once for all of them (:meth:`LineGraph.pool`) and each
window within that, so that a large graph is not scanned edge by edge per window.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

__all__ = ["LineGraph", "Pool"]

_EPS = 1e-6  # zero-length edges still get a positive arc weight


class Pool(NamedTuple):
    """Edges to crop within (:meth:`LineGraph.pool`): their indices and bboxes."""

    edges: np.ndarray
    bbox: np.ndarray


class LineGraph:
    """Turn graph of a ``RoadGraph`` with cropped, bounded multi-source searches.

    Parameters
    ----------
    edge_u, edge_v
        Node index of each edge's start and end.
    edge_len
        Length of each edge on the projected polyline (``edge_len_xy``), metres.
    edge_reverse
        Index of the reverse edge, or -1.
    out_offsets, out_edges
        CSR of the edges leaving each node.
    bbox
        ``(E, 4)`` array ``minx, miny, maxx, maxy`` of each edge's geometry.
    uturn_penalty
        Metres added to a turn onto the reverse edge.
    """

    def __init__(
        self,
        edge_u: np.ndarray,
        edge_v: np.ndarray,
        edge_len: np.ndarray,
        edge_reverse: np.ndarray,
        out_offsets: np.ndarray,
        out_edges: np.ndarray,
        bbox: np.ndarray,
        uturn_penalty: float,
    ) -> None:
        e = len(edge_u)
        self.n_edges = e
        self.edge_u = np.asarray(edge_u, dtype=np.int64)
        self.edge_v = np.asarray(edge_v, dtype=np.int64)
        self.edge_len = np.asarray(edge_len, dtype=np.float64)
        self.edge_reverse = np.asarray(edge_reverse, dtype=np.int64)
        self.bbox = np.asarray(bbox, dtype=np.float64)
        self.uturn_penalty = float(uturn_penalty)
        out_offsets = np.asarray(out_offsets, dtype=np.int64)
        out_edges = np.asarray(out_edges, dtype=np.int64)
        cnt = out_offsets[self.edge_v + 1] - out_offsets[self.edge_v]
        self.turn_offsets = np.zeros(e + 1, dtype=np.int64)
        np.cumsum(cnt, out=self.turn_offsets[1:])
        total = int(self.turn_offsets[-1])
        frm = np.repeat(np.arange(e, dtype=np.int64), cnt)
        pos = (
            np.arange(total, dtype=np.int64)
            - self.turn_offsets[frm]
            + out_offsets[self.edge_v[frm]]
        )
        to = out_edges[pos]
        self.turn_to = to
        self.turn_uturn = self.is_uturn(frm, to)
        self.turn_w = self.edge_len[to] + _EPS + np.where(self.turn_uturn, self.uturn_penalty, 0.0)
        # the turns into each edge (CSR over the edge turned onto), for the compiled routes
        self.turn_from = frm
        self.turn_in = np.argsort(to, kind="stable").astype(np.int64)
        self.turn_in_offsets = np.zeros(e + 1, dtype=np.int64)
        np.cumsum(np.bincount(to, minlength=e), out=self.turn_in_offsets[1:])
        # scratch map global edge -> local vertex of the current crop (reset after use)
        self._local = np.full(e, -1, dtype=np.int64)

    @classmethod
    def from_graph(cls, graph, uturn_penalty: float) -> LineGraph:
        """Build from a ``RoadGraph`` (the contract arrays of docs/architecture.md).

        Parameters
        ----------
        graph
            The road graph.
        uturn_penalty
            Metres added to a U-turn.

        Returns
        -------
        LineGraph
            The turn graph.
        """
        off = np.asarray(graph.geom_offsets, dtype=np.int64)
        gxy = np.asarray(graph.geom_xy, dtype=np.float64)
        e = len(graph.edge_u)
        if e:
            starts = off[:-1]
            bbox = np.column_stack(
                [
                    np.minimum.reduceat(gxy[:, 0], starts),
                    np.minimum.reduceat(gxy[:, 1], starts),
                    np.maximum.reduceat(gxy[:, 0], starts),
                    np.maximum.reduceat(gxy[:, 1], starts),
                ]
            )
        else:
            bbox = np.zeros((0, 4))
        rev = getattr(graph, "edge_reverse", None)
        if rev is None:
            rev = np.full(e, -1, dtype=np.int64)
        return cls(
            graph.edge_u,
            graph.edge_v,
            graph.edge_len_xy,
            rev,
            graph.out_offsets,
            graph.out_edges,
            bbox,
            uturn_penalty,
        )

    def is_uturn(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Whether moving from edge ``a`` onto edge ``b`` turns back on the same road.

        Parameters
        ----------
        a, b
            Edge indices (broadcastable).

        Returns
        -------
        numpy.ndarray
            bool, True where ``b`` is the reverse of ``a`` (by ``edge_reverse``, or by
            having the same two nodes the other way round).
        """
        a = np.asarray(a)
        b = np.asarray(b)
        return (self.edge_reverse[a] == b) | (
            (self.edge_u[b] == self.edge_v[a]) & (self.edge_v[b] == self.edge_u[a])
        )

    def crop(self, edges: np.ndarray, margin: float, pool: Pool | None = None) -> np.ndarray:
        """Edges whose bbox intersects the bbox of ``edges`` grown by ``margin``.

        Parameters
        ----------
        edges
            Edge indices.
        margin
            Metres.
        pool
            A :meth:`pool` that holds the answer (the crop of a larger box), or ``None``
            for every edge. It gives the same answer; it only saves each window of a
            batch the pass over every edge of a large graph.

        Returns
        -------
        numpy.ndarray
            Sorted edge indices.
        """
        bb = self.bbox[edges]
        x0 = bb[:, 0].min() - margin
        y0 = bb[:, 1].min() - margin
        x1 = bb[:, 2].max() + margin
        y1 = bb[:, 3].max() + margin
        b = self.bbox if pool is None else pool.bbox
        m = (b[:, 2] >= x0) & (b[:, 0] <= x1) & (b[:, 3] >= y0) & (b[:, 1] <= y1)
        return np.flatnonzero(m) if pool is None else pool.edges[m]

    def pool(self, edges: np.ndarray, margin: float) -> Pool | None:
        """The crop of ``edges`` grown by ``margin``, to crop within (see :meth:`crop`);
        ``None`` where it holds most of the graph anyway."""
        sub = self.crop(edges, margin)
        if len(sub) > self.n_edges // 2:
            return None
        return Pool(sub, self.bbox[sub])

    def _local_csr(self, loc: np.ndarray) -> csr_matrix:
        n = len(loc)
        self._local[loc] = np.arange(n)
        cnt = self.turn_offsets[loc + 1] - self.turn_offsets[loc]
        total = int(cnt.sum())
        first = np.zeros(n, dtype=np.int64)
        np.cumsum(cnt[:-1], out=first[1:])
        idx = np.arange(total, dtype=np.int64) - np.repeat(first - self.turn_offsets[loc], cnt)
        to = self._local[self.turn_to[idx]]
        keep = to >= 0
        frm_local = np.repeat(np.arange(n, dtype=np.int64), cnt)[keep]
        indptr = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(np.bincount(frm_local, minlength=n), out=indptr[1:])
        return csr_matrix((self.turn_w[idx][keep], to[keep], indptr), shape=(n, n))

    def distances(
        self,
        sources: np.ndarray,
        targets: np.ndarray,
        limit: float,
        margin: float,
        pool: Pool | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bounded distances from every source edge's end to every target edge's end.

        The distance from edge ``a`` to edge ``b`` is the length of the edges driven
        after ``a`` up to and including ``b`` (plus U-turn penalties); ``a -> a`` is 0.

        Parameters
        ----------
        sources, targets
            Distinct edge indices (sorted for ``sources``).
        limit
            Search bound on that distance; farther pairs are ``inf``.
        margin
            Crop margin around the sources' and targets' bounding boxes, metres.
        pool
            As for :meth:`crop`.

        Returns
        -------
        dist : numpy.ndarray
            ``(len(sources), n_local)`` distances.
        src_rows : numpy.ndarray
            The row of each source (``sources`` order).
        local : numpy.ndarray
            Local column of each target edge (``targets`` order).
        """
        both = np.concatenate([sources, targets])
        loc = self.crop(both, margin, pool)
        try:
            g = self._local_csr(loc)
            src_local = self._local[sources]
            tgt_local = self._local[targets]
        finally:
            self._local[loc] = -1
        dist = dijkstra(g, directed=True, indices=src_local, limit=limit)
        return dist, np.arange(len(sources)), tgt_local

    def paths(
        self, pairs: np.ndarray, limit: float, margin: float, pool: Pool | None = None
    ) -> list[np.ndarray]:
        """Shortest edge sequences for given (source, target) edge pairs.

        Parameters
        ----------
        pairs
            ``(m, 2)`` edge indices; each target must be reachable within ``limit``.
        limit, margin, pool
            As for :meth:`distances`.

        Returns
        -------
        list of numpy.ndarray
            For each pair, the edges strictly between source and target followed by
            the target (the source excluded); empty where source equals target or the
            target is unreachable.
        """
        if len(pairs) == 0:
            return []
        srcs, inv = np.unique(pairs[:, 0], return_inverse=True)
        loc = self.crop(np.concatenate([pairs[:, 0], pairs[:, 1]]), margin, pool)
        try:
            g = self._local_csr(loc)
            src_local = self._local[srcs]
            tgt_local = self._local[pairs[:, 1]]
        finally:
            self._local[loc] = -1
        dist, pred = dijkstra(
            g, directed=True, indices=src_local, limit=limit, return_predecessors=True
        )
        out = []
        for r, tl, sl in zip(inv, tgt_local, src_local[inv], strict=True):
            if tl == sl or not np.isfinite(dist[r, tl]):
                out.append(np.zeros(0, dtype=np.int64))
                continue
            seq = []
            cur = tl
            prow = pred[r]
            while cur != sl and cur >= 0:
                seq.append(cur)
                cur = prow[cur]
            out.append(loc[np.array(seq[::-1], dtype=np.int64)])
        return out
