"""The two plotly figures of a drive page: the map and the linked time panels.

Both are built here with plotly's Python API. The time panels' traces carry no arrays of
their own: each names its series in ``meta.ref`` (``[x, y]``), and the page's script
fills them in from the series it also uses for the cursor read-out, so a page holds every
value once.
"""

from __future__ import annotations

import numpy as np

from mapfeat.view.data import DriveData

__all__ = ["map_figure", "time_figure", "MAP_TRACES", "TIME_PANELS"]

#: Names of the map's traces, in drawing order (the page's script and tests find them by name).
MAP_TRACES: tuple[str, ...] = ("graph", "route", "fixes", "unmatched", "breaks")

#: Time panels: (title, [(series, label, colour), ...]).
TIME_PANELS: tuple[tuple[str, tuple[tuple[str, str, str], ...]], ...] = (
    (
        "distance ahead (m)",
        (
            ("f:dist_intersection_m", "intersection", "#1f77b4"),
            ("f:dist_traffic_light_m", "traffic light", "#d62728"),
            ("f:dist_pedestrian_crossing_m", "crossing", "#2ca02c"),
            ("f:dist_yield_sign_m", "yield sign", "#ff7f0e"),
        ),
    ),
    (
        "speed (km/h)",
        (
            ("f:speed_limit_kmh", "speed limit", "#7f7f7f"),
            ("f:free_flow_speed_kmh", "free-flow speed", "#bcbd22"),
            ("can:speed_kmh", "CAN speed", "#1f77b4"),
        ),
    ),
    ("curvature (1/m)", (("f:curvature_1pm", "curvature", "#9467bd"),)),
    ("turn number", (("f:turn_number", "turn number", "#8c564b"),)),
    (
        "heading (deg, left +)",
        (
            ("f:our_road_heading_deg", "our road at next intersection", "#e377c2"),
            ("f:future_heading_1m_deg", "1 m ahead", "#c6dbef"),
            ("f:future_heading_5m_deg", "5 m ahead", "#9ecae1"),
            ("f:future_heading_10m_deg", "10 m ahead", "#6baed6"),
            ("f:future_heading_20m_deg", "20 m ahead", "#3182bd"),
            ("f:future_heading_50m_deg", "50 m ahead", "#08519c"),
        ),
    ),
    ("CAN steering (deg, left +)", (("can:steering_deg", "steering", "#d62728"),)),
)


