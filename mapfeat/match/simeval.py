"""Scoring a match against the simulator's truth: true edge per fix, reliability curve.

The truth of a fix is defined **along the route**: the simulator writes the OSM node
sequence it drove (``truth/<drive>/route.csv``) and, at every 0.1 s, the along-route
distance ``s_m`` of the car on the raw centre line through those nodes
(``positions.parquet``). The true edge at a fix is the edge of the route whose span of
``s`` holds the fix's true ``s`` (the route's first and last edges are partly driven).
The matched position is placed on the same axis (the matched edge's span nearest the
true ``s`` plus its ``offset_m``), which gives an along-route error in metres. See
``docs/match-measurements.md`` ("Simulated drives") for why a node tolerance is reported beside the
strict figure.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

__all__ = [
    "TrueRoute",
    "true_route",
    "true_route_edges",
    "score_simulated_drive",
    "reliability",
    "projection_floor",
    "NODE_TOL_M",
]

#: Default node tolerance of ``correct_tol`` (m along the route): see docs/match.md.
NODE_TOL_M = 3.0


@dataclass(frozen=True)
class TrueRoute:
    """The true route of a simulated drive on the matcher's graph.

    Attributes
    ----------
    edge
        Edge index of each span, in driving order, int64[J].
    s0, s1
        Along-route distance (m) where each span starts and ends, float64[J].
    off0
        The edge's offset (m) at ``s0`` (0 for a fully driven edge; the first edge of a
        drive may start mid-edge).
    node_s
        Along-route distance of every graph node the route passes, float64.
    x, y, s
        The route's centre-line polyline (graph projection, m) and its along-route
        distance at each vertex.
    """

    edge: np.ndarray
    s0: np.ndarray
    s1: np.ndarray
    off0: np.ndarray
    node_s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    s: np.ndarray

    def span_at(self, s: np.ndarray) -> np.ndarray:
        """Index of the span holding each along-route distance (-1 outside the route)."""
        s = np.asarray(s, dtype=np.float64)
        j = np.searchsorted(self.s0, s, side="right") - 1
        ok = (j >= 0) & (s <= self.s1[np.clip(j, 0, None)] + 1e-9)
        return np.where(ok, j, -1)

    def node_distance(self, s: np.ndarray) -> np.ndarray:
        """Along-route distance (m) from each ``s`` to the nearest graph node passed."""
        s = np.asarray(s, dtype=np.float64)
        if not len(self.node_s):
            return np.full(len(s), np.inf)
        k = np.clip(np.searchsorted(self.node_s, s), 1, max(len(self.node_s) - 1, 1))
        lo = np.abs(s - self.node_s[np.clip(k - 1, 0, None)])
        hi = np.abs(self.node_s[np.clip(k, 0, len(self.node_s) - 1)] - s)
        return np.minimum(lo, hi)

    def along(self, edge: np.ndarray, offset: np.ndarray, near_s: np.ndarray) -> np.ndarray:
        """Along-route distance of positions ``(edge, offset)``, taking the traversal of
        the edge nearest ``near_s`` (NaN where the edge is not on the route)."""
        out = np.full(len(edge), np.nan)
        spans: dict[int, list[int]] = {}
        for j, e in enumerate(self.edge.tolist()):
            spans.setdefault(e, []).append(j)
        for i, (e, o, s) in enumerate(
            zip(
                np.asarray(edge).tolist(), np.asarray(offset).tolist(), near_s.tolist(), strict=True
            )
        ):
            best = np.inf
            for j in spans.get(e, ()):
                sm = float(np.clip(self.s0[j] + o - self.off0[j], self.s0[j], self.s1[j]))
                if abs(sm - s) < best:
                    best = abs(sm - s)
                    out[i] = sm
        return out


def projection_floor(graph, sim_dir: str | Path, drive_id: str, window_m: float = 40.0):
    """Per fix: is the fix's own projection onto the *true* route (within ``window_m``
    of the true position) on the true edge? The share of True is what a matcher that
    knew the route and placed each fix by itself would score: a floor set by the GPS
    noise along the road, not by the matcher.

    Returns
    -------
    numpy.ndarray
        bool per fix of ``drives/<drive_id>/gps.csv`` (time order of the file).
    """
    from mapfeat.io import read_gps

    sim_dir = Path(sim_dir)
    tr = true_route(graph, sim_dir, drive_id)
    gps, _ = read_gps(sim_dir / "drives" / drive_id / "gps.csv")
    pos = pd.read_parquet(sim_dir / "truth" / drive_id / "positions.parquet")
    t_fix = gps["ts"].astype("datetime64[us, UTC]").astype("int64").to_numpy()
    t_pos = pos["ts"].astype("datetime64[us, UTC]").astype("int64").to_numpy()
    s_true = np.interp(t_fix, t_pos, pos["s_m"].to_numpy())
    fx, fy = graph.to_xy(gps["lon"].to_numpy(), gps["lat"].to_numpy())
    ax, ay, bx, by = tr.x[:-1], tr.y[:-1], tr.x[1:], tr.y[1:]
    s_proj = np.full(len(fx), np.nan)
    for i in range(len(fx)):
        w = np.flatnonzero((tr.s[1:] >= s_true[i] - window_m) & (tr.s[:-1] <= s_true[i] + window_m))
        if not len(w):
            continue
        dx, dy = bx[w] - ax[w], by[w] - ay[w]
        l2 = np.maximum(dx * dx + dy * dy, 1e-12)
        t = np.clip(((fx[i] - ax[w]) * dx + (fy[i] - ay[w]) * dy) / l2, 0.0, 1.0)
        k = int(np.argmin(np.hypot(ax[w] + t * dx - fx[i], ay[w] + t * dy - fy[i])))
        s_proj[i] = tr.s[w[k]] + t[k] * np.sqrt(l2[k])
    return (tr.span_at(np.nan_to_num(s_proj, nan=-1.0)) == tr.span_at(s_true)) & np.isfinite(s_proj)


def _osm_nodes(path: Path) -> tuple[dict[int, int], np.ndarray, np.ndarray]:
    ids: dict[int, int] = {}
    lon: list[float] = []
    lat: list[float] = []
    for _, el in ET.iterparse(path):
        if el.tag == "node":
            ids[int(el.get("id"))] = len(lon)
            lon.append(float(el.get("lon")))
            lat.append(float(el.get("lat")))
        el.clear()
    return ids, np.asarray(lon), np.asarray(lat)


def true_route(graph, sim_dir: str | Path, drive_id: str) -> TrueRoute:
    """The true route of one simulated drive as spans of along-route distance.

    Parameters
    ----------
    graph
        The ``RoadGraph`` built from the simulator's ``town.osm``.
    sim_dir
        The simulator output folder (``town.osm``, ``truth/<drive_id>/route.csv``).
    drive_id
        The drive.

    Returns
    -------
    TrueRoute
        The spans, in driving order.
    """
    sim_dir = Path(sim_dir)
    ids, lon, lat = _osm_nodes(sim_dir / "town.osm")
    nodes = pd.read_csv(sim_dir / "truth" / drive_id / "route.csv")["node_id"].to_numpy()
    k = np.array([ids[int(n)] for n in nodes], dtype=np.int64)
    x, y = graph.to_xy(lon[k], lat[k])
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    s = np.r_[0.0, np.cumsum(np.hypot(np.diff(x), np.diff(y)))]
    gi = np.asarray(graph.node_index(nodes.astype(np.int64)))
    at = np.flatnonzero(gi >= 0)
    L = np.asarray(graph.edge_len_xy, dtype=np.float64)
    edges, s0, s1, off0 = [], [], [], []

    def nearest_of(cands: np.ndarray, px: float, py: float) -> int:
        if not len(cands):
            return -1
        c = graph.nearest_edges(np.array([px]), np.array([py]), 5.0, k=None)
        hit = [e for e in c.edge.tolist() if e in set(cands.tolist())]
        return hit[0] if hit else -1

    if len(at) and at[0] > 0:  # starts mid-edge: an edge into the first graph node
        n0 = gi[at[0]]
        e = nearest_of(np.asarray(graph.into(n0)), x[0], y[0])
        if e >= 0:
            edges.append(e)
            s0.append(0.0)
            s1.append(s[at[0]])
            off0.append(max(L[e] - s[at[0]], 0.0))
    for a, b in zip(at[:-1].tolist(), at[1:].tolist(), strict=True):
        u, v = gi[a], gi[b]
        out = np.asarray(graph.out_of(u))
        cand = out[np.asarray(graph.edge_v)[out] == v]
        if len(cand) > 1:  # parallel edges: the one whose length matches
            cand = cand[np.argsort(np.abs(L[cand] - (s[b] - s[a])))]
        if len(cand):
            edges.append(int(cand[0]))
            s0.append(s[a])
            s1.append(s[b])
            off0.append(0.0)
    if len(at) and at[-1] < len(nodes) - 1:  # ends mid-edge
        e = nearest_of(np.asarray(graph.out_of(gi[at[-1]])), x[-1], y[-1])
        if e >= 0:
            edges.append(e)
            s0.append(s[at[-1]])
            s1.append(s[-1])
            off0.append(0.0)
    return TrueRoute(
        np.asarray(edges, dtype=np.int64),
        np.asarray(s0, dtype=np.float64),
        np.asarray(s1, dtype=np.float64),
        np.asarray(off0, dtype=np.float64),
        s[at],
        x,
        y,
        s,
    )


def true_route_edges(graph, sim_dir: str | Path, drive_id: str) -> np.ndarray:
    """Edge indices of the true route (partly driven first and last edges included)."""
    return true_route(graph, sim_dir, drive_id).edge


def score_simulated_drive(
    graph, result, sim_dir: str | Path, drive_id: str, node_tol_m: float = NODE_TOL_M
) -> pd.DataFrame:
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
    node_tol_m
        Tolerance of ``correct_tol`` (m along the route).

    Returns
    -------
    pandas.DataFrame
        One row per fix: ``prob``; ``matched`` (the fix has an edge); ``true_edge``
        (index, -1 where the true position is off the known route); ``correct`` (the
        matched edge is the true edge: strict); ``s_true`` and ``s_err_m`` (the matched
        position's along-route distance minus the true one, NaN when the matched edge
        is not on the true route); ``node_dist_m`` (along-route distance from the true
        position to the nearest graph node); ``correct_tol`` (strict, or on the true
        route within ``node_tol_m`` of the true position: a miss of the edge by at most
        ``node_tol_m`` across a node); ``speed_mps`` (true speed).
    """
    sim_dir = Path(sim_dir)
    pos = pd.read_parquet(sim_dir / "truth" / drive_id / "positions.parquet")
    tr = true_route(graph, sim_dir, drive_id)
    m = result.matched
    t_fix = m["ts"].astype("datetime64[us, UTC]").astype("int64").to_numpy()
    t_pos = pos["ts"].astype("datetime64[us, UTC]").astype("int64").to_numpy()
    s_true = np.interp(t_fix, t_pos, pos["s_m"].to_numpy())
    speed = np.interp(t_fix, t_pos, pos["speed_kmh"].to_numpy()) / 3.6
    j = tr.span_at(s_true)
    te = np.where(j >= 0, tr.edge[np.clip(j, 0, None)], -1) if len(tr.edge) else np.full(len(m), -1)
    has = m["edge_id"].notna().to_numpy()
    me = np.full(len(m), -1, dtype=np.int64)
    me[has] = graph.edge_index(m["edge_id"].to_numpy(dtype=np.int64, na_value=-1)[has])
    off = m["offset_m"].to_numpy(dtype=np.float64)
    s_m = np.full(len(m), np.nan)
    s_m[has] = tr.along(me[has], off[has], s_true[has])
    err = s_m - s_true
    correct = has & (me == te) & (te >= 0)
    return pd.DataFrame(
        {
            "prob": m["prob"].to_numpy(),
            "matched": has,
            "correct": correct,
            "correct_tol": correct | (has & (te >= 0) & (np.abs(err) <= node_tol_m)),
            "true_edge": te,
            "matched_edge": me,
            "s_true": s_true,
            "s_err_m": err,
            "node_dist_m": tr.node_distance(s_true),
            "speed_mps": speed,
        }
    )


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
