"""Road networks as people have them: osmnx GraphML, osmnx GeoDataFrames written to
GeoJSON, shapefiles and GeoPackages, in WGS84 or a projected CRS.

osmnx is not installed: the files are written here in the layout osmnx writes.
GraphML by hand, as ``ox.save_graphml`` does (networkx's writer, every attribute a
string, lists as Python literals, straight edges without ``geometry``); the
GeoDataFrames as ``ox.graph_to_gdfs`` returns them (edges indexed by ``u, v, key``,
nodes by ``osmid``, list values where osmnx merged ways), written with GeoPandas.

The network: five OSM nodes and four roads, 100 m apart near 47.0 N 15.0 E (the
central meridian of UTM zone 33, EPSG:32633):

    104
     |  (one-way 102 -> 104)
    101 ~~~ 102 --- 103        101~102: two merged ways, curved, "30 mph"
             |                 102-103: maxspeed ['50', '30'] -> the lowest, 30
            105                102-105: no maxspeed (unclassified: default 50)
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapfeat.cli import main
from mapfeat.errors import EdgesFileError
from mapfeat.graph import RoadGraph
from mapfeat.graph.edges import import_edges, import_graphml

LON0, LAT0 = 15.0, 47.0
D_LON, D_LAT = 100 / 75_820.0, 100 / 111_195.0  # about 100 m


def ll(x: float, y: float) -> tuple[float, float]:
    return (round(LON0 + x * D_LON, 7), round(LAT0 + y * D_LAT, 7))


# node id: (lon, lat, street_count, highway)
NODES = {
    101: (*ll(0, 0), 1, None),
    102: (*ll(1, 0), 4, "traffic_signals"),
    103: (*ll(2, 0), 1, None),
    104: (*ll(1, 1), 1, None),
    105: (*ll(1, -1), 1, "crossing"),
}
BEND = ll(0.5, 0.2)


def geod_len(coords) -> float:
    from pyproj import Geod

    lon, lat = zip(*coords, strict=True)
    return round(Geod(ellps="WGS84").line_length(lon, lat), 3)


def osmnx_edges() -> list[dict]:
    """The directed edges as ``ox.graph_to_gdfs`` gives them (lists as Python lists)."""
    p = {n: NODES[n][:2] for n in NODES}
    curve = [p[101], BEND, p[102]]
    roads = [
        # (u, v, attrs, coords or None for straight, two-way)
        (
            101,
            102,
            {
                "osmid": [11, 12],
                "highway": ["residential", "tertiary"],
                "name": ["Hauptstrasse", "Dorfstrasse"],
                "maxspeed": "30 mph",
            },
            curve,
            True,
        ),
        (
            102,
            103,
            {"osmid": 13, "highway": "primary", "maxspeed": ["50", "30"], "lanes": "2"},
            None,
            True,
        ),
        (102, 104, {"osmid": 14, "highway": "residential", "maxspeed": "50"}, None, False),
        (102, 105, {"osmid": 15, "highway": "unclassified", "name": "Bachweg"}, None, True),
    ]
    out = []
    for u, v, attrs, coords, two_way in roads:
        c = coords or [p[u], p[v]]
        dirs = [(u, v, c, False)] + ([(v, u, c[::-1], True)] if two_way else [])
        for a, b, cc, rev in dirs:
            e = {"u": a, "v": b, "key": 0, **attrs, "oneway": not two_way, "reversed": rev}
            e["length"] = geod_len(cc)
            e["geometry"] = cc
            e["straight"] = coords is None
            out.append(e)
    return out


# ---------------------------------------------------------------- GraphML (ox.save_graphml)


def graphml_text(crs: str = "epsg:4326", project=None) -> str:
    """GraphML as ``ox.save_graphml`` writes it; ``project(lon, lat) -> (x, y)``."""
    project = project or (lambda lon, lat: (lon, lat))
    node_keys = ["y", "x", "street_count", "highway"] + (
        ["lon", "lat"] if crs != "epsg:4326" else []
    )
    edge_keys = [
        "osmid",
        "highway",
        "name",
        "maxspeed",
        "lanes",
        "oneway",
        "reversed",
        "length",
        "geometry",
    ]
    graph_keys = ["created_date", "created_with", "crs", "simplified"]
    ids = {}
    lines = [
        "<?xml version='1.0' encoding='utf-8'?>",
        '<graphml xmlns="http://graphml.graphdrawing.org/xmlns" '
        'xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" '
        'xsi:schemaLocation="http://graphml.graphdrawing.org/xmlns '
        'http://graphml.graphdrawing.org/xmlns/1.0/graphml.xsd">',
    ]
    n = 0
    for what, keys in (
        ("edge", edge_keys[::-1]),
        ("node", node_keys[::-1]),
        ("graph", graph_keys[::-1]),
    ):
        for k in keys:
            ids[(what, k)] = f"d{len(ids) + 0}"
            n += 1
    for (what, k), kid in sorted(ids.items(), key=lambda kv: -int(kv[1][1:])):
        lines.append(f'  <key id="{kid}" for="{what}" attr.name="{k}" attr.type="string" />')
    lines.append('  <graph edgedefault="directed">')
    gvals = {
        "created_date": "2024-05-01 12:00:00.000000",
        "created_with": "OSMnx 1.9.3",
        "crs": crs,
        "simplified": "True",
    }
    for k in graph_keys:
        lines.append(f'    <data key="{ids[("graph", k)]}">{gvals[k]}</data>')
    for nid, (lon, lat, sc, hw) in NODES.items():
        x, y = project(lon, lat)
        lines.append(f'    <node id="{nid}">')
        vals = {
            "y": repr(y),
            "x": repr(x),
            "street_count": str(sc),
            "highway": hw,
            "lon": repr(lon),
            "lat": repr(lat),
        }
        for k in node_keys:
            if vals.get(k) is not None:
                lines.append(f'      <data key="{ids[("node", k)]}">{vals[k]}</data>')
        lines.append("    </node>")
    for e in osmnx_edges():
        lines.append(f'    <edge source="{e["u"]}" target="{e["v"]}" id="{e["key"]}">')
        for k in edge_keys:
            if k not in e or (k == "geometry" and e["straight"]):
                continue
            v = e[k]
            if k == "geometry":
                pts = ", ".join(f"{px!r} {py!r}" for px, py in (project(*c) for c in v))
                v = f"LINESTRING ({pts})"
            lines.append(f'      <data key="{ids[("edge", k)]}">{v}</data>')
        lines.append("    </edge>")
    lines += ["  </graph>", "</graphml>", ""]
    return "\n".join(lines)


def check_network(g: RoadGraph, tol_deg: float = 1e-9) -> None:
    """The graph of the network above, whatever file it came from."""
    assert sorted(g.node_id.tolist()) == sorted(NODES)
    assert g.n_edges == 7  # every direction listed: no reverse edge added
    for nid, (lon, lat, _, _) in NODES.items():
        np.testing.assert_allclose(g.node_lonlat[g.node_index(nid)], (lon, lat), atol=tol_deg)
    e = {(int(g.node_id[g.edge_u[i]]), int(g.node_id[g.edge_v[i]])): i for i in range(g.n_edges)}
    assert set(e) == {
        (101, 102),
        (102, 101),
        (102, 103),
        (103, 102),
        (102, 104),
        (102, 105),
        (105, 102),
    }
    # twins paired; the one-way road has none
    for a, b in [(101, 102), (102, 103), (102, 105)]:
        assert g.edge_reverse[e[(a, b)]] == e[(b, a)]
    assert g.edge_reverse[e[(102, 104)]] == -1 and g.edge_oneway[e[(102, 104)]]
    assert not g.edge_oneway[e[(101, 102)]]
    # list values: the first highway, name and way id; maxspeed: the lowest
    i = e[(101, 102)]
    assert (g.edge_highway[i], g.edge_name[i], g.edge_osm_way_id[i]) == (
        "residential",
        "Hauptstrasse",
        11,
    )
    assert g.edge_maxspeed[i] == pytest.approx(30 * 1.609344, rel=1e-6)
    assert g.edge_maxspeed[e[(102, 103)]] == 30.0
    assert g.edge_maxspeed[e[(102, 104)]] == 50.0
    assert math.isnan(g.edge_maxspeed[e[(102, 105)]]) and g.edge_speed_limit[e[(102, 105)]] == 50.0
    # the curve keeps its bend, the straight edges run node to node
    xy = g.geom_lonlat[g.geom_offsets[i] : g.geom_offsets[i + 1]]
    np.testing.assert_allclose(xy[1], BEND, atol=tol_deg)
    assert g.geom_offsets[e[(102, 103)] + 1] - g.geom_offsets[e[(102, 103)]] == 2
    lengths = {(x["u"], x["v"]): x["length"] for x in osmnx_edges()}
    for k, j in e.items():
        assert g.edge_length[j] == pytest.approx(lengths[k], abs=0.01)
    # node tags from the nodes' highway tag
    assert g.node_traffic_signals.tolist() == [n == 102 for n in g.node_id]
    assert g.node_crossing.tolist() == [n == 105 for n in g.node_id]
    assert g.node_road_count[g.node_index(102)] == 4


def test_graphml_as_osmnx_writes_it(tmp_path, capsys):
    p = tmp_path / "town.graphml"
    p.write_text(graphml_text())
    check_network(import_graphml(p))
    out = tmp_path / "g"
    assert main(["graph", "--graphml", str(p), "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "5 nodes, 7 directed edges" in text and "1 traffic signals, 1 crossings" in text
    assert "read 7 rows (every direction a row) from graphml, WGS84" in text
    # every attribute not used is named, on one line
    unused = [ln for ln in text.splitlines() if "columns not used" in ln]
    assert unused == [
        "  columns not used: key (edges), lanes (edges), reversed (edges), street_count (nodes)"
    ]
    check_network(RoadGraph.load(out))


def test_projected_graphml_is_reprojected(tmp_path, capsys):
    from pyproj import Transformer

    t = Transformer.from_crs("EPSG:4326", "EPSG:32633", always_xy=True)
    p = tmp_path / "town_utm.graphml"
    p.write_text(
        graphml_text("epsg:32633", lambda lon, lat: tuple(map(float, t.transform(lon, lat))))
    )
    x, _ = t.transform(LON0, LAT0)
    assert x == pytest.approx(500_000.0, abs=1e-6)  # lon 15 E is the zone's central meridian
    check_network(import_graphml(p), tol_deg=1e-8)
    assert main(["graph", "--graphml", str(p), "--out", str(tmp_path / "g"), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "reprojected from EPSG:32633 to WGS84" in text
    assert "lon (nodes), lat (nodes)" not in text  # position columns are not "unused"


@pytest.mark.parametrize(
    ("text", "msg"),
    [
        ("<osm/>", "not GraphML"),
        ("<graphml", "not well-formed XML"),
        ('<!DOCTYPE x [<!ENTITY a "b">]><graphml/>', "DOCTYPE"),
        ("<!--" + "x" * 70_000 + '--><!DOCTYPE x [<!ENTITY a "b">]><graphml/>', "no root element"),
        (
            '<graphml xmlns="http://graphml.graphdrawing.org/xmlns"><graph edgedefault="directed">'
            '<node id="1"/><node id="2"/><edge source="1" target="2"/></graph></graphml>',
            "need x and y",
        ),
        (
            '<graphml xmlns="http://graphml.graphdrawing.org/xmlns"><graph edgedefault="directed">'
            '<node id="a"/></graph></graphml>',
            "node id 'a' is not an integer",
        ),
    ],
)
def test_bad_graphml_is_one_line(tmp_path, capsys, text, msg):
    p = tmp_path / "bad.graphml"
    p.write_text(text)
    with pytest.raises(EdgesFileError, match=msg):
        import_graphml(p)
    assert main(["graph", "--graphml", str(p), "--out", str(tmp_path / "g"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "g").exists()


# ---------------------------------------------------------------- GeoDataFrames via GeoPandas


def osmnx_gdfs():
    """``ox.graph_to_gdfs(G)``: nodes indexed by osmid, edges by (u, v, key)."""
    gpd = pytest.importorskip("geopandas")
    import pandas as pd
    import shapely

    nodes = gpd.GeoDataFrame(
        {
            "y": [v[1] for v in NODES.values()],
            "x": [v[0] for v in NODES.values()],
            "street_count": [v[2] for v in NODES.values()],
            "highway": [v[3] for v in NODES.values()],
        },
        geometry=[shapely.Point(v[0], v[1]) for v in NODES.values()],
        index=pd.Index(list(NODES), name="osmid"),
        crs="EPSG:4326",
    )
    rows = osmnx_edges()
    cols = ["osmid", "highway", "name", "maxspeed", "lanes", "oneway", "reversed", "length"]
    edges = gpd.GeoDataFrame(
        {c: [r.get(c) for r in rows] for c in cols},
        geometry=[shapely.LineString(r["geometry"]) for r in rows],
        index=pd.MultiIndex.from_tuples(
            [(r["u"], r["v"], r["key"]) for r in rows], names=["u", "v", "key"]
        ),
        crs="EPSG:4326",
    )
    return nodes, edges


@pytest.mark.parametrize("epsg", [4326, 32633])
def test_osmnx_geojson_with_list_columns(tmp_path, capsys, epsg):
    nodes, edges = osmnx_gdfs()
    nodes, edges = nodes.to_crs(epsg), edges.to_crs(epsg)  # GDAL writes a "crs" member
    ep, np_ = tmp_path / "edges.geojson", tmp_path / "nodes.geojson"
    edges.to_file(ep, driver="GeoJSON")
    nodes.to_file(np_, driver="GeoJSON")
    assert '"highway": [ "residential", "tertiary" ]' in ep.read_text()  # GDAL's JSON arrays
    check_network(import_edges(ep, nodes=np_), tol_deg=1e-7 if epsg == 4326 else 1e-8)
    out = tmp_path / "g"
    assert (
        main(["graph", "--edges", str(ep), "--nodes", str(np_), "--out", str(out), "--quiet"]) == 0
    )
    text = capsys.readouterr().out
    assert (
        "columns not used: key (edges), lanes (edges), reversed (edges), street_count (nodes)"
        in text
    )


@pytest.mark.filterwarnings("ignore:.*(truncated|laundered).*")  # shapefile: 10-char names
@pytest.mark.parametrize("kind", ["gpkg", "shp"])
def test_projected_geopackage_and_shapefile(tmp_path, capsys, kind):
    nodes, edges = osmnx_gdfs()
    nodes, edges = nodes.to_crs(32633), edges.to_crs(32633)
    assert abs(nodes.geometry.x[101] - 500_000.0) < 1e-6  # on the central meridian
    if kind == "gpkg":  # the layout of ox.save_graph_geopackage: one file, two layers
        ep = np_ = tmp_path / "town.gpkg"
        nodes.to_file(ep, layer="nodes", driver="GPKG")
        edges.to_file(ep, layer="edges", driver="GPKG")
        args = ["--edges", str(ep)]
    else:
        ep, np_ = tmp_path / "edges.shp", tmp_path / "nodes.shp"
        edges.to_file(ep)
        nodes.to_file(np_)
        args = ["--edges", str(ep), "--nodes", str(np_)]
    check_network(import_edges(ep, nodes=None if kind == "gpkg" else np_), tol_deg=1e-8)
    assert main(["graph", *args, "--out", str(tmp_path / "g"), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "5 nodes, 7 directed edges" in text
    assert "reprojected from EPSG:32633 to WGS84" in text


def test_geopackage_layers(tmp_path):
    nodes, edges = osmnx_gdfs()
    p = tmp_path / "two.gpkg"
    edges.to_file(p, layer="roads", driver="GPKG")
    edges.to_file(p, layer="more_roads", driver="GPKG")
    with pytest.raises(EdgesFileError, match="2 layers .*--layer"):
        import_edges(p)
    g = import_edges(p, layer="roads")
    assert g.n_edges == 7 and g.meta["source"]["layer"] == "roads"
    with pytest.raises(EdgesFileError, match="no layer 'streets'"):
        import_edges(p, layer="streets")


def test_osmnx_geoparquet_keeps_its_index(tmp_path):
    # Arrow refuses columns mixing lists and scalars, so osmnx users write the list
    # columns as strings; GeoPandas stores the (u, v, key) and osmid indexes as columns
    nodes, edges = osmnx_gdfs()
    import pyarrow as pa

    with pytest.raises((pa.ArrowInvalid, pa.ArrowTypeError)):
        edges.to_parquet(tmp_path / "x.parquet")
    for c in ("osmid", "highway", "name", "maxspeed"):
        edges[c] = edges[c].astype(str)
    edges.to_parquet(tmp_path / "edges.parquet")
    nodes.to_parquet(tmp_path / "nodes.parquet")
    g = import_edges(tmp_path / "edges.parquet", nodes=tmp_path / "nodes.parquet")
    check_network(g)
    assert g.meta["source"]["unused_edge_columns"] == ["key", "lanes", "reversed"]
    assert g.meta["source"]["unused_node_columns"] == ["street_count"]


def test_list_values_given_to_from_tables():
    import pandas as pd
    import shapely

    line = shapely.LineString([(8.0, 47.0), (8.001, 47.0)])
    df = pd.DataFrame(
        {"u": [1], "v": [2], "highway": [["primary", "secondary"]], "geometry": [line]}
    )
    g = RoadGraph.from_tables(df)
    assert g.edge_highway.tolist() == ["primary", "primary"]


@pytest.mark.filterwarnings("ignore:.*(truncated|laundered).*")
def test_shapefile_of_lines_without_u_v(tmp_path, capsys):
    # a road layer as GIS departments publish it: lines in a projected CRS, no topology
    # columns, a separate layer of signal points without ids. Lines meet where their ends
    # coincide: a T of three lines at C, a fourth line from E crossing nothing
    gpd = pytest.importorskip("geopandas")
    import shapely

    a, c, b, d, e = (
        (500_000, 5_200_000),
        (500_100, 5_200_000),
        (500_200, 5_200_000),
        (500_100, 5_200_100),
        (500_300, 5_200_000),
    )
    roads = gpd.GeoDataFrame(
        {"STRNAME": ["West", "East", "North", "Far"], "oneway": [False, False, True, False]},
        geometry=[
            shapely.LineString([a, c]),
            shapely.LineString([c, b]),
            shapely.LineString([c, d]),
            shapely.LineString([b, e]),
        ],
        crs="EPSG:32633",
    )
    signals = gpd.GeoDataFrame(
        {"highway": ["traffic_signals", "traffic_signals"]},
        geometry=[shapely.Point(c), shapely.Point(500_150, 5_200_050)],
        crs="EPSG:32633",
    )
    roads.to_file(tmp_path / "roads.shp")
    signals.to_file(tmp_path / "signals.shp")
    g = import_edges(tmp_path / "roads.shp", nodes=tmp_path / "signals.shp")
    assert g.n_nodes == 5 and g.n_edges == 7  # three two-way lines, one one-way
    ic = int(np.flatnonzero(g.node_road_count == 3)[0])  # C: the T
    x, _ = g.to_xy(*g.node_lonlat[ic])
    assert g.node_traffic_signals.tolist() == [i == ic for i in range(g.n_nodes)]
    # C is 100 m east of A, on the zone's central meridian + 100 m
    lon, lat = g.node_lonlat[ic]
    from pyproj import Geod

    _, _, dist = Geod(ellps="WGS84").inv(15.0, lat, lon, lat)
    assert dist == pytest.approx(100.0, abs=0.1)
    assert g.meta["counts"]["nodes_not_at_a_line_end"] == 1
    assert (
        main(
            [
                "graph",
                "--edges",
                str(tmp_path / "roads.shp"),
                "--nodes",
                str(tmp_path / "signals.shp"),
                "--out",
                str(tmp_path / "g"),
                "--quiet",
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "no u/v columns: line ends at the same point (to 1e-7 deg) are one node; 1 nodes" in text
    assert "columns not used: STRNAME (edges)" in text
