"""Truth features: the 15 map features (docs/features.md) from the true positions on the true route.

The town file is built into a graph by :func:`mapfeat.graph.build_graph`; the true node
route is mapped onto its directed edges (the graph splits ways at junctions and tagged
nodes and keeps OSM ids as ``node_id``), the true centre-line distances are rescaled edge
by edge onto the graph's ``edge_len_xy``, and :func:`mapfeat.extract.features_along_route`
computes the features.
"""

from __future__ import annotations

import numpy as np

from mapfeat.errors import MapfeatError

__all__ = ["truth_features_available", "load_truth_graph", "route_on_graph", "truth_features"]


def truth_features_available() -> bool:
    """Whether ``mapfeat.graph.build_graph`` and ``mapfeat.extract.features_along_route`` work."""
    try:
        from mapfeat.extract import features_along_route  # noqa: F401
        from mapfeat.graph import build_graph  # noqa: F401
    except ImportError:
        return False
    return True


def load_truth_graph(osm_path):
    """The :class:`~mapfeat.graph.RoadGraph` of ``osm_path`` (no progress bar)."""
    from mapfeat.graph import GraphConfig, build_graph

    try:
        cfg = GraphConfig(progress=False)
    except TypeError:
        cfg = GraphConfig()
    return build_graph(osm_path, cfg)


def route_on_graph(
    graph, route_nodes: np.ndarray, s_nodes: np.ndarray, route_lonlat: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Map a node route onto the graph's edges.

    Parameters
    ----------
    graph
        The :class:`~mapfeat.graph.RoadGraph` of the town.
    route_nodes
        OSM node ids driven, int64[K].
    s_nodes
        Along-route distance of each route node (m, simulator projection).
    route_lonlat
        float64[K, 2] of the route nodes.

    Returns
    -------
    (edges, s_start, s_end, g_start, g_end)
        Edge indices in driving order; for each edge the simulator's along-route
        distances where the route enters and leaves it, and the same two places as
        offsets (m along ``edge_len_xy``) on the edge: ``0`` and ``edge_len_xy``, except
        on a partial first edge (the route starts inside it) and a partial last edge.

    Raises
    ------
    MapfeatError
        If a consecutive pair of graph nodes on the route is not an edge of the graph.
    """
    gid = np.asarray(graph.node_id)
    order = np.argsort(gid)
    pos = np.searchsorted(gid[order], route_nodes)
    pos = np.clip(pos, 0, len(gid) - 1)
    is_g = gid[order][pos] == route_nodes
    gidx = np.where(is_g, order[pos], -1)
    ks = np.flatnonzero(is_g)
    if len(ks) == 0:
        raise MapfeatError("truth route: no graph node on the route")
    edges, s0, s1, g0, g1 = [], [], [], [], []
    # head: the edge into the first graph node that passes through route[0]
    if ks[0] > 0:
        e, off = _edge_through(graph, route_lonlat[0], v=gidx[ks[0]])
        edges.append(e)
        s0.append(0.0)
        s1.append(s_nodes[ks[0]])
        g0.append(off)
        g1.append(float(graph.edge_len_xy[e]))
    for ka, kb in zip(ks[:-1], ks[1:], strict=True):
        u, v = gidx[ka], gidx[kb]
        out = graph.out_edges[graph.out_offsets[u] : graph.out_offsets[u + 1]]
        cand = out[graph.edge_v[out] == v]
        if len(cand) == 0:
            raise MapfeatError(
                f"truth route: nodes {route_nodes[ka]} -> {route_nodes[kb]} are not an edge"
            )
        want = s_nodes[kb] - s_nodes[ka]
        e = int(cand[np.argmin(np.abs(graph.edge_len_xy[cand] - want))])
        edges.append(e)
        s0.append(s_nodes[ka])
        s1.append(s_nodes[kb])
        g0.append(0.0)
        g1.append(float(graph.edge_len_xy[e]))
    if ks[-1] < len(route_nodes) - 1:
        e, off = _edge_through(graph, route_lonlat[-1], u=gidx[ks[-1]])
        edges.append(e)
        s0.append(s_nodes[ks[-1]])
        s1.append(s_nodes[-1])
        g0.append(0.0)
        g1.append(off)
    arr = np.asarray
    return arr(edges, np.int64), arr(s0), arr(s1), arr(g0), arr(g1)


def _edge_through(graph, lonlat, u: int | None = None, v: int | None = None) -> tuple[int, float]:
    """The edge (from ``u`` or into ``v``) through a point, and the point's offset on it."""
    x, y = graph.to_xy(np.array([lonlat[0]]), np.array([lonlat[1]]))
    c = graph.nearest_edges(x, y, 2.0)
    ok = np.ones(len(c.edge), bool)
    if u is not None:
        ok &= graph.edge_u[c.edge] == u
    if v is not None:
        ok &= graph.edge_v[c.edge] == v
    if not ok.any():
        raise MapfeatError("truth route: the route's end lies on no graph edge")
    k = int(np.flatnonzero(ok)[0])
    return int(c.edge[k]), float(c.offset[k])


def truth_features(graph, route_nodes, s_nodes, route_lonlat, s_true: np.ndarray):
    """The 15 map features at the true along-route distances ``s_true``.

    Returns
    -------
    pandas.DataFrame
        The columns of :func:`mapfeat.extract.features_along_route`, one row per sample,
        plus ``s_graph_m`` (the distance along ``route_edges`` it was computed at).
    """
    from mapfeat.extract import features_along_route

    edges, s0, s1, g0, g1 = route_on_graph(graph, route_nodes, s_nodes, route_lonlat)
    gcum = np.r_[0.0, np.cumsum(graph.edge_len_xy[edges])]
    # rescale the simulator distance edge by edge onto the graph's lengths
    j = np.clip(np.searchsorted(s1, s_true, side="left"), 0, len(edges) - 1)
    span = np.maximum(s1 - s0, 1e-9)
    frac = np.clip((s_true - s0[j]) / span[j], 0.0, 1.0)
    s_g = gcum[j] + g0[j] + frac * (g1[j] - g0[j])
    s_g = np.clip(s_g, 0.0, gcum[-1])
    df = features_along_route(graph, edges, s_g)
    df["s_graph_m"] = s_g
    return df
