"""Route-map images: the planned route and nearby roads, heading-up around the car.

This stands in for the paper's rendered TomTom frames. For every 0.1 s step an image of
``size × size`` pixels covering ``extent_m × extent_m`` metres is rasterised with numpy:

- channel 0: every road of the graph (both directions of a road drawn once);
- channel 1: the planned route of the current segment (the matched route edges).

The car sits at the centre of pixel (row 3/4·size, column size/2), facing up
(three quarters of the view lie ahead). Roads are densified to points at
most a third of a pixel apart and the points' pixels set to 255, so lines are one pixel
wide. The renderer needs only the `RoadGraph` arrays ``geom_offsets``, ``geom_xy``
(metres, local projection), ``edge_reverse`` (optional) and ``edge_index``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["RouteMapRenderer", "route_polyline", "densify"]


def densify(xy: np.ndarray, offsets: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points along polylines at most ``spacing`` apart.

    Parameters
    ----------
    xy
        Vertices of all polylines, float[V, 2].
    offsets
        Polyline p has vertices ``xy[offsets[p]:offsets[p + 1]]``, int[P + 1].
    spacing
        Largest gap between consecutive output points (m).

    Returns
    -------
    points
        float[M, 2], the vertices and interpolated points.
    along
        float[M], distance of each point along its own polyline from its first vertex.
    """
    offsets = np.asarray(offsets, dtype=np.int64)
    if len(xy) < 2 or len(offsets) < 2:
        return np.empty((0, 2)), np.empty(0)
    seg_a = np.arange(len(xy) - 1)
    # keep segments whose both ends belong to the same polyline
    poly_of = np.searchsorted(offsets, np.arange(len(xy)), side="right") - 1
    keep = poly_of[seg_a] == poly_of[seg_a + 1]
    seg_a = seg_a[keep]
    a, b = xy[seg_a], xy[seg_a + 1]
    seg_len = np.hypot(*(b - a).T)
    n = np.maximum(1, np.ceil(seg_len / spacing).astype(np.int64))
    # cumulative along-polyline distance at each segment start
    step_len = np.zeros(len(xy))
    step_len[seg_a + 1] = seg_len
    cum = np.cumsum(step_len)
    cum -= cum[offsets[poly_of]]
    seg_id = np.repeat(np.arange(len(seg_a)), n)
    first = np.cumsum(n) - n
    frac = (np.arange(n.sum()) - first[seg_id]) / n[seg_id]
    pts = a[seg_id] + (b - a)[seg_id] * frac[:, None]
    along = cum[seg_a][seg_id] + seg_len[seg_id] * frac
    # add each polyline's last vertex
    last = offsets[1:] - 1
    has = offsets[1:] - offsets[:-1] >= 1
    pts = np.concatenate([pts, xy[last[has]]])
    along = np.concatenate([along, cum[last[has]]])
    return pts, along


