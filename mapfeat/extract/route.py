"""Along-route geometry: the route the car drives as one polyline with cumulative distance.

The route is a sequence of edge **indices** of a :class:`~mapfeat.graph.RoadGraph`. Their
projected polylines (``geom_xy``) are concatenated in driving order into one polyline;
the along-route distance ``s`` is measured on it (metres from the start of the first
edge, the same metric as ``edge_len_xy`` and the matcher's ``offset_m``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapfeat.errors import ExtractError

__all__ = ["RouteGeometry", "build_route", "wrap_deg"]


def wrap_deg(a: np.ndarray) -> np.ndarray:
    """Wrap angles in degrees to [-180, 180).

    Parameters
    ----------
    a
        Angles in degrees.

    Returns
    -------
    numpy.ndarray
        The same angles in [-180, 180).
    """
    return (np.asarray(a, dtype=np.float64) + 180.0) % 360.0 - 180.0


@dataclass(frozen=True)
class RouteGeometry:
    """One route as a polyline with cumulative distance.

    Attributes
    ----------
    edges
        Edge indices of the route in driving order, int64[K].
    edge_start
        Along-route distance where each route edge starts, float64[K+1]; the last value
        is the route length.
    xy
        Vertices of the concatenated polyline, float64[M, 2] (metres, the graph's local
        projection), consecutive duplicates removed.
    cum
        Along-route distance of each vertex, float64[M] (strictly increasing).
    seg_heading
        Heading of polyline segment ``i`` (from vertex i to i+1), radians counter-clockwise
        from east, float64[M-1].
    node_index
        Graph node index of each route node, int64[K+1]: the start node of the first edge,
        then the end node of every edge.
    node_s
        Along-route distance of each route node, float64[K+1] (``edge_start``).
    """

    edges: np.ndarray
    edge_start: np.ndarray
    xy: np.ndarray
    cum: np.ndarray
    seg_heading: np.ndarray
    node_index: np.ndarray
    node_s: np.ndarray

    @property
    def length(self) -> float:
        """Total along-route length in metres."""
        return float(self.edge_start[-1])

    def edge_at(self, s: np.ndarray) -> np.ndarray:
        """Position in ``edges`` of the route edge containing each distance.

        A distance exactly on a node belongs to the edge that starts there (the last
        edge for the route's end).

        Parameters
        ----------
        s
            Along-route distances in metres.

        Returns
        -------
        numpy.ndarray
            int64 positions into ``edges``.
        """
        k = np.searchsorted(self.edge_start, s, side="right") - 1
        return np.clip(k, 0, len(self.edges) - 1)

    def point_at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Coordinates of the route at along-route distances (linear on the polyline).

        Parameters
        ----------
        s
            Along-route distances in metres (clamped to the route).

        Returns
        -------
        tuple of numpy.ndarray
            ``(x, y)`` in metres.
        """
        if len(self.cum) == 1:
            s = np.asarray(s, dtype=np.float64)
            return np.full(s.shape, self.xy[0, 0]), np.full(s.shape, self.xy[0, 1])
        return np.interp(s, self.cum, self.xy[:, 0]), np.interp(s, self.cum, self.xy[:, 1])

    def heading_at(self, s: np.ndarray, chord: float = 0.0) -> np.ndarray:
        """Heading of the route at along-route distances.

        With ``chord = 0`` the heading at ``s`` is the direction of the polyline segment
        containing ``s``; on a vertex it is the segment that starts there (the one ahead),
        at the route's end the last segment. With ``chord > 0`` it is the direction of the
        chord from ``s − chord/2`` to ``s + chord/2`` (shifted inside the route within
        ``chord/2`` of its ends), which does not jump at every vertex; where that chord is shorter than a quarter of its
        nominal length (the apex of a U-turn), the segment direction is used.

        Parameters
        ----------
        s
            Along-route distances in metres.
        chord
            Length of the centred chord in metres (0: the segment direction).

        Returns
        -------
        numpy.ndarray
            Radians counter-clockwise from east.
        """
        s = np.asarray(s, dtype=np.float64)
        if len(self.seg_heading) == 0:
            return np.zeros(s.shape)
        i = np.searchsorted(self.cum, s, side="right") - 1
        seg = self.seg_heading[np.clip(i, 0, len(self.seg_heading) - 1)]
        if chord <= 0:
            return seg
        lo = np.clip(s - chord / 2, 0.0, max(self.length - chord, 0.0))
        ax, ay = self.point_at(lo)
        bx, by = self.point_at(np.minimum(lo + chord, self.length))
        dx, dy = bx - ax, by - ay
        short = dx * dx + dy * dy < (0.25 * chord) ** 2
        return np.where(short, seg, np.arctan2(dy, dx))


def build_route(graph, route_edges: np.ndarray) -> RouteGeometry:
    """Concatenate the projected polylines of route edges into one route.

    Parameters
    ----------
    graph
        A :class:`~mapfeat.graph.RoadGraph` (uses ``geom_offsets``, ``geom_xy``,
        ``geom_cum``, ``edge_len_xy``, ``edge_u``, ``edge_v``).
    route_edges
        Edge indices in driving order.

    Returns
    -------
    RouteGeometry
        The route polyline with cumulative distances and its node events.

    Raises
    ------
    ExtractError
        If the route is empty, holds an unknown edge index, or two consecutive edges do
        not share a node.
    """
    edges = np.asarray(route_edges, dtype=np.int64).ravel()
    n_edges = len(graph.edge_len_xy)
    if len(edges) == 0:
        raise ExtractError("route has no edges")
    if edges.min() < 0 or edges.max() >= n_edges:
        bad = edges[(edges < 0) | (edges >= n_edges)][0]
        raise ExtractError(f"route edge index {bad} is not in the graph ({n_edges} edges)")
    eu = np.asarray(graph.edge_u, dtype=np.int64)[edges]
    ev = np.asarray(graph.edge_v, dtype=np.int64)[edges]
    broken = np.nonzero(ev[:-1] != eu[1:])[0]
    if len(broken):
        k = int(broken[0])
        raise ExtractError(
            f"route is not connected: edge at seq {k} ends at node index {ev[k]}, "
            f"the next starts at {eu[k + 1]}"
        )
    lens = np.asarray(graph.edge_len_xy, dtype=np.float64)[edges]
    edge_start = np.concatenate([[0.0], np.cumsum(lens)])

    off = np.asarray(graph.geom_offsets, dtype=np.int64)
    a, b = off[edges], off[edges + 1]
    counts = b - a
    # gather the vertices of all route edges in one go
    total = int(counts.sum())
    starts = np.repeat(a - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    gidx = starts + np.arange(total)
    xy = np.asarray(graph.geom_xy, dtype=np.float64)[gidx]
    cum = np.asarray(graph.geom_cum, dtype=np.float64)[gidx] + np.repeat(edge_start[:-1], counts)
    # drop vertices that do not advance (the shared node of consecutive edges, repeats)
    keep = np.ones(total, dtype=bool)
    if total > 1:
        keep[1:] = np.diff(cum) > 1e-9
    xy, cum = xy[keep], cum[keep]
    d = np.diff(xy, axis=0)
    seg_heading = np.arctan2(d[:, 1], d[:, 0])
    node_index = np.concatenate([eu[:1], ev])
    return RouteGeometry(
        edges=edges,
        edge_start=edge_start,
        xy=xy,
        cum=cum,
        seg_heading=seg_heading,
        node_index=node_index,
        node_s=edge_start.copy(),
    )
