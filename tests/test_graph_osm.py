"""build_graph on hand-written OSM XML where the right graph is known, and maxspeed parsing."""

from __future__ import annotations

import bz2
import gzip
import math
from pathlib import Path

import numpy as np
import pytest

from mapfeat.errors import EmptyGraphError, OSMFileError
from mapfeat.graph import GraphConfig, RoadGraph, build_graph, parse_maxspeed

TINY_TOWN = Path(__file__).resolve().parents[1] / "mapfeat" / "data" / "tiny_town.osm"
QUIET = GraphConfig(progress=False)


def osm_xml(nodes: dict[int, tuple], ways: list[tuple]) -> str:
    """OSM XML text: nodes ``{id: (x, y[, tags])}`` (x, y in units of ~100 m), ways
    ``[(id, [refs], tags)]``. Refs to ids not in ``nodes`` make a clipped extract."""
    out = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6" generator="test">']
    for nid, spec in nodes.items():
        x, y = spec[0], spec[1]
        tags = spec[2] if len(spec) > 2 else {}
        out.append(f'<node id="{nid}" lat="{47.0 + y * 0.0009:.7f}" lon="{8.0 + x * 0.0013:.7f}">')
        out += [f'<tag k="{k}" v="{v}"/>' for k, v in tags.items()]
        out.append("</node>")
    for wid, refs, tags in ways:
        out.append(f'<way id="{wid}">')
        out += [f'<nd ref="{r}"/>' for r in refs]
        out += [f'<tag k="{k}" v="{v}"/>' for k, v in tags.items()]
        out.append("</way>")
    out.append("</osm>")
    return "\n".join(out)


def build(tmp_path: Path, nodes, ways, config: GraphConfig = QUIET, name="t.osm") -> RoadGraph:
    p = tmp_path / name
    p.write_text(osm_xml(nodes, ways))
    return build_graph(p, config)


def edge_set(g: RoadGraph) -> set[tuple[int, int]]:
    return set(zip(g.node_id[g.edge_u].tolist(), g.node_id[g.edge_v].tolist(), strict=True))


def edges_by(g: RoadGraph) -> dict[tuple[int, int], int]:
    return {(int(g.node_id[g.edge_u[e]]), int(g.node_id[g.edge_v[e]])): e for e in range(g.n_edges)}


RES = {"highway": "residential"}


def test_junction_splitting(tmp_path):
    # way 1: 1-2-3 (east-west); way 2: 4-2-5 (north-south) crossing at 2; way 3 joins at 3
    nodes = {1: (0, 0), 2: (1, 0), 3: (2, 0), 4: (1, -1), 5: (1, 1), 6: (3, 0), 7: (1.5, 0)}
    ways = [
        (1, [1, 2, 7, 3], RES),
        (2, [4, 2, 5], RES),
        (3, [3, 6], {"highway": "tertiary"}),
    ]
    g = build(tmp_path, nodes, ways)
    # node 7 is only a shape point: not a graph node
    assert sorted(g.node_id.tolist()) == [1, 2, 3, 4, 5, 6]
    assert edge_set(g) == {
        (1, 2), (2, 1), (2, 3), (3, 2), (4, 2), (2, 4), (2, 5), (5, 2), (3, 6), (6, 3)
    }  # fmt: skip
    e = edges_by(g)[(2, 3)]
    assert g.geom_offsets[e + 1] - g.geom_offsets[e] == 3  # 2 -> 7 -> 3
    np.testing.assert_allclose(g.geom_lonlat[g.geom_offsets[e] + 1], [8.0 + 1.5 * 0.0013, 47.0])
    rc = dict(zip(g.node_id.tolist(), g.node_road_count.tolist(), strict=True))
    assert rc == {1: 1, 2: 4, 3: 2, 4: 1, 5: 1, 6: 1}
    assert set(g.edge_osm_way_id.tolist()) == {1, 2, 3}
    # every edge's geometry starts at u and ends at v
    for i in range(g.n_edges):
        xy = g.edge_xy(i)
        np.testing.assert_allclose(xy[0], g.node_xy[g.edge_u[i]], atol=1e-6)
        np.testing.assert_allclose(xy[-1], g.node_xy[g.edge_v[i]], atol=1e-6)
    # geodesic length of 1 -> 2 (0.0013 deg of longitude at 47 N)
    from pyproj import Geod

    want = Geod(ellps="WGS84").inv(8.0, 47.0, 8.0013, 47.0)[2]
    assert g.edge_length[edges_by(g)[(1, 2)]] == pytest.approx(want, rel=1e-9)


