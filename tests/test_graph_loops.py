"""Closed ways and loops end to end (OSM XML -> graph -> matcher), and bad OSM input.

A closed way (a test track, a roundabout drawn as one way) used to become one edge from a
node to itself: a car driving three laps was matched onto it once, with fixes hundreds of
metres from their snapped points. The graph build now cuts such roads, so every edge
joins two distinct nodes; these tests drive laps on hand-made loops with fixes placed on
the circle (the truth) plus 2 m of noise and check every fix and the laps of the route.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mapfeat.cli import main
from mapfeat.errors import EmptyGraphError, OSMFileError
from mapfeat.graph import GraphConfig, RoadGraph, build_graph, import_edges
from mapfeat.match import match_trace

QUIET = GraphConfig(progress=False)
LAT0, LON0 = 47.0, 8.0
M_LAT = 111_194.93  # metres per degree of latitude (sphere of the mean radius: ample here)
M_LON = M_LAT * math.cos(math.radians(LAT0))
R = 150.0  # loop radius, m
NV = 24  # vertices of the loop way


def lonlat(x, y):
    """Local metres east/north of (8.0 E, 47.0 N) -> lon, lat."""
    return LON0 + np.asarray(x) / M_LON, LAT0 + np.asarray(y) / M_LAT


def circle_nodes(first_id: int = 1) -> dict[int, tuple[float, float]]:
    """The loop's nodes counter-clockwise from east: ``{id: (lon, lat)}``."""
    a = 2 * np.pi * np.arange(NV) / NV
    lon, lat = lonlat(R * np.cos(a), R * np.sin(a))
    return {first_id + i: (float(lon[i]), float(lat[i])) for i in range(NV)}


def osm_xml(nodes: dict[int, tuple], ways: list[tuple[int, list[int], dict]]) -> str:
    """OSM XML as JOSM/Overpass write it: nodes with lat/lon, ways with nd refs and tags."""
    out = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6" generator="test">']
    for nid, (lon, lat) in nodes.items():
        out.append(f'  <node id="{nid}" version="1" lat="{lat:.7f}" lon="{lon:.7f}"/>')
    for wid, refs, tags in ways:
        out.append(f'  <way id="{wid}" version="1">')
        out += [f'    <nd ref="{r}"/>' for r in refs]
        out += [f'    <tag k="{k}" v="{v}"/>' for k, v in tags.items()]
        out.append("  </way>")
    out.append("</osm>")
    return "\n".join(out) + "\n"


def loop_graph(tmp_path: Path, oneway: bool) -> RoadGraph:
    """One closed way 1-2-...-24-1 (a test track), nothing else."""
    nodes = circle_nodes()
    tags = {"highway": "residential", "name": "Ring"}
    if oneway:
        tags["oneway"] = "yes"
    p = tmp_path / f"ring_{oneway}.osm"
    p.write_text(osm_xml(nodes, [(10, [*nodes, 1], tags)]))
    return build_graph(p, QUIET)


def drive_laps(laps: float, n_fixes: int, start_deg: float = 0.0, seed: int = 0):
    """Fixes driving counter-clockwise (the way's direction) round the loop.

    Returns the trace (``ts``, ``lat``, ``lon``) and the true positions in metres.
    """
    rng = np.random.default_rng(seed)
    a = np.radians(start_deg) + np.linspace(0.0, 2 * np.pi * laps, n_fixes, endpoint=False)
    tx, ty = R * np.cos(a), R * np.sin(a)
    lon, lat = lonlat(tx + rng.normal(0, 2.0, a.size), ty + rng.normal(0, 2.0, a.size))
    speed = 12.0  # m/s
    t = np.arange(a.size) * (2 * np.pi * R * laps / a.size) / speed
    ts = pd.Timestamp("2024-05-01 08:00", tz="UTC") + pd.to_timedelta(t, unit="s")
    return pd.DataFrame({"ts": ts, "lat": lat, "lon": lon}), tx, ty


def check_laps(g: RoadGraph, trace, tx, ty, laps: float, tol: float = 8.0):
    res = match_trace(g, trace)
    m = res.matched
    assert m["edge_id"].notna().all()
    sx, sy = g.to_xy(m["snap_lon"].to_numpy(), m["snap_lat"].to_numpy())
    txy = g.to_xy(*lonlat(tx, ty))
    err = np.hypot(sx - txy[0], sy - txy[1])
    assert err.max() < tol, f"worst fix {err.max():.1f} m from its true position"
    # the route is a chain of edges and drives the laps: its length is the distance
    # driven plus at most the unfinished parts of its first and last edge
    route = g.edge_index(res.route["edge_id"].to_numpy())
    assert (g.edge_v[route[:-1]] == g.edge_u[route[1:]]).all()
    driven = laps * 2 * np.pi * R
    total = g.edge_len_xy[route].sum()
    longest = g.edge_len_xy.max()
    assert driven - 1.0 <= total <= driven + 2 * longest + 1.0
    return res