def route_polyline(graph, edge_idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and cumulative distance of consecutive edges joined into one polyline.

    Parameters
    ----------
    graph
        A `RoadGraph` (uses ``geom_offsets`` and ``geom_xy``).
    edge_idx
        Edge indices in driving order.

    Returns
    -------
    xy
        float[V, 2] vertices (metres).
    cum
        float[V] distance from the start of the first edge, the along-route ``s``.
    """
    edge_idx = np.asarray(edge_idx, dtype=np.int64)
    if len(edge_idx) == 0:
        return np.empty((0, 2)), np.empty(0)
    go = np.asarray(graph.geom_offsets, dtype=np.int64)
    starts, stops = go[edge_idx], go[edge_idx + 1]
    counts = stops - starts
    # each later edge starts where the previous one ended: drop its first vertex
    skip = np.zeros(len(edge_idx), dtype=np.int64)
    skip[1:] = 1
    n = np.maximum(counts - skip, 0)
    first = np.cumsum(n) - n
    idx = np.repeat(starts + skip, n) + (np.arange(n.sum()) - np.repeat(first, n))
    xy = np.asarray(graph.geom_xy, dtype=np.float64)[idx]
    seg = np.hypot(*np.diff(xy, axis=0).T) if len(xy) > 1 else np.empty(0)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    return xy, cum


@dataclass(frozen=True)
class _Frame:
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    ok: np.ndarray


class RouteMapRenderer:
    """Rasterise heading-up route maps from a road graph.

    Parameters
    ----------
    graph
        The `RoadGraph` (or any object with its geometry arrays).
    size
        Image side in pixels.
    extent_m
        Side of the covered square in metres.
    """

    def __init__(self, graph, size: int = 32, extent_m: float = 96.0) -> None:
        self.graph = graph
        self.size = int(size)
        self.extent_m = float(extent_m)
        self.px = self.extent_m / self.size
        self.spacing = self.px / 3.0
        go = np.asarray(graph.geom_offsets, dtype=np.int64)
        n_edges = len(go) - 1
        rev = getattr(graph, "edge_reverse", None)
        keep = np.ones(n_edges, dtype=bool)
        if rev is not None:
            rev = np.asarray(rev)
            keep = (rev < 0) | (np.arange(n_edges) < rev)
        xy = np.asarray(graph.geom_xy, dtype=np.float64)
        sel = np.flatnonzero(keep)
        counts = go[sel + 1] - go[sel]
        idx = np.repeat(go[sel], counts) + (
            np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        )
        sub_off = np.concatenate([[0], np.cumsum(counts)])
        self._road_pts, _ = densify(xy[idx], sub_off, self.spacing)
        self._tree = cKDTree(self._road_pts) if len(self._road_pts) else None
        # farthest image corner from the car: (size/2, 3/4 size) pixels away
        self._reach = self.extent_m * float(np.hypot(0.5, 0.75)) + self.px

    # ------------------------------------------------------------------ geometry
    def poses(self, route_xy: np.ndarray, route_cum: np.ndarray, s: np.ndarray) -> _Frame:
        """Position and heading (radians, CCW from east) at along-route distances ``s``."""
        s = np.asarray(s, dtype=np.float64)
        ok = np.isfinite(s) & (len(route_cum) >= 2)
        if len(route_cum) < 2:
            z = np.zeros_like(s)
            return _Frame(z, z, z, ok)
        sc = np.clip(np.where(ok, s, 0.0), route_cum[0], route_cum[-1])
        x = np.interp(sc, route_cum, route_xy[:, 0])
        y = np.interp(sc, route_cum, route_xy[:, 1])
        d = 2.0  # heading from the chord over ±2 m along the route
        lo = np.clip(sc - d, route_cum[0], route_cum[-1])
        hi = np.clip(sc + d, route_cum[0], route_cum[-1])
        dx = np.interp(hi, route_cum, route_xy[:, 0]) - np.interp(lo, route_cum, route_xy[:, 0])
        dy = np.interp(hi, route_cum, route_xy[:, 1]) - np.interp(lo, route_cum, route_xy[:, 1])
        return _Frame(x, y, np.arctan2(dy, dx), ok)

    # ------------------------------------------------------------------ rendering
    def render(self, route_edges: np.ndarray, s: np.ndarray, chunk: int = 1024) -> np.ndarray:
        """Images for the steps at along-route distances ``s`` of one route segment.

        Parameters
        ----------
        route_edges
            Edge indices of the segment's route, in driving order.
        s
            float[T] along-route distance of each step (NaN: no position, blank image).
        chunk
            Steps rasterised at once (bounds memory).

        Returns
        -------
        numpy.ndarray
            uint8[T, 2, size, size].
        """
        s = np.asarray(s, dtype=np.float64)
        out = np.zeros((len(s), 2, self.size, self.size), dtype=np.uint8)
        rxy, rcum = route_polyline(self.graph, route_edges)
        if len(s) == 0 or len(rcum) < 2:
            return out
        pose = self.poses(rxy, rcum, s)
        rpts, ralong = densify(rxy, np.array([0, len(rxy)]), self.spacing)
        for a in range(0, len(s), chunk):
            steps = np.arange(a, min(a + chunk, len(s)))
            steps = steps[pose.ok[steps]]
            if len(steps) == 0:
                continue
            view = out[a : a + chunk]
            local = _Frame(
                pose.x[steps], pose.y[steps], pose.heading[steps], np.ones(len(steps), bool)
            )
            sub = np.arange(len(steps))
            # channel 0: roads from the KD-tree
            if self._tree is not None:
                hits = self._tree.query_ball_point(
                    np.column_stack([local.x, local.y]), r=self._reach, return_sorted=False
                )
                lens = np.fromiter((len(h) for h in hits), dtype=np.int64, count=len(hits))
                if lens.sum():
                    pidx = np.concatenate([np.asarray(h, dtype=np.int64) for h in hits])
                    step_of = np.repeat(sub, lens)
                    self._paint_local(view, 0, steps - a, step_of, self._road_pts[pidx], local)
            # channel 1: the route, points within reach along s
            sv = np.clip(s[steps], rcum[0], rcum[-1])
            lo = np.searchsorted(ralong, sv - self._reach, side="left")
            hi = np.searchsorted(ralong, sv + self._reach, side="right")
            n = hi - lo
            if n.sum():
                step_of = np.repeat(sub, n)
                pidx = np.repeat(lo, n) + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))
                self._paint_local(view, 1, steps - a, step_of, rpts[pidx], local)
        return out

    def _paint_local(
        self,
        view: np.ndarray,
        ch: int,
        rows: np.ndarray,
        step_of: np.ndarray,
        pts: np.ndarray,
        pose: _Frame,
    ) -> None:
        dx = pts[:, 0] - pose.x[step_of]
        dy = pts[:, 1] - pose.y[step_of]
        c, s = np.cos(pose.heading[step_of]), np.sin(pose.heading[step_of])
        fwd = dx * c + dy * s
        left = -dx * s + dy * c
        row = np.floor(0.75 * self.size + 0.5 - fwd / self.px).astype(np.int64)
        col = np.floor(0.5 * self.size + 0.5 - left / self.px).astype(np.int64)
        inside = (row >= 0) & (row < self.size) & (col >= 0) & (col < self.size)
        view[rows[step_of[inside]], ch, row[inside], col[inside]] = 255