def test_way_crossing_itself(tmp_path):
    # a lollipop: 1 -> 2 -> 3 -> 4 -> 2 -> 5; node 2 is used twice by the one way; the
    # loop 2-3-4-2 is cut at its interior vertices so that no edge ends where it starts
    nodes = {1: (0, 0), 2: (1, 0), 3: (2, 1), 4: (2, -1), 5: (3, 0)}
    g = build(tmp_path, nodes, [(9, [1, 2, 3, 4, 2, 5], RES)])
    assert sorted(g.node_id.tolist()) == [1, 2, 3, 4, 5]
    loop = {(2, 3), (3, 4), (4, 2)}
    stem = {(1, 2), (2, 5)}
    want = loop | stem
    assert edge_set(g) == want | {(b, a) for a, b in want}
    assert not np.any(g.edge_u == g.edge_v)
    for e in range(g.n_edges):
        r = g.edge_reverse[e]
        assert g.edge_u[r] == g.edge_v[e] and g.edge_v[r] == g.edge_u[e]
    # ids follow the way: 1-2, 2-3, 3-4, 4-2, 2-5, forward before backward
    order = [(1, 2), (2, 1), (2, 3), (3, 2), (3, 4), (4, 3), (4, 2), (2, 4), (2, 5), (5, 2)]
    assert [edges_by(g)[p] for p in order] == list(range(10))
    # node 2: the stem, both ends of the loop, the tail -> 4 roads
    assert g.node_road_count[g.node_index(2)] == 4
    assert g.meta["counts"]["loops_split"] == 1


def test_closed_way_alone_is_cut_into_three(tmp_path):
    nodes = {1: (0, 0), 2: (1, 0), 3: (1, 1)}
    g = build(
        tmp_path, nodes, [(5, [1, 2, 3, 1], {"highway": "primary", "junction": "roundabout"})]
    )
    assert g.n_nodes == 3 and g.n_edges == 3
    assert edge_set(g) == {(1, 2), (2, 3), (3, 1)}
    assert g.edge_oneway.all() and (g.edge_reverse == -1).all()


@pytest.mark.parametrize(
    ("tags", "expected"),
    [
        ({}, {(1, 2), (2, 1)}),
        ({"oneway": "yes"}, {(1, 2)}),
        ({"oneway": "true"}, {(1, 2)}),
        ({"oneway": "1"}, {(1, 2)}),
        ({"oneway": "-1"}, {(2, 1)}),
        ({"oneway": "no"}, {(1, 2), (2, 1)}),
        ({"oneway": "reversible"}, {(1, 2), (2, 1)}),
        ({"highway": "motorway"}, {(1, 2)}),
        ({"highway": "motorway", "oneway": "no"}, {(1, 2), (2, 1)}),
        ({"highway": "motorway", "oneway": "-1"}, {(2, 1)}),
        ({"highway": "motorway_link"}, {(1, 2), (2, 1)}),
        ({"junction": "roundabout"}, {(1, 2)}),
        ({"junction": "circular"}, {(1, 2)}),
        ({"junction": "roundabout", "oneway": "no"}, {(1, 2), (2, 1)}),
    ],
)
def test_oneway_rules(tmp_path, tags, expected):
    nodes = {1: (0, 0), 2: (1, 0), 3: (2, 0.5)}
    g = build(tmp_path, nodes, [(1, [1, 3, 2], {"highway": "primary", **tags})])
    assert edge_set(g) == expected
    assert bool(g.edge_oneway.all()) == (len(expected) == 1)
    if expected == {(2, 1)}:
        # drawn 1 -> 3 -> 2, driven 2 -> 3 -> 1: geometry follows the driving direction
        lon = g.geom_lonlat[:, 0]
        assert lon[0] == pytest.approx(8.0013) and lon[-1] == pytest.approx(8.0)