def assert_simple(g: RoadGraph) -> None:
    """Every edge joins two distinct nodes; only twins share their two end nodes."""
    assert not np.any(g.edge_u == g.edge_v)
    a = np.minimum(g.edge_u, g.edge_v)
    b = np.maximum(g.edge_u, g.edge_v)
    canon = (g.edge_reverse < 0) | (np.arange(g.n_edges) < g.edge_reverse)
    pairs = list(zip(a[canon].tolist(), b[canon].tolist(), strict=True))
    assert len(pairs) == len(set(pairs))


def test_closed_way_is_cut_into_three_edges(tmp_path):
    g = loop_graph(tmp_path, oneway=True)
    assert g.n_edges == 3 and g.n_nodes == 3
    assert_simple(g)
    # cut at the vertices a third and two thirds round: nodes 1, 9 and 17 of 24
    assert sorted(g.node_id.tolist()) == [1, 9, 17]
    # the 24-gon's perimeter (the lon/lat scale above is spherical: 0.5 % slack)
    assert g.edge_len_xy.sum() == pytest.approx(NV * 2 * R * math.sin(math.pi / NV), rel=5e-3)
    assert g.meta["counts"]["loops_split"] == 1
    g2 = loop_graph(tmp_path, oneway=False)
    assert g2.n_edges == 6 and (g2.edge_reverse >= 0).all()
    assert_simple(g2)


@pytest.mark.parametrize("oneway", [False, True])
def test_three_laps_are_matched_as_three_laps(tmp_path, oneway):
    g = loop_graph(tmp_path, oneway)
    trace, tx, ty = drive_laps(3, 210, start_deg=10.0)
    res = check_laps(g, trace, tx, ty, 3)
    # every piece of the loop is driven three times
    counts = res.route["edge_id"].value_counts()
    assert (counts >= 3).sum() == 3


def test_one_lap_of_a_oneway_loop_does_not_freeze(tmp_path):
    # 30 fixes, starting mid-edge: the last fixes must keep moving to the end of the lap
    g = loop_graph(tmp_path, oneway=True)
    trace, tx, ty = drive_laps(1, 30, start_deg=100.0, seed=3)
    res = check_laps(g, trace, tx, ty, 1)
    off = res.matched["offset_m"].to_numpy()
    same = (res.matched["edge_id"].to_numpy()[1:] == res.matched["edge_id"].to_numpy()[:-1]) & (
        np.abs(np.diff(off)) < 1.0
    )
    assert not same.any()


def test_loop_of_two_oneway_ways_between_the_same_nodes(tmp_path):
    # north half 1 -> 13 and south half 13 -> 1 as two one-way ways: the second is not a
    # U-turn on the first, so both are driven round three times
    nodes = circle_nodes()
    one = {"highway": "residential", "oneway": "yes"}
    ways = [(20, list(range(1, 14)), one), (21, [*range(13, NV + 1), 1], one)]
    p = tmp_path / "halves.osm"
    p.write_text(osm_xml(nodes, ways))
    g = build_graph(p, QUIET)
    assert_simple(g)
    assert g.meta["counts"]["parallel_roads_split"] == 1
    trace, tx, ty = drive_laps(3, 210, start_deg=30.0, seed=1)
    check_laps(g, trace, tx, ty, 3)


def test_edges_file_with_a_closed_linestring(tmp_path, capsys):
    nodes = circle_nodes()
    coords = [list(nodes[i]) for i in [*nodes, 1]]
    feats = [
        {
            "type": "Feature",
            "properties": {"edge_id": 7, "u": 1, "v": 1, "oneway": True},
            "geometry": {"type": "LineString", "coordinates": coords},
        }
    ]
    p = tmp_path / "ring.geojson"
    p.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    g = import_edges(p, QUIET)
    assert g.n_edges == 3 and sorted(g.edge_id.tolist()) == [7, 8, 9]
    assert_simple(g)
    # the first piece keeps the row's id; the cut nodes get new ids below those in use
    assert g.node_id[g.edge_u[g.edge_index([7])[0]]] == 1
    assert sorted(g.node_id.tolist()) == [-2, -1, 1]
    trace, tx, ty = drive_laps(3, 210, start_deg=200.0, seed=2)
    check_laps(g, trace, tx, ty, 3)
    out = tmp_path / "g"
    assert main(["graph", "--edges", str(p), "--out", str(out), "--quiet"]) == 0
    assert "3 directed edges" in capsys.readouterr().out
    assert_simple(RoadGraph.load(out))