def _lines(graph, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices of ``edges`` (indices) joined into one array, NaN between edges."""
    if len(edges) == 0:
        return np.zeros(0, np.float32), np.zeros(0, np.float32)
    off = graph.geom_offsets
    parts = [graph.geom_xy[off[e] : off[e + 1]] for e in edges]
    gap = np.full((1, 2), np.nan)
    xy = np.concatenate([p for part in parts for p in (part, gap)])
    return xy[:, 0].astype(np.float32), xy[:, 1].astype(np.float32)


def _clock(t_ms: np.ndarray) -> np.ndarray:
    """Epoch ms -> ``HH:MM:SS.s`` (UTC)."""
    dt = np.asarray(t_ms, np.float64).round().astype("datetime64[ms]")
    return np.array([str(v)[11:21] for v in dt], dtype=object)


def _fix_text(d: DriveData) -> np.ndarray:
    clock = _clock(d.fix_t)
    out = np.empty(len(clock), dtype=object)
    for i, c in enumerate(clock):
        if d.fix_edge[i] >= 0:
            out[i] = (
                f"{c} UTC<br>edge {d.fix_edge[i]}<br>dist {d.fix_dist[i]:.1f} m"
                f"<br>prob {d.fix_prob[i]:.3f}"
            )
        elif d.matched:
            out[i] = f"{c} UTC<br>unmatched"
        else:
            out[i] = f"{c} UTC<br>(drive not matched)"
    return out


def _breaks(d: DriveData) -> tuple[np.ndarray, np.ndarray]:
    """Fix indices where a new segment starts, and each break's hover text."""
    seg = d.fix_segment
    ok = np.flatnonzero(seg >= 0)
    if len(ok) < 2:
        return np.zeros(0, np.int64), np.zeros(0, dtype=object)
    change = ok[1:][seg[ok[1:]] != seg[ok[:-1]]]
    text = np.empty(len(change), dtype=object)
    reasons = d.fix_break_reason
    for k, i in enumerate(change):
        why = None
        if reasons is not None:
            # the reason sits on the first fix of the new segment (or the last of the old)
            prev = ok[np.searchsorted(ok, i) - 1]
            why = reasons[i] if reasons[i] is not None else reasons[prev]
        text[k] = f"segment break → segment {seg[i]}<br>" + (
            f"reason: {why}" if why else "reason: not recorded"
        )
    return change.astype(np.int64), text


def _extent(d: DriveData, margin_m: float) -> tuple[float, float, float, float]:
    """The drive's fixes' box grown by ``margin_m`` (the map's initial view)."""
    ok = np.isfinite(d.fix_x) & np.isfinite(d.fix_y)
    if not ok.any():
        return -margin_m, margin_m, -margin_m, margin_m
    x, y = d.fix_x[ok], d.fix_y[ok]
    return x.min() - margin_m, x.max() + margin_m, y.min() - margin_m, y.max() + margin_m


def map_figure(d: DriveData, graph, near: np.ndarray, margin_m: float = 50.0):
    """The map panel: nearby graph edges, the matched route, the fixes, breaks and the car.

    Parameters
    ----------
    d
        The drive.
    graph
        The road graph (projected coordinates).
    near
        Indices of the graph edges to draw (see :func:`~mapfeat.view.data.nearby_edges`).
    margin_m
        Space around the fixes in the initial view (m).

    Returns
    -------
    plotly.graph_objects.Figure
        Traces named as :data:`MAP_TRACES` (the page's script draws the car over it).
        Each route row is one line piece (NaN-separated), each fix one
        marker (matched in ``fixes``, unmatched in ``unmatched``).
    """
    import plotly.graph_objects as go

    fig = go.Figure()
    gx, gy = _lines(graph, near)
    fig.add_trace(
        go.Scatter(
            x=gx, y=gy, name="graph", mode="lines", hoverinfo="skip",
            line={"color": "#c8c8c8", "width": 1.5},
        )
    )  # fmt: skip
    r_idx = graph.edge_index(d.route[:, 2]) if len(d.route) else np.zeros(0, np.int64)
    rx, ry = _lines(graph, r_idx)
    off = graph.geom_offsets
    r_text = [
        f"route: edge {e} (segment {s}, #{q})"
        for (s, q, e), k in zip(d.route, r_idx, strict=True)
        for _ in range(int(off[k + 1] - off[k]) + 1)
    ]
    fig.add_trace(
        go.Scatter(
            x=rx, y=ry, name="matched route", mode="lines", text=r_text,
            hovertemplate="%{text}<extra></extra>",
            line={"color": "rgba(31,119,180,0.55)", "width": 5},
        )
    )  # fmt: skip
    text = _fix_text(d)
    m = d.fix_edge >= 0
    idx = np.arange(len(d.fix_t), dtype=np.int32)
    fig.add_trace(
        go.Scatter(
            x=d.fix_x[m].astype(np.float32), y=d.fix_y[m].astype(np.float32),
            name="GPS fix (colour: prob)", mode="markers", text=text[m], customdata=idx[m],
            hovertemplate="%{text}<extra></extra>",
            marker={
                "size": 6, "color": d.fix_prob[m].astype(np.float32), "cmin": 0, "cmax": 1,
                "colorscale": "Viridis", "colorbar": {"title": {"text": "prob"}, "len": 0.6, "thickness": 14},
                "line": {"width": 0},
            },
        )
    )  # fmt: skip
    fig.add_trace(
        go.Scatter(
            x=d.fix_x[~m].astype(np.float32), y=d.fix_y[~m].astype(np.float32),
            name="unmatched fix" if d.matched else "GPS fix (not matched)", mode="markers",
            text=text[~m], customdata=idx[~m], hovertemplate="%{text}<extra></extra>",
            marker={"size": 7, "symbol": "x", "color": "#d62728" if d.matched else "#555"},
        )
    )  # fmt: skip
    b, btext = _breaks(d)
    x0, x1, y0, y1 = _extent(d, margin_m)
    fig.add_trace(
        go.Scatter(
            x=d.fix_x[b].astype(np.float32), y=d.fix_y[b].astype(np.float32),
            name="segment break", mode="markers", text=btext, customdata=b.astype(np.int32),
            hovertemplate="%{text}<extra></extra>",
            marker={"size": 16, "symbol": "diamond-open", "color": "#ff7f0e",
                    "line": {"width": 2.5}},
        )
    )  # fmt: skip
    fig.update_layout(
        template="plotly_white",
        # fixed margins that hold the legend and colour bar: an auto-expanding margin
        # makes plotly draw the whole figure twice
        margin={"l": 55, "r": 90, "t": 30, "b": 75, "autoexpand": False},
        legend={"orientation": "h", "y": -0.1, "yanchor": "top"},
        xaxis={"title": {"text": "x (m)"}, "showgrid": False, "zeroline": False,
               "range": [float(x0), float(x1)]},
        yaxis={"title": {"text": "y (m)"}, "scaleanchor": "x", "scaleratio": 1,
               "showgrid": False, "zeroline": False, "range": [float(y0), float(y1)]},
        hovermode="closest",
        uirevision="map",
    )  # fmt: skip
    return fig


def time_figure(t0_ms: float, t1_ms: float):
    """The linked time panels (the 15 features, CAN speed and steering), shared time axis.

    Parameters
    ----------
    t0_ms, t1_ms
        The drive's time span (epoch ms): the initial time range; the cursor starts at
        ``t0_ms``.

    Returns
    -------
    plotly.graph_objects.Figure
        One subplot per :data:`TIME_PANELS` entry; every trace's ``meta.ref`` names its
        ``[x, y]`` series (the page's script draws the cursor line over it).
    """
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    n = len(TIME_PANELS)
    fig = make_subplots(
        rows=n,
        cols=1,
        shared_xaxes=True,
        vertical_spacing=0.035,
        subplot_titles=[title for title, _ in TIME_PANELS],
    )
    for row, (_, traces) in enumerate(TIME_PANELS, start=1):
        for ref, label, colour in traces:
            x = "can_t" if ref.startswith("can:") else "grid_t"
            shape = "hv" if ref == "f:turn_number" else "linear"
            fig.add_trace(
                go.Scatter(
                    x=[], y=[], name=label, mode="lines", meta={"ref": [x, ref]},
                    line={"color": colour, "width": 1.5, "shape": shape},
                    hovertemplate=f"{label}: %{{y:.4g}}<extra></extra>",
                    legendgroup=f"p{row}", showlegend=len(traces) > 1,
                ),
                row=row, col=1,
            )  # fmt: skip
    fig.update_xaxes(
        type="date", showspikes=True, spikemode="across", spikethickness=1,
        range=[t0_ms, t1_ms], autorange=False,
    )  # fmt: skip
    fig.update_layout(
        template="plotly_white",
        height=170 * n,
        margin={"l": 60, "r": 190, "t": 30, "b": 40, "autoexpand": False},
        hovermode="x",
        legend={"orientation": "v", "x": 1.01, "y": 1, "font": {"size": 11}},
        uirevision="time",
    )  # fmt: skip
    return fig