def test_roundabout_with_exits(tmp_path):
    # ring 10-11-12-13-10 counter-clockwise, four two-way exits
    nodes = {
        10: (0, -1),
        11: (1, 0),
        12: (0, 1),
        13: (-1, 0),
        20: (0, -3),
        21: (3, 0),
        22: (0, 3),
        23: (-3, 0),
    }
    ways = [(1, [10, 11, 12, 13, 10], {"highway": "primary", "junction": "roundabout"})]
    ways += [
        (2 + i, [r, o], RES) for i, (r, o) in enumerate([(10, 20), (11, 21), (12, 22), (13, 23)])
    ]
    g = build(tmp_path, nodes, ways)
    ring = {(10, 11), (11, 12), (12, 13), (13, 10)}
    es = edge_set(g)
    assert ring <= es and not ({(b, a) for a, b in ring} & es)
    assert all(g.node_road_count[g.node_index(n)] == 3 for n in (10, 11, 12, 13))
    for a, b in ring:
        assert g.edge_oneway[edges_by(g)[(a, b)]]
        assert g.edge_reverse[edges_by(g)[(a, b)]] == -1


MAXSPEED_CASES = [
    ("50", 50.0),
    ("50 km/h", 50.0),
    ("50kmh", 50.0),
    ("60 kph", 60.0),
    ("30 mph", 30 * 1.609344),
    ("20mph", 20 * 1.609344),
    ("7.5", 7.5),
    ("10 knots", 18.52),
    ("CH:urban", 50.0),
    ("CH:rural", 80.0),
    ("CH:motorway", 120.0),
    ("CH:trunk", 100.0),
    ("DE:urban", 50.0),
    ("DE:rural", 100.0),
    ("DE:motorway", math.inf),
    ("DE:living_street", 5.0),
    ("DE:zone30", 30.0),
    ("DE:zone:30", 30.0),
    ("AT:urban", 50.0),
    ("AT:rural", 100.0),
    ("AT:motorway", 130.0),
    ("FR:urban", 50.0),
    ("FR:rural", 80.0),
    ("FR:motorway", 130.0),
    ("IT:urban", 50.0),
    ("IT:rural", 90.0),
    ("IT:motorway", 130.0),
    ("IT:trunk", 110.0),
    ("GB:nsl_single", 60 * 1.609344),
    ("GB:nsl_dual", 70 * 1.609344),
    ("GB:motorway", 70 * 1.609344),
    ("GB:urban", 30 * 1.609344),
    ("GB:zone20", 20 * 1.609344),
    ("US:urban", 25 * 1.609344),
    ("US:rural", 55 * 1.609344),
    ("FI:urban", 50.0),
    ("FI:rural", 80.0),
    ("FI:living_street", 20.0),
    ("RO:urban", 50.0),  # unknown country: OSRM fallback
    ("RO:motorway", 130.0),
    ("walk", 5.0),
    ("none", math.inf),
    ("80;60", 80.0),
    ("50 @ (22:00-06:00)", 50.0),
    ("signals", math.nan),
    ("variable", math.nan),
    ("fast", math.nan),
    ("", math.nan),
    (None, math.nan),
]


@pytest.mark.parametrize(("value", "kmh"), MAXSPEED_CASES)
def test_parse_maxspeed(value, kmh):
    got = parse_maxspeed(value)
    if math.isnan(kmh):
        assert math.isnan(got)
    else:
        assert got == pytest.approx(kmh)