# ---------------------------------------------------------------- bad OSM input


def run_cli(args, capsys):
    rc = main(["graph", *args, "--quiet"])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_way_with_one_distinct_node(tmp_path, capsys):
    nodes = {1: (8.0, 47.0), 2: (8.001, 47.0), 3: (8.002, 47.0)}
    p = tmp_path / "nn.osm"
    p.write_text(osm_xml(nodes, [(5, [1, 1], {"highway": "residential"})]))
    with pytest.raises(EmptyGraphError, match="1 with fewer than two distinct nodes"):
        build_graph(p, QUIET)
    rc, out, err = run_cli(["--osm", str(p), "--out", str(tmp_path / "g")], capsys)
    assert rc == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "g").exists()
    # beside a good way it is skipped and counted
    ways = [(5, [1, 1], {"highway": "residential"}), (6, [2, 3], {"highway": "residential"})]
    p.write_text(osm_xml(nodes, ways))
    g = build_graph(p, QUIET)
    assert g.n_edges == 2 and g.meta["counts"]["degenerate_ways_skipped"] == 1
    rc, out, err = run_cli(["--osm", str(p), "--out", str(tmp_path / "g")], capsys)
    assert rc == 0 and "1 way with fewer than two distinct nodes skipped" in out


@pytest.mark.parametrize("bad", ["nan", "", "inf", "north"])
def test_node_with_a_coordinate_that_is_not_a_number(tmp_path, capsys, bad):
    text = osm_xml({1: (8.0, 47.0), 2: (8.001, 47.0)}, [(5, [1, 2], {"highway": "residential"})])
    p = tmp_path / "nan.osm"
    p.write_text(text.replace('lat="47.0000000" lon="8.0010000"', f'lat="{bad}" lon="8.001"'))
    with pytest.raises(OSMFileError, match=f"node 2: bad coordinate lat='{bad}'"):
        build_graph(p, QUIET)
    rc, out, err = run_cli(["--osm", str(p), "--out", str(tmp_path / "g")], capsys)
    assert rc == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "nan.osm: node 2" in err and not (tmp_path / "g").exists()


def test_out_and_back_way_and_straight_duplicates_get_a_new_vertex(tmp_path):
    # way 5 is 1-2-1 (a loop with one interior node); ways 6 and 7 both run 3-4 straight:
    # the loop needs a second cut and the duplicate a vertex to cut at, in the middle of
    # a segment, as a new node with an id below every id in use
    nodes = {1: (8.0, 47.0), 2: (8.001, 47.0), 3: (8.0, 47.001), 4: (8.001, 47.001)}
    res = {"highway": "residential"}
    p = tmp_path / "dup.osm"
    p.write_text(osm_xml(nodes, [(5, [1, 2, 1], res), (6, [3, 4], res), (7, [3, 4], res)]))
    g = build_graph(p, QUIET)
    assert_simple(g)
    c = g.meta["counts"]
    assert (c["loops_split"], c["parallel_roads_split"], c["vertices_added"]) == (1, 1, 2)
    assert sorted(g.node_id.tolist()) == [-2, -1, 1, 2, 3, 4]
    mids = g.node_lonlat[g.node_index([-1, -2])]
    # the added vertices lie halfway along a segment: (1, 2) for the loop, (3, 4) for way 7
    np.testing.assert_allclose(sorted(mids.tolist()), [[8.0005, 47.0], [8.0005, 47.001]], atol=1e-9)
    assert g.n_edges == 2 * (3 + 1 + 2)
    # lengths add up: the loop is 1-2 twice; ways 6 and 7 are each 3-4 (at 111 m further
    # north: 2e-5 shorter)
    one = g.edge_length[g.edge_osm_way_id == 6].sum() / 2
    assert g.edge_length[g.edge_osm_way_id == 5].sum() / 2 == pytest.approx(2 * one, rel=1e-4)
    assert g.edge_length[g.edge_osm_way_id == 7].sum() / 2 == pytest.approx(one, rel=1e-9)
