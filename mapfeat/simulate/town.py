"""The synthetic town: an in-memory OSM-like road network, written as OSM XML.

Layout (metres east/north, before centring on the origin): an irregular 8 x 7 grid of
streets (block sides 75-150 m, two diagonal streets, a roundabout, a few missing
segments, two one-way streets) with Tempo-30 residential streets and 50 km/h main
streets; traffic signals where main streets cross; give-way signs on every minor approach
to a main street and on the roundabout entries; marked (zebra) crossings mid-block. Three
rural roads at 80 km/h (two secondary, one primary) with winding sections of radius
about 40-70 m lead to a dual-carriageway motorway (120 km/h, ``lanes=2``) with a diamond
interchange (four ``motorway_link`` ramps, the crossing road on a bridge); the motorway
ends at both terminals in a rural road.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from xml.sax.saxutils import quoteattr

import numpy as np

from mapfeat.simulate.config import SimConfig
from mapfeat.simulate.geometry import LocalProjection, bezier, road_polyline

__all__ = ["Town", "Way", "LightPlan", "build_town", "write_osm", "ROAD_WIDTH_M"]

NODE_ID0 = 100_001
WAY_ID0 = 500_001

#: Paved width (m) by highway class, used by the renderer and for stop-line positions.
ROAD_WIDTH_M = {
    "residential": 6.0,
    "tertiary": 7.0,
    "secondary": 7.5,
    "primary": 8.0,
    "motorway": 9.0,
    "motorway_link": 5.0,
}

_STREET_NAMES = [
    "Lindenstrasse", "Ahornweg", "Bahnhofstrasse", "Seestrasse", "Kirchgasse",
    "Zürichbergstrasse", "Mühlebachstrasse", "Dufourstrasse", "Florastrasse", "Gartenstrasse",
    "Feldeggstrasse", "Hegibachstrasse", "Freiestrasse", "Asylstrasse", "Minervastrasse",
    "Kreuzstrasse", "Forchstrasse", "Klosbachstrasse", "Eidmattstrasse", "Wildbachstrasse",
]  # fmt: skip


@dataclass(frozen=True)
class Way:
    """One OSM way: ``nodes`` (OSM ids in drawn order) and its ``tags``."""

    id: int
    nodes: tuple[int, ...]
    tags: dict[str, str]

    @property
    def highway(self) -> str:
        return self.tags["highway"]

    @property
    def maxspeed(self) -> float:
        return float(self.tags["maxspeed"])

    @property
    def direction(self) -> int:
        """+1 one-way along the drawn order, -1 one-way against it, 0 two-way."""
        ow = self.tags.get("oneway")
        if ow == "yes" or self.tags.get("junction") == "roundabout":
            return 1
        if ow == "-1":
            return -1
        return 0

    @property
    def lanes_per_direction(self) -> int:
        return 2 if self.highway == "motorway" else 1


@dataclass(frozen=True)
class LightPlan:
    """Fixed-time plans of every traffic-signal node.

    Two signal groups per node: group 0 serves approaches heading within 45 degrees of
    east or west, group 1 north or south. With cycle ``C`` and phase origin ``t0`` (epoch
    s), at ``phase = (t - t0) mod C`` group g is green in
    ``[green_start, green_start + green)``, amber for the next ``amber`` seconds and red
    otherwise.
    """

    node_id: np.ndarray  # int64[K]
    cycle_s: np.ndarray  # float64[K]
    t0: np.ndarray  # float64[K] epoch s of phase 0
    green_start_s: np.ndarray  # float64[K, 2]
    green_s: np.ndarray  # float64[K, 2]
    amber_s: float = 3.0

    def state(self, k: np.ndarray, group: np.ndarray, t: np.ndarray) -> np.ndarray:
        """0 green, 1 amber, 2 red for light index ``k``, ``group`` at epoch ``t``."""
        k = np.asarray(k)
        group = np.asarray(group)
        ph = np.mod(np.asarray(t, float) - self.t0[k], self.cycle_s[k])
        rel = np.mod(ph - self.green_start_s[k, group], self.cycle_s[k])
        g = self.green_s[k, group]
        return np.where(rel < g, 0, np.where(rel < g + self.amber_s, 1, 2))

    def table(self) -> dict[str, np.ndarray]:
        """Columns of ``lights.parquet``: one row per node and signal group."""
        K = len(self.node_id)
        return {
            "node_id": np.repeat(self.node_id, 2),
            "group": np.tile(np.array([0, 1], np.int8), K),
            "approach": np.tile(np.array(["east-west", "north-south"], object), K),
            "cycle_s": np.repeat(self.cycle_s, 2),
            "t0_epoch_s": np.repeat(self.t0, 2),
            "green_start_s": self.green_start_s.reshape(-1),
            "green_s": self.green_s.reshape(-1),
            "amber_s": np.full(2 * K, self.amber_s),
        }


@dataclass
class Town:
    """The road network, in memory.

    Attributes
    ----------
    proj
        Local projection (metres) used to place the nodes.
    node_ids, xy, lonlat
        int64[N], float64[N, 2] (m), float64[N, 2] (deg); ``lonlat`` is what
        ``town.osm`` holds (rounded to 1e-7 deg) and ``xy`` is recomputed from it.
    node_tags
        Tags of the tagged nodes, by OSM id.
    ways
        The ways in file order.
    lights
        Signal plans of the ``highway=traffic_signals`` nodes.
    give_way
        ``{give_way node: junction node}``: the sign applies when driving towards it.
    anchors
        Node ids by area (``town``, ``roundabout``, ``rural_a``, ``rural_b``,
        ``rural_c``, ``motorway``, ``link``): places the drives are routed to.
    """

    proj: LocalProjection
    node_ids: np.ndarray
    xy: np.ndarray
    lonlat: np.ndarray
    node_tags: dict[int, dict[str, str]]
    ways: list[Way]
    lights: LightPlan
    give_way: dict[int, int]
    anchors: dict[str, list[int]]
    index: dict[int, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.index = {int(n): i for i, n in enumerate(self.node_ids)}

    def pos(self, node_ids) -> np.ndarray:
        """xy (m) of OSM node ids, shape (n, 2)."""
        return self.xy[[self.index[int(n)] for n in node_ids]]

    def directed_segments(self) -> list[tuple[int, int, int]]:
        """Every drivable (from node, to node, way index), in file order."""
        out = []
        for wi, w in enumerate(self.ways):
            nd = w.nodes
            for a, b in zip(nd[:-1], nd[1:], strict=True):
                if w.direction >= 0:
                    out.append((a, b, wi))
                if w.direction <= 0:
                    out.append((b, a, wi))
        return out


class _Builder:
    """Accumulates nodes and ways with sequential ids."""

    def __init__(self) -> None:
        self.xy: list[tuple[float, float]] = []
        self.tags: dict[int, dict[str, str]] = {}
        self.ways: list[tuple[list[int], dict[str, str]]] = []

    def node(self, p, tags: dict[str, str] | None = None) -> int:
        nid = NODE_ID0 + len(self.xy)
        self.xy.append((float(p[0]), float(p[1])))
        if tags:
            self.tags[nid] = dict(tags)
        return nid

    def nodes(self, pts) -> list[int]:
        return [self.node(p) for p in pts]

    def way(self, nodes: list[int], tags: dict[str, str]) -> None:
        assert len(nodes) >= 2 and len(set(nodes)) >= 2
        self.ways.append((list(nodes), dict(tags)))

    def p(self, nid: int) -> np.ndarray:
        return np.asarray(self.xy[nid - NODE_ID0])


def _street_tags(kind: str, name: str) -> dict[str, str]:
    if kind == "residential":
        return {
            "highway": "residential",
            "maxspeed": "30",
            "zone:maxspeed": "CH:30",
            "name": name,
        }
    return {"highway": kind, "maxspeed": "50", "name": name}


def build_town(config: SimConfig) -> Town:
    """Generate the town of ``config.seed`` (same seed, same town).

    Parameters
    ----------
    config
        The run's configuration (seed and origin are used).

    Returns
    -------
    Town
        The road network with signal plans and routing anchors.
    """
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, 1]))
    B = _Builder()
    nc, nr = 8, 7
    xs = np.r_[0.0, np.cumsum(rng.uniform(75, 150, nc - 1))]
    ys = np.r_[0.0, np.cumsum(rng.uniform(70, 135, nr - 1))]
    major_cols, major_rows = {2, 5}, {2, 4}
    rb_key = (1, 4)  # the roundabout replaces this grid node
    grid: dict[tuple[int, int], int] = {}
    gxy = {}
    for i in range(nc):
        for j in range(nr):
            jit = rng.normal(0.0, 3.0, 2) if 0 < i < nc - 1 and 0 < j < nr - 1 else (0, 0)
            gxy[(i, j)] = np.array([xs[i] + jit[0], ys[j] + jit[1]])
    signals = {(i, j) for i in major_cols for j in major_rows}
    for key, p in gxy.items():
        if key == rb_key:
            continue
        grid[key] = B.node(p, {"highway": "traffic_signals"} if key in signals else None)

    # Streets as sequences of grid keys, with a class and a name.
    names = iter(rng.permutation(_STREET_NAMES))
    streets: list[tuple[list[tuple[int, int]], str, str, int]] = []  # keys, class, name, dir
    oneway_streets = {("row", 1): 1, ("col", 4): -1}
    for j in range(nr):
        kind = "secondary" if j in major_rows else "residential"
        streets.append(
            ([(i, j) for i in range(nc)], kind, str(next(names)), oneway_streets.get(("row", j), 0))
        )
    for i in range(nc):
        kind = "tertiary" if i in major_cols else "residential"
        streets.append(
            ([(i, j) for j in range(nr)], kind, str(next(names)), oneway_streets.get(("col", i), 0))
        )
    diag1 = [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5)]
    diag2 = [(7, 1), (6, 2), (5, 3), (4, 4)]
    streets.append((diag1, "residential", str(next(names)), 0))
    streets.append((diag2, "residential", str(next(names)), 0))
    major_nodes = {k for s in streets if s[1] != "residential" for k in s[0]}

    # Drop a few residential two-way segments (irregular blocks), keeping every node of
    # degree >= 2 and away from signals, the roundabout and the diagonals.
    protected = signals | {rb_key} | set(diag1) | set(diag2)
    removed: set[frozenset] = set()
    deg: dict[tuple[int, int], int] = {}
    for keys, _, _, _ in streets:
        for a, b in zip(keys[:-1], keys[1:], strict=True):
            deg[a] = deg.get(a, 0) + 1
            deg[b] = deg.get(b, 0) + 1
    cand = [
        (a, b)
        for keys, kind, _, d in streets[: nr + nc]
        if kind == "residential" and d == 0
        for a, b in zip(keys[:-1], keys[1:], strict=True)
        if a not in protected and b not in protected
    ]
    for idx in rng.permutation(len(cand))[:6]:
        a, b = cand[idx]
        if deg[a] > 2 and deg[b] > 2:
            removed.add(frozenset((a, b)))
            deg[a] -= 1
            deg[b] -= 1

    # Roundabout ring (counter-clockwise), arms attach at the angle of each neighbour.
    c = gxy[rb_key]
    R_ring = 14.0
    arms = {}
    for nb in [(0, 4), (2, 4), (1, 3), (1, 5)]:
        d = gxy[nb] - c
        arms[nb] = float(np.arctan2(d[1], d[0]) % (2 * np.pi))

    def circ(a: float, b: float) -> float:
        d = abs(a - b) % (2 * np.pi)
        return min(d, 2 * np.pi - d)

    fill = [
        float(a)
        for a in np.arange(0, 2 * np.pi, np.pi / 6)
        if min(circ(a, b) for b in arms.values()) > 0.25
    ]
    angs = sorted(list(arms.values()) + fill)
    ring_ids = {a: B.node(c + R_ring * np.array([np.cos(a), np.sin(a)])) for a in angs}
    ring = [ring_ids[a] for a in angs]
    B.way(ring + [ring[0]], {"highway": "secondary", "junction": "roundabout", "maxspeed": "50"})
    arm_node = {nb: ring_ids[a] for nb, a in arms.items()}

    give_way: dict[int, int] = {}

    def approach_sign(seg_nodes: list[int], toward_end: bool, junction: int, way_dir_fwd: bool):
        """Insert a give-way node 7 m before ``junction`` on a segment."""
        a, b = (seg_nodes[-2], seg_nodes[-1]) if toward_end else (seg_nodes[1], seg_nodes[0])
        pa, pb = B.p(a), B.p(b)
        L = np.hypot(*(pb - pa))
        if L < 20:
            return None
        p = pb + (pa - pb) * (7.0 / L)
        gid = B.node(
            p, {"highway": "give_way", "direction": "forward" if way_dir_fwd else "backward"}
        )
        give_way[gid] = junction
        return gid

    town_nodes: list[int] = []
    for keys, kind, name, dirn in streets:
        tags = _street_tags(kind, name)
        if dirn == 1:
            tags["oneway"] = "yes"
        elif dirn == -1:
            tags["oneway"] = "-1"
        runs: list[list[tuple[int, int]]] = [[keys[0]]]
        for a, b in zip(keys[:-1], keys[1:], strict=True):
            if frozenset((a, b)) in removed:
                runs.append([b])
            else:
                runs[-1].append(b)
        for run in runs:
            if len(run) < 2:
                continue
            # split at the roundabout: the arms end/start on the ring
            pieces: list[list] = [run]
            if rb_key in run:
                p = run.index(rb_key)
                pieces = []
                if p > 0:
                    pieces.append(run[:p] + [("ring", run[p - 1])])
                if p < len(run) - 1:
                    pieces.append([("ring", run[p + 1])] + run[p + 1 :])
            for piece in pieces:
                if len(piece) < 2:
                    continue
                ids = []
                for k in piece:
                    ids.append(arm_node[k[1]] if isinstance(k[0], str) else grid[k])
                nodes = _segments_with_details(
                    B, ids, piece, kind, dirn, major_nodes, signals, rng, approach_sign
                )
                # split long ways in two, as mappers often do
                if len(piece) >= 5 and rng.random() < 0.5:
                    cut = nodes.index(ids[len(ids) // 2])
                    B.way(nodes[: cut + 1], tags)
                    B.way(nodes[cut:], tags)
                else:
                    B.way(nodes, tags)
                town_nodes.extend(n for n in nodes if n not in arm_node.values())

    # ---------------- rural roads, motorway, interchange ----------------
    W = xs[-1]
    y2 = ys[2]
    Xm = W + 1100.0
    y_s = y2 - 900.0
    y_n = y2 + 900.0
    wind_a = (240.0, 44.0)  # wavelength ~240 m, amplitude 44 m: radius ~ 65 m
    a_pts = road_polyline(
        np.array([[W, y2], [W + 150, y2], [W + 850, y2], [Xm - 60, y2]]),
        150.0,
        {1: wind_a},
    )
    a_ids = [grid[(nc - 1, 2)]] + B.nodes(a_pts[1:])
    jw = a_ids[-1]
    B.way(a_ids, {"highway": "secondary", "maxspeed": "80", "name": "Landstrasse"})
    je = B.node((Xm + 60, y2))
    B.way(
        [jw, je],
        {
            "highway": "secondary",
            "maxspeed": "80",
            "name": "Landstrasse",
            "bridge": "yes",
            "layer": "1",
        },
    )
    t_s = B.node((Xm, y_s))
    t_n = B.node((Xm, y_n))

    def carriageway(x, y_from, y_to):
        ys_ = np.arange(y_from, y_to, 100.0 if y_to > y_from else -100.0)[1:]
        return [np.array([x, y]) for y in ys_]

    nb_pts = carriageway(Xm + 8, y_s + 20, y_n - 20)
    sb_pts = carriageway(Xm - 8, y_n - 20, y_s + 20)

    # ramp nodes: diverge/merge 350 m either side of the interchange
    def ins(pts, y, x):
        pts = [p for p in pts if abs(p[1] - y) > 30]
        pts.append(np.array([x, y]))
        return pts

    nb_pts = ins(ins(nb_pts, y2 - 350, Xm + 8), y2 + 350, Xm + 8)
    nb_pts.sort(key=lambda p: p[1])
    sb_pts = ins(ins(sb_pts, y2 + 350, Xm - 8), y2 - 350, Xm - 8)
    sb_pts.sort(key=lambda p: -p[1])
    nb_ids = B.nodes(nb_pts)
    sb_ids = B.nodes(sb_pts)
    mw_tags = {
        "highway": "motorway",
        "oneway": "yes",
        "maxspeed": "120",
        "lanes": "2",
        "ref": "A99",
    }
    B.way([t_s] + nb_ids + [t_n], mw_tags)
    B.way([t_n] + sb_ids + [t_s], mw_tags)
    nb_div = nb_ids[[i for i, p in enumerate(nb_pts) if abs(p[1] - (y2 - 350)) < 1][0]]
    nb_mrg = nb_ids[[i for i, p in enumerate(nb_pts) if abs(p[1] - (y2 + 350)) < 1][0]]
    sb_div = sb_ids[[i for i, p in enumerate(sb_pts) if abs(p[1] - (y2 + 350)) < 1][0]]
    sb_mrg = sb_ids[[i for i, p in enumerate(sb_pts) if abs(p[1] - (y2 - 350)) < 1][0]]
    north, south = np.array([0.0, 1.0]), np.array([0.0, -1.0])
    link_tags = {"highway": "motorway_link", "oneway": "yes", "maxspeed": "80"}
    link_nodes: list[int] = []
    for frm, to, tan in [
        (nb_div, je, north),
        (je, nb_mrg, north),
        (sb_div, jw, south),
        (jw, sb_mrg, south),
    ]:
        pts = bezier(B.p(frm), tan, B.p(to), tan, 30.0)
        mid = B.nodes(pts[1:-1])
        link_nodes += mid
        B.way([frm] + mid + [to], link_tags)

    x5, x2 = xs[5], xs[2]
    c_pts = road_polyline(
        np.array(
            [
                [x5, ys[0]],
                [x5, ys[0] - 300],
                [x5 + 150, y_s - 150],
                [Xm - 350, y_s - 400],
                [Xm, y_s - 400],
                [Xm, y_s],
            ]
        ),
        150.0,
        {2: (240.0, 40.0)},
    )
    c_ids = [grid[(5, 0)]] + B.nodes(c_pts[1:-1]) + [t_s]
    B.way(c_ids, {"highway": "primary", "maxspeed": "80", "name": "Hauptstrasse"})
    top = ys[-1]
    b_pts = road_polyline(
        np.array(
            [
                [x2, top],
                [x2, top + 300],
                [x2 + 400, y_n + 150],
                [Xm - 350, y_n + 400],
                [Xm, y_n + 400],
                [Xm, y_n],
            ]
        ),
        150.0,
        {2: (240.0, 40.0)},
    )
    b_ids = [grid[(2, nr - 1)]] + B.nodes(b_pts[1:-1]) + [t_n]
    B.way(b_ids, {"highway": "secondary", "maxspeed": "80", "name": "Bergstrasse"})

    # ---------------- finish: centre, project, round, signal plans ----------------
    xy = np.asarray(B.xy)
    centre = np.array([W / 2, ys[-1] / 2])
    proj = LocalProjection(config.origin_lat, config.origin_lon)
    lon, lat = proj.to_lonlat(xy[:, 0] - centre[0], xy[:, 1] - centre[1])
    lonlat = np.round(np.column_stack([lon, lat]), 7)
    x, y = proj.to_xy(lonlat[:, 0], lonlat[:, 1])
    node_ids = np.arange(NODE_ID0, NODE_ID0 + len(xy), dtype=np.int64)
    ways = [Way(WAY_ID0 + k, tuple(nd), tg) for k, (nd, tg) in enumerate(B.ways)]
    sig = np.array(sorted(n for n, t in B.tags.items() if t.get("highway") == "traffic_signals"))
    K = len(sig)
    cycle = np.round(rng.uniform(60, 90, K))
    g0 = np.round(rng.uniform(0.4, 0.6, K) * (cycle - 10))
    lights = LightPlan(
        node_id=sig.astype(np.int64),
        cycle_s=cycle,
        t0=config.start_epoch_s + np.round(rng.uniform(0, 1, K) * cycle),
        green_start_s=np.column_stack([np.zeros(K), g0 + 5]),
        green_s=np.column_stack([g0, cycle - g0 - 10]),
    )

    def mid_nodes(ids, frac=(0.25, 0.75)):
        n = len(ids)
        return [int(v) for v in ids[int(n * frac[0]) : int(n * frac[1])]]

    anchors = {
        "town": sorted(set(town_nodes)),
        "roundabout": ring,
        "rural_a": mid_nodes(a_ids, (0.35, 0.7)),
        "rural_b": mid_nodes(b_ids, (0.4, 0.7)),
        "rural_c": mid_nodes(c_ids, (0.4, 0.7)),
        "motorway": mid_nodes(nb_ids, (0.1, 0.3)) + mid_nodes(sb_ids, (0.1, 0.3)),
        "link": link_nodes,
    }
    return Town(
        proj=proj,
        node_ids=node_ids,
        xy=np.column_stack([x, y]),
        lonlat=lonlat,
        node_tags=B.tags,
        ways=ways,
        lights=lights,
        give_way=give_way,
        anchors=anchors,
    )


def _segments_with_details(B, ids, keys, kind, dirn, major_nodes, signals, rng, approach_sign):
    """Node list of one way through grid nodes ``ids``: crossings and give-way signs added."""
    out = [ids[0]]
    minor = kind == "residential"
    for k in range(len(ids) - 1):
        a, b = ids[k], ids[k + 1]
        ka, kb = keys[k], keys[k + 1]
        pa, pb = B.p(a), B.p(b)
        L = float(np.hypot(*(pb - pa)))
        seg = [a]
        # give-way at the start of the segment (traffic driving b -> a)
        start_gw = None
        end_gw = None
        a_ring = isinstance(ka[0], str)
        b_ring = isinstance(kb[0], str)
        if dirn <= 0 and (a_ring or (minor and ka in major_nodes and ka not in signals)):
            start_gw = approach_sign([a, b], False, a, False)
        if dirn >= 0 and (b_ring or (minor and kb in major_nodes and kb not in signals)):
            end_gw = approach_sign([a, b], True, b, True)
        if start_gw is not None:
            seg.append(start_gw)
        if L > 45 and rng.random() < (0.3 if minor else 0.5):
            f = rng.uniform(0.35, 0.65)
            cr = rng.random()
            tags = {"highway": "crossing"}
            if cr < 0.7:
                tags |= {"crossing": "marked", "crossing_ref": "zebra"}
            else:
                tags |= {"crossing": "zebra"}
            seg.append(B.node(pa + f * (pb - pa), tags))
        if end_gw is not None:
            seg.append(end_gw)
        out.extend(seg[1:] + [b])
    return out


def _fmt(v: float) -> str:
    return f"{v:.7f}"


def write_osm(town: Town, path: str | os.PathLike[str]) -> None:
    """Write ``town`` as OSM XML (API 0.6) to ``path``.

    Parameters
    ----------
    town
        The network.
    path
        Destination file (overwritten).
    """
    lon, lat = town.lonlat[:, 0], town.lonlat[:, 1]
    lines = [
        "<?xml version='1.0' encoding='UTF-8'?>",
        '<osm version="0.6" generator="mapfeat simulate" '
        'copyright="synthetic town, no OpenStreetMap data">',
        f'  <bounds minlat="{_fmt(lat.min())}" minlon="{_fmt(lon.min())}" '
        f'maxlat="{_fmt(lat.max())}" maxlon="{_fmt(lon.max())}"/>',
    ]
    for i, nid in enumerate(town.node_ids):
        head = f'  <node id="{nid}" version="1" lat="{_fmt(lat[i])}" lon="{_fmt(lon[i])}"'
        tags = town.node_tags.get(int(nid))
        if not tags:
            lines.append(head + "/>")
            continue
        lines.append(head + ">")
        lines += [f"    <tag k={quoteattr(k)} v={quoteattr(v)}/>" for k, v in tags.items()]
        lines.append("  </node>")
    for w in town.ways:
        lines.append(f'  <way id="{w.id}" version="1">')
        lines += [f'    <nd ref="{n}"/>' for n in w.nodes]
        lines += [f"    <tag k={quoteattr(k)} v={quoteattr(v)}/>" for k, v in w.tags.items()]
        lines.append("  </way>")
    lines.append("</osm>")
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write("\n".join(lines) + "\n")