def test_maxspeed_on_edges_and_defaults(tmp_path):
    nodes = {i: (i, 0) for i in range(1, 8)}
    ways = [
        (1, [1, 2], {"highway": "primary", "maxspeed": "30 mph"}),
        (2, [2, 3], {"highway": "residential"}),
        (3, [3, 4], {"highway": "motorway", "maxspeed": "none"}),
        (4, [4, 5], {"highway": "secondary", "maxspeed": "60", "maxspeed:backward": "40"}),
        (5, [5, 6], {"highway": "tertiary", "source:maxspeed": "CH:rural"}),
        (6, [6, 7], {"highway": "living_street", "maxspeed": "walk"}),
    ]
    g = build(tmp_path, nodes, ways)
    e = edges_by(g)
    ms = lambda a, b: float(g.edge_maxspeed[e[(a, b)]])  # noqa: E731
    lim = lambda a, b: float(g.edge_speed_limit[e[(a, b)]])  # noqa: E731
    assert ms(1, 2) == pytest.approx(48.28032, rel=1e-6)
    assert math.isnan(ms(2, 3)) and lim(2, 3) == 50.0  # residential default
    assert math.isinf(ms(3, 4)) and lim(3, 4) == GraphConfig().no_limit_kmh
    assert ms(4, 5) == 60.0 and ms(5, 4) == 40.0
    assert ms(5, 6) == 80.0
    assert ms(6, 7) == 5.0
    defaults = g.meta["defaults"]["speed_limit_kmh_by_highway"]
    assert defaults["residential"] == 50.0 and defaults["motorway"] == 120.0


def test_node_tags(tmp_path):
    nodes = {
        1: (0, 0),
        2: (1, 0, {"highway": "traffic_signals"}),
        3: (2, 0, {"highway": "crossing", "crossing": "traffic_signals"}),
        4: (3, 0, {"crossing": "zebra"}),
        5: (4, 0, {"highway": "crossing"}),
        6: (5, 0, {"crossing": "no"}),
        7: (6, 0, {"highway": "give_way"}),
        8: (7, 0, {"highway": "stop"}),
        9: (8, 0, {"highway": "street_lamp"}),
        10: (9, 0),
    }
    g = build(tmp_path, nodes, [(1, list(range(1, 11)), RES)])
    # tagged nodes become graph nodes (edge ends) so that the node table carries them
    assert sorted(g.node_id.tolist()) == [1, 2, 3, 4, 5, 7, 8, 10]

    def tagged(arr):
        return sorted(g.node_id[arr].tolist())

    assert tagged(g.node_traffic_signals) == [2, 3]
    assert tagged(g.node_crossing) == [3, 4, 5]
    assert tagged(g.node_give_way) == [7]
    assert tagged(g.node_stop) == [8]
    assert (g.node_road_count[np.isin(g.node_id, [2, 3, 4, 5, 7, 8])] == 2).all()
    assert g.meta["counts"]["traffic_signals"] == 2


def test_clipped_references(tmp_path):
    # way 1 references 98 (missing) in the middle and 99 (missing) at the end
    nodes = {1: (0, 0), 2: (1, 0), 3: (2, 0), 4: (3, 0), 5: (4, 0), 6: (2, 1)}
    ways = [
        (1, [1, 2, 98, 3, 4, 5, 99], RES),
        (2, [99, 6], RES),  # only one present node left: dropped
        (3, [3, 6], RES),
    ]
    g = build(tmp_path, nodes, ways)
    assert edge_set(g) == {(1, 2), (2, 1), (3, 5), (5, 3), (3, 6), (6, 3)}
    c = g.meta["counts"]
    assert c["clipped_ways"] == 2 and c["missing_node_refs"] == 3
    assert c["clipped_parts_dropped"] == 1


def test_only_drivable_kept_and_service_flag(tmp_path):
    nodes = {1: (0, 0), 2: (1, 0), 3: (2, 0), 4: (3, 0)}
    ways = [
        (1, [1, 2], RES),
        (2, [2, 3], {"highway": "service"}),
        (3, [3, 4], {"highway": "footway"}),
        (4, [1, 3], {"highway": "cycleway"}),
        (5, [2, 4], {"building": "yes"}),
    ]
    assert edge_set(build(tmp_path, nodes, ways)) == {(1, 2), (2, 1)}
    g = build(tmp_path, nodes, ways, GraphConfig(service=True, progress=False))
    assert edge_set(g) == {(1, 2), (2, 1), (2, 3), (3, 2)}


