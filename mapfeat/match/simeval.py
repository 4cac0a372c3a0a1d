"""Scoring a match against the simulator's truth: true edge per fix, reliability curve."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

__all__ = ["true_route_edges", "true_edge_at", "score_simulated_drive", "reliability"]


def true_route_edges(graph, route_nodes: np.ndarray) -> np.ndarray:
    """Edge indices of the true route from the OSM node sequence the simulator drove.

    Parameters
    ----------
    graph
        The ``RoadGraph`` built from the simulator's ``town.osm``.
    route_nodes
        OSM node ids in driving order (``truth/<drive>/route.csv``).

    Returns
    -------
    numpy.ndarray
        int64 edge indices, in driving order (graph nodes only; a pair of consecutive
        graph nodes with no edge between them is skipped).
    """
    idx = graph.node_index(np.asarray(route_nodes, dtype=np.int64))
    idx = idx[idx >= 0]
    if len(idx) < 2:
        return np.zeros(0, dtype=np.int64)
    keep = np.ones(len(idx), dtype=bool)
    keep[1:] = idx[1:] != idx[:-1]
    idx = idx[keep]
    n = len(graph.node_id)
    key = graph.edge_u.astype(np.int64) * n + graph.edge_v
    order = np.argsort(key, kind="stable")
    want = idx[:-1].astype(np.int64) * n + idx[1:]
    pos = np.clip(np.searchsorted(key[order], want), 0, len(key) - 1)
    hit = key[order][pos] == want
    return order[pos][hit].astype(np.int64)


def true_edge_at(
    graph, route_edges: np.ndarray, lon, lat, s_m=None, radius: float = 15.0
) -> np.ndarray:
    """The true-route edge at each true position (``-1`` where none in range).

    Positions are walked in driving order (by ``s_m``) with a pointer into the route;
    each takes the nearest route edge within ``radius`` among the traversals at or after
    the pointer (so that an edge driven both ways, or twice, resolves to the traversal
    in progress).

    Parameters
    ----------
    graph
        The road graph.
    route_edges
        Edge indices of the true route, in driving order.
    lon, lat
        True positions at the fix times (WGS84 degrees).
    s_m
        True along-route distance at the fix times (metres; only its order is used),
        or ``None`` for positions already in driving order.
    radius
        Search radius around the true position, metres.

    Returns
    -------
    numpy.ndarray
        int64 edge index per position.
    """
    x, y = graph.to_xy(np.asarray(lon), np.asarray(lat))
    c = graph.nearest_edges(x, y, radius, k=None)
    out = np.full(len(x), -1, dtype=np.int64)
    route_edges = np.asarray(route_edges, dtype=np.int64)
    occ: dict[int, list[int]] = {}
    for k, e in enumerate(route_edges.tolist()):
        occ.setdefault(e, []).append(k)
    cands: list[list[tuple[float, int]]] = [[] for _ in range(len(x))]
    for p, e, d in zip(c.point.tolist(), c.edge.tolist(), c.dist.tolist(), strict=True):
        if e in occ:
            cands[p].append((d, e))
    # walk the positions in time order with a pointer into the route: each position
    # takes the nearest on-route edge among the next few route entries (so that an edge
    # driven both ways, or twice, resolves to the traversal in progress)
    order = np.argsort(np.asarray(s_m)) if s_m is not None else np.arange(len(x))
    ptr = 0
    for p in order.tolist():
        best = None
        for d, e in cands[p]:
            ks = [k for k in occ[e] if k >= ptr - 1]
            if not ks:
                continue
            k = ks[0]
            score = d + 0.5 * max(0, k - ptr)  # prefer the traversal in progress
            if best is None or score < best[0]:
                best = (score, k, e)
        if best is not None:
            out[p] = best[2]
            ptr = max(ptr, best[1])
    return out


def score_simulated_drive(graph, result, sim_dir: str | Path, drive_id: str) -> pd.DataFrame:
    """Per-fix truth of one simulated drive's match.

    Parameters
    ----------
    graph
        The road graph of the simulator's town.
    result
        The ``MatchResult`` of the drive's ``gps.csv``.
    sim_dir
        The simulator output folder.
    drive_id
        The drive.

    Returns
    -------
    pandas.DataFrame
        ``prob``, ``matched`` (bool: the fix has an edge), ``correct`` (bool: the matched
        edge is the true edge at that time), ``true_edge`` (index, -1 where unknown).
    """
    sim_dir = Path(sim_dir)
    truth = sim_dir / "truth" / drive_id
    nodes = pd.read_csv(truth / "route.csv")["node_id"].to_numpy()
    pos = pd.read_parquet(truth / "positions.parquet")
    route_edges = _with_partial_ends(graph, true_route_edges(graph, nodes), nodes, pos)
    m = result.matched
    t_fix = m["ts"].astype("datetime64[us, UTC]").astype("int64").to_numpy()
    t_pos = pos["ts"].astype("datetime64[us, UTC]").astype("int64").to_numpy()
    lon = np.interp(t_fix, t_pos, pos["lon"].to_numpy())
    lat = np.interp(t_fix, t_pos, pos["lat"].to_numpy())
    s_true = np.interp(t_fix, t_pos, pos["s_m"].to_numpy())
    te = true_edge_at(graph, route_edges, lon, lat, s_true)
    has = m["edge_id"].notna().to_numpy()
    me = np.full(len(m), -1, dtype=np.int64)
    me[has] = graph.edge_index(m["edge_id"].to_numpy(dtype=np.int64, na_value=-1)[has])
    return pd.DataFrame(
        {
            "prob": m["prob"].to_numpy(),
            "matched": has,
            "correct": has & (me == te) & (te >= 0),
            "true_edge": te,
        }
    )


def _with_partial_ends(graph, route_edges, nodes, pos) -> np.ndarray:
    """Add the partly driven edges before the first and after the last graph node."""
    idx = graph.node_index(np.asarray(nodes, dtype=np.int64))
    gi = np.flatnonzero(idx >= 0)
    if len(gi) == 0:
        return route_edges
    x, y = graph.to_xy(pos["lon"].to_numpy()[[0, -1]], pos["lat"].to_numpy()[[0, -1]])
    out = [np.asarray(route_edges, dtype=np.int64)]
    if gi[0] > 0:  # starts mid-edge: the edge into the first graph node nearest the start
        cand = np.asarray(
            graph.in_edges[graph.in_offsets[idx[gi[0]]] : graph.in_offsets[idx[gi[0]] + 1]]
        )
        c = graph.nearest_edges(x[:1], y[:1], 30.0, k=None)
        hit = [e for e in c.edge.tolist() if e in set(cand.tolist())]
        if hit:
            out.insert(0, np.array([hit[0]], dtype=np.int64))
    if gi[-1] < len(idx) - 1:  # ends mid-edge
        n = idx[gi[-1]]
        cand = np.asarray(graph.out_edges[graph.out_offsets[n] : graph.out_offsets[n + 1]])
        c = graph.nearest_edges(x[1:], y[1:], 30.0, k=None)
        hit = [e for e in c.edge.tolist() if e in set(cand.tolist())]
        if hit:
            out.append(np.array([hit[0]], dtype=np.int64))
    return np.concatenate(out)


def reliability(
    prob: np.ndarray, correct: np.ndarray, edges=(0, 0.5, 0.7, 0.8, 0.9, 0.95, 0.99, 1.0)
) -> pd.DataFrame:
    """Reliability curve: fraction correct per ``prob`` bin.

    Parameters
    ----------
    prob
        Posterior per matched fix.
    correct
        Whether each fix is on its true edge.
    edges
        Bin edges (the last bin is closed).

    Returns
    -------
    pandas.DataFrame
        ``lo``, ``hi``, ``n``, ``mean_prob``, ``frac_correct`` per bin.
    """
    prob = np.asarray(prob, dtype=float)
    correct = np.asarray(correct, dtype=bool)
    edges = np.asarray(edges, dtype=float)
    b = np.clip(np.searchsorted(edges, prob, side="right") - 1, 0, len(edges) - 2)
    rows = []
    for i in range(len(edges) - 1):
        s = b == i
        rows.append(
            {
                "lo": edges[i],
                "hi": edges[i + 1],
                "n": int(s.sum()),
                "mean_prob": float(prob[s].mean()) if s.any() else np.nan,
                "frac_correct": float(correct[s].mean()) if s.any() else np.nan,
            }
        )
    return pd.DataFrame(rows)
