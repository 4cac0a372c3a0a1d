"""Draw the convention figures of ``docs/features.md`` (run from the repository root).

    .venv/bin/python docs/img/make_feature_figures.py

Every number drawn is computed by ``mapfeat.extract.features_along_route`` on the
hand-built graph shown, so the figures cannot drift from the code.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import shapely  # noqa: E402
from pyproj import Transformer  # noqa: E402

from mapfeat.extract import ExtractConfig, build_route, features_along_route  # noqa: E402
from mapfeat.graph import RoadGraph  # noqa: E402

OUT = Path(__file__).resolve().parent
CRS = "+proj=tmerc +lat_0=47.37 +lon_0=8.54 +k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"


def graph(nodes: dict, roads: list) -> RoadGraph:
    inv = Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
    rows = []
    for i, (u, v, via) in enumerate(roads):
        pts = np.array([nodes[u], *via, nodes[v]], float)
        lon, lat = inv.transform(pts[:, 0], pts[:, 1])
        rows.append(
            {"edge_id": i + 1, "u": u, "v": v, "geometry": shapely.LineString(np.c_[lon, lat])}
        )
    ids = sorted(nodes)
    xy = np.array([nodes[n] for n in ids], float)
    lon, lat = inv.transform(xy[:, 0], xy[:, 1])
    ndf = pd.DataFrame({"node_id": ids, "lon": lon, "lat": lat})
    return RoadGraph.from_tables(pd.DataFrame(rows), ndf, meta={"projection": {"proj": CRS}})


def edge(g, u, v) -> int:
    return int(np.flatnonzero((g.node_id[g.edge_u] == u) & (g.node_id[g.edge_v] == v))[0])


def turn_figure() -> Path:
    """Five roads at a node; the car enters from the south."""
    angles = {1: -20, 2: 30, 3: 95, 4: 160, 5: 215}  # road directions (deg CCW from east)
    nodes = {0: (0.0, 0.0), 9: (0.0, -60.0)}
    for n, a in angles.items():
        nodes[n] = (60 * math.cos(math.radians(a)), 60 * math.sin(math.radians(a)))
    g = graph(nodes, [(9, 0, [])] + [(0, n, []) for n in angles])
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.4))
    for ax, take in zip(axes, (3, 2), strict=True):
        f = features_along_route(g, [edge(g, 9, 0), edge(g, 0, take)], np.array([30.0])).iloc[0]
        ax.plot([0, 0], [-60, 0], color="0.3", lw=6, solid_capstyle="round", zorder=1)
        ax.annotate(
            "",
            xy=(0, -8),
            xytext=(0, -45),
            arrowprops={"arrowstyle": "-|>", "lw": 2, "color": "tab:blue"},
        )
        ax.text(3, -50, "entry road\n(car drives north)", color="tab:blue", fontsize=9)
        # order of the roads counter-clockwise from the entry road (pointing back south)
        order = sorted(angles, key=lambda n: (angles[n] - (-90)) % 360)
        for k, n in enumerate(order, start=1):
            a = math.radians(angles[n])
            x, y = 60 * math.cos(a), 60 * math.sin(a)
            taken = n == take
            ax.plot(
                [0, x],
                [0, y],
                color="tab:red" if taken else "0.3",
                lw=6 if taken else 4,
                solid_capstyle="round",
                zorder=1,
            )
            rel = ((angles[n] - 90 + 180) % 360) - 180
            ax.text(
                1.2 * x,
                1.2 * y,
                f"{k}\n{rel:+.0f}°",
                ha="center",
                va="center",
                fontsize=10,
                color="tab:red" if taken else "k",
                fontweight="bold" if taken else "normal",
            )
        arc = np.radians(np.linspace(-90, 270, 200))
        ax.plot(14 * np.cos(arc), 14 * np.sin(arc), color="tab:green", lw=1)
        ax.annotate(
            "",
            xy=(14 * math.cos(math.radians(-60)), 14 * math.sin(math.radians(-60))),
            xytext=(14 * math.cos(math.radians(-75)), 14 * math.sin(math.radians(-75))),
            arrowprops={"arrowstyle": "-|>", "color": "tab:green"},
        )
        others = ", ".join(f"{v:+.0f}" for v in f["other_roads_heading_deg"])
        ax.set_title(
            f"turn_number = {f['turn_number']}, our_road_heading_deg = {f['our_road_heading_deg']:+.0f}\n"
            f"other_roads_heading_deg = [{others}]",
            fontsize=10,
        )
        ax.set_aspect("equal")
        ax.set_xlim(-85, 85)
        ax.set_ylim(-65, 85)
        ax.axis("off")
    fig.suptitle(
        "Roads are numbered counter-clockwise from the entry road (1 = right-most); "
        "headings relative to the entry heading, left positive",
        fontsize=10,
    )
    path = OUT / "turn_number.png"
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def heading_figure() -> Path:
    """A left bend: future headings 1..50 m ahead of the car."""
    r = 60.0
    t = np.radians(np.arange(-90, 1, 3))
    bend = list(zip(r * np.cos(t), r + r * np.sin(t), strict=True))  # centre (0, r)
    nodes = {0: (-40.0, 0.0), 1: (r, r + 40.0)}
    g = graph(nodes, [(0, 1, [(0.0, 0.0), *bend[1:]])])
    R = build_route(g, [edge(g, 0, 1)])
    s0 = 40.0  # where the bend starts
    f = features_along_route(g, R.edges, np.array([s0]), route=R).iloc[0]
    fig, ax = plt.subplots(figsize=(7, 6))
    ax.plot(R.xy[:, 0], R.xy[:, 1], color="0.3", lw=5, solid_capstyle="round")
    x0, y0 = R.point_at(np.array([s0]))
    chord = ExtractConfig().heading_chord_m
    h0 = R.heading_at(np.array([s0]), chord)[0]
    ax.plot(x0, y0, "o", color="tab:blue", ms=9)
    ax.annotate(
        "",
        xy=(x0[0] + 18 * math.cos(h0), y0[0] + 18 * math.sin(h0)),
        xytext=(x0[0], y0[0]),
        arrowprops={"arrowstyle": "-|>", "lw": 2, "color": "tab:blue"},
    )
    ax.text(x0[0] - 30, y0[0] + 6, "car at s", color="tab:blue")
    for x in (1, 5, 10, 20, 50):
        px, py = R.point_at(np.array([s0 + x]))
        hx = R.heading_at(np.array([s0 + x]), chord)[0]
        ax.plot(px, py, "o", color="tab:red", ms=4)
        ax.annotate(
            "",
            xy=(px[0] + 10 * math.cos(hx), py[0] + 10 * math.sin(hx)),
            xytext=(px[0], py[0]),
            arrowprops={"arrowstyle": "-|>", "color": "tab:red"},
        )
        if x >= 10:
            ox, oy = 9 * math.sin(hx), -9 * math.cos(hx)  # to the right of the route
            ax.text(
                px[0] + ox,
                py[0] + oy,
                f"{x} m: {f[f'future_heading_{x}m_deg']:+.1f}°",
                fontsize=9,
                color="tab:red",
                ha="left",
                va="top",
            )
    table = "\n".join(
        f"future_heading_{x}m_deg = {f[f'future_heading_{x}m_deg']:+5.1f}"
        for x in (1, 5, 10, 20, 50)
    )
    ax.text(-40, 95, table, fontsize=9, family="monospace", va="top")
    ax.set_title(
        "future_heading_Xm_deg: heading of the route X m ahead minus the heading at s\n"
        f"(left positive; road heading over a {chord:g} m chord; a left bend of radius 60 m)",
        fontsize=10,
    )
    ax.set_aspect("equal")
    ax.axis("off")
    path = OUT / "future_heading.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


if __name__ == "__main__":
    for p in (turn_figure(), heading_figure()):
        print(p)