def test_no_drivable_road(tmp_path):
    nodes = {1: (0, 0), 2: (1, 0)}
    with pytest.raises(EmptyGraphError, match="no drivable road"):
        build(tmp_path, nodes, [(1, [1, 2], {"highway": "footway"})])


def test_doctype_and_entities_refused(tmp_path):
    p = tmp_path / "evil.osm"
    p.write_text(
        '<?xml version="1.0"?>\n<!DOCTYPE osm [<!ENTITY a "aaaaaaaaaa">]>\n'
        '<osm version="0.6"><node id="1" lat="0" lon="0"><tag k="name" v="&a;"/></node></osm>'
    )
    with pytest.raises(OSMFileError, match="DOCTYPE"):
        build_graph(p, QUIET)
    gz = tmp_path / "evil.osm.gz"
    gz.write_bytes(gzip.compress(p.read_bytes()))
    with pytest.raises(OSMFileError, match="DOCTYPE"):
        build_graph(gz, QUIET)


def test_not_osm_xml(tmp_path):
    p = tmp_path / "page.osm"
    p.write_text('<?xml version="1.0"?>\n<!-- hi -->\n<html><body>no map</body></html>')
    with pytest.raises(OSMFileError, match="not OSM"):
        build_graph(p, QUIET)
    q = tmp_path / "x.osm"
    q.write_text("just text")
    with pytest.raises(OSMFileError, match="not an OSM XML"):
        build_graph(q, QUIET)


def test_tiny_town():
    g = build_graph(TINY_TOWN, QUIET)
    # derived by hand from the file (see its layout): 23 graph nodes, 47 directed edges
    # (the loop 30-31-32-30 of Schlaufenweg is cut at 31 and 32: three two-way roads)
    assert g.n_nodes == 23 and g.n_edges == 47
    assert {(30, 31), (31, 32), (32, 30), (31, 30), (32, 31), (30, 32)} <= edge_set(g)
    c = g.meta["counts"]
    assert (c["traffic_signals"], c["crossing"], c["give_way"], c["stop"]) == (2, 2, 1, 1)
    assert c["intersections"] == 10
    assert sorted(g.node_id[g.node_road_count >= 3].tolist()) == [2, 4, 5, 6, 8, 9, 20, 22, 23, 30]
    names = set(g.edge_name) - {None}
    assert "Werkhof" not in names  # service road
    assert {
        "Hauptstrasse",
        "Kirchweg",
        "Marktgasse",
        "Schulweg",
        "Kreisel",
        "Schlaufenweg",
    } <= names
    es = edge_set(g)
    assert (6, 3) not in es and (3, 6) in es  # Schulweg oneway=-1, drawn 9 -> 6 -> 3
    assert (2, 14) in es and (14, 2) not in es  # Marktgasse oneway=yes
    assert (20, 22) in es and (22, 20) not in es  # roundabout
    assert (25, 40) in es and (40, 25) not in es  # motorway implied oneway
    e = edges_by(g)
    assert g.edge_maxspeed[e[(22, 25)]] == 80.0  # CH:rural
    assert g.edge_maxspeed[e[(1, 2)]] == 5.0  # walk
    gs = build_graph(TINY_TOWN, GraphConfig(service=True, progress=False))
    assert gs.n_edges == 50 and "Werkhof" in set(gs.edge_name)


def test_compressed_inputs_give_the_same_graph(tmp_path):
    raw = TINY_TOWN.read_bytes()
    (tmp_path / "t.osm.gz").write_bytes(gzip.compress(raw))
    (tmp_path / "t.osm.bz2").write_bytes(bz2.compress(raw))
    ref = build_graph(TINY_TOWN, QUIET)
    for name in ("t.osm.gz", "t.osm.bz2"):
        g = build_graph(tmp_path / name, QUIET)
        assert g.edges_table().drop_columns([]).equals(ref.edges_table())
        assert g.nodes_table().equals(ref.nodes_table())
