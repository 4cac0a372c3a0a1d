"""RoadGraph: from_tables, save/load, nearest_edges (vs brute force), interpolate."""

from __future__ import annotations

import math

import duckdb
import numpy as np
import pandas as pd
import pytest
import shapely
from shapely.geometry import LineString

from mapfeat.errors import EdgesFileError, EmptyGraphError, InputError
from mapfeat.graph import Candidates, RoadGraph

LON0, LAT0 = 8.54, 47.37
M_LAT = 1 / 111_195.0  # ~ degrees per metre of latitude
M_LON = M_LAT / math.cos(math.radians(LAT0))


def ll(x: float, y: float) -> tuple[float, float]:
    """Approximate lon/lat of a point x, y metres from (LON0, LAT0)."""
    return (LON0 + x * M_LON, LAT0 + y * M_LAT)


def line(*pts: tuple[float, float]) -> LineString:
    return LineString([ll(*p) for p in pts])


def plus_graph() -> RoadGraph:
    """A '+' crossing at node 0 with arms of 100 m (2-way), plus a oneway bent spur."""
    edges = pd.DataFrame(
        {
            "u": [0, 0, 0, 0, 3],
            "v": [1, 2, 3, 4, 5],
            "geometry": [
                line((0, 0), (100, 0)),
                line((0, 0), (0, 100)),
                line((0, 0), (-100, 0)),
                line((0, 0), (0, -100)),
                line((-100, 0), (-100, 50), (-50, 50)),
            ],
            "edge_id": [10, 20, 30, 40, 50],
            "oneway": [False, False, False, False, True],
            "highway": ["primary", "residential", "residential", "residential", "service"],
            "maxspeed_kmh": [60.0, None, None, None, 20.0],
            "name": ["Ost", "Nord", "West", "Süd", None],
        }
    )
    nodes = pd.DataFrame(
        {
            "node_id": [0, 1],
            "lon": [ll(0, 0)[0], ll(100, 0)[0]],
            "lat": [ll(0, 0)[1], ll(100, 0)[1]],
        }
    ).assign(traffic_signals=[True, False], crossing=[False, True])
    return RoadGraph.from_tables(edges, nodes)


def test_from_tables_two_way_rule_and_arrays():
    g = plus_graph()
    # 4 two-way rows -> 8 edges; oneway row stays single; reverse ids appended after max id
    assert g.n_edges == 9
    assert list(g.edge_id[:5]) == [10, 20, 30, 40, 50]
    assert list(g.edge_id[5:]) == [51, 52, 53, 54]
    assert g.n_nodes == 6
    e10, e51 = g.edge_index([10, 51])
    assert g.edge_reverse[e10] == e51 and g.edge_reverse[e51] == e10
    assert g.edge_reverse[g.edge_index(50)] == -1
    assert g.node_id[g.edge_u[e51]] == 1 and g.node_id[g.edge_v[e51]] == 0
    # reverse geometry is the forward one reversed
    np.testing.assert_allclose(g.edge_xy(e51), g.edge_xy(e10)[::-1])
    # road counts: centre joins 4 roads; node 3 joins arm + spur; node 5 only the spur
    rc = dict(zip(g.node_id.tolist(), g.node_road_count.tolist(), strict=True))
    assert rc == {0: 4, 1: 1, 2: 1, 3: 2, 4: 1, 5: 1}
    # lengths: geodesic ~ 100 m (the helper's degrees are approximate, within 0.5 %)
    assert g.edge_length[e10] == pytest.approx(100, rel=5e-3)
    assert g.edge_len_xy[e10] == pytest.approx(g.edge_length[e10], rel=1e-5)
    e50 = g.edge_index(50)
    assert g.edge_len_xy[e50] == pytest.approx(100, rel=5e-3)
    # tags and attributes
    i0 = g.node_index(0)
    assert g.node_traffic_signals[i0] and not g.node_crossing[i0]
    assert g.node_crossing[g.node_index(1)]
    assert g.edge_name[e51] == "Ost" and g.edge_highway[e51] == "primary"
    assert np.isnan(g.edge_maxspeed[g.edge_index(20)])
    assert g.edge_speed_limit[g.edge_index(20)] == 50.0  # residential default
    assert g.edge_speed_limit[e10] == 60.0
    # CSR adjacency matches edge_u / edge_v
    for i in range(g.n_nodes):
        assert set(g.out_of(i).tolist()) == set(np.flatnonzero(g.edge_u == i).tolist())
        assert set(g.into(i).tolist()) == set(np.flatnonzero(g.edge_v == i).tolist())
    assert g.edge_index([999, 10]).tolist() == [-1, e10]


def test_both_directions_given_are_not_doubled():
    a = line((0, 0), (50, 0))
    b = line((50, 0), (0, 0))
    g = RoadGraph.from_tables(pd.DataFrame({"u": [1, 2], "v": [2, 1], "geometry": [a, b]}))
    assert g.n_edges == 2
    assert g.edge_reverse.tolist() == [1, 0]
    assert g.node_road_count.tolist() == [1, 1]


def test_parallel_roads_count_separately():
    # two distinct two-way roads between the same nodes (different geometry)
    a = line((0, 0), (50, 0))
    b = line((0, 0), (25, 20), (50, 0))
    c = line((50, 0), (90, 0))
    g = RoadGraph.from_tables(pd.DataFrame({"u": [1, 1, 2], "v": [2, 2, 3], "geometry": [a, b, c]}))
    # the curved one (more vertices) is cut at its middle vertex, a new node (id -1),
    # so that no two roads join the same two nodes
    assert g.n_edges == 8
    assert dict(zip(g.node_id.tolist(), g.node_road_count.tolist(), strict=True)) == {
        -1: 2,
        1: 2,
        2: 3,
        3: 1,
    }
    ll = g.node_lonlat[g.node_index(-1)]
    np.testing.assert_allclose(ll, shapely.get_coordinates(b)[1])
    assert g.meta["counts"]["parallel_roads_split"] == 1


def test_wkb_geometry_and_pyarrow_input():
    import pyarrow as pa

    geoms = [line((0, 0), (10, 0)), line((10, 0), (10, 10))]
    t = pa.table(
        {
            "u": [1, 2],
            "v": [2, 3],
            "geometry": shapely.to_wkb(np.array(geoms)).tolist(),
            "oneway": [True, True],
        }
    )
    g = RoadGraph.from_tables(t)
    assert g.n_edges == 2 and g.edge_reverse.tolist() == [-1, -1]


@pytest.mark.parametrize(
    ("df", "msg"),
    [
        (pd.DataFrame({"v": [1], "geometry": [line((0, 0), (1, 0))]}), "'u'"),
        (pd.DataFrame({"u": [1], "geometry": [line((0, 0), (1, 0))]}), "'v'"),
        (pd.DataFrame({"u": [1], "v": [2]}), "'geometry'"),
        (
            pd.DataFrame(
                {
                    "u": [1, 2],
                    "v": [2, 3],
                    "edge_id": [5, 5],
                    "geometry": [line((0, 0), (1, 0))] * 2,
                }
            ),
            "duplicate",
        ),
        (pd.DataFrame({"u": [1], "v": [2], "geometry": [shapely.Point(LON0, LAT0)]}), "Point"),
        (
            pd.DataFrame({"u": [1], "v": [2], "geometry": [LineString([(500, 0), (501, 0)])]}),
            "lon/lat",
        ),
    ],
)
def test_from_tables_bad_input(df, msg):
    with pytest.raises(EdgesFileError, match=msg):
        RoadGraph.from_tables(df)


def test_empty_table():
    with pytest.raises(EmptyGraphError):
        RoadGraph.from_tables(pd.DataFrame({"u": [], "v": [], "geometry": []}))


def test_load_from_a_uri_equals_load_from_the_path(tmp_path):
    from mapfeat.graph.folder import graph_digest

    g = plus_graph()
    out = g.save(tmp_path / "my graph")  # a space: the URI escapes it
    by_path, by_uri = RoadGraph.load(out), RoadGraph.load(out.as_uri())
    for name in ("edge_id", "edge_u", "edge_v", "geom_offsets", "out_edges", "node_give_way"):
        np.testing.assert_array_equal(getattr(by_uri, name), getattr(by_path, name))
    np.testing.assert_array_equal(by_uri.geom_xy, by_path.geom_xy)
    assert by_uri.crs == by_path.crs
    assert graph_digest(out.as_uri()) == graph_digest(out)
    (out / "nodes.parquet").unlink()
    for where in (out, out.as_uri()):
        with pytest.raises(InputError, match=r"not a graph folder \(nodes.parquet missing\)"):
            RoadGraph.load(where)
    with pytest.raises(InputError, match="graph folder not found"):
        RoadGraph.load(tmp_path / "none")


def test_save_load_roundtrip_and_duckdb(tmp_path):
    g = plus_graph()
    out = g.save(tmp_path / "g")
    h = RoadGraph.load(out)
    assert h.crs == g.crs
    for name in (
        "node_id",
        "edge_id",
        "edge_u",
        "edge_v",
        "edge_reverse",
        "edge_oneway",
        "node_road_count",
        "node_traffic_signals",
        "geom_offsets",
        "out_offsets",
        "out_edges",
    ):
        np.testing.assert_array_equal(getattr(h, name), getattr(g, name), err_msg=name)
    for name in ("geom_xy", "geom_cum", "edge_length", "edge_len_xy", "node_xy"):
        np.testing.assert_allclose(
            getattr(h, name), getattr(g, name), rtol=0, atol=1e-9, err_msg=name
        )
    np.testing.assert_array_equal(h.edge_maxspeed, g.edge_maxspeed)
    assert list(h.edge_name) == list(g.edge_name)
    # DuckDB reads the files without extensions
    n = duckdb.sql(
        f"select count(*) from '{out}/edges.parquet' where reverse_edge_id is not null"
    ).fetchall()[0][0]
    assert n == 8
    sig = duckdb.sql(f"select node_id from '{out}/nodes.parquet' where traffic_signals").fetchall()
    assert sig == [(0,)]
    # overwriting a graph folder is allowed, anything else refused
    g.save(out)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("keep me")
    with pytest.raises(InputError, match="refusing"):
        g.save(tmp_path / "other")
    assert (tmp_path / "other" / "x.txt").read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g", "other"]


def test_to_xy_roundtrip():
    g = plus_graph()
    x, y = g.to_xy(*ll(100, 0))
    lon, lat = g.to_lonlat(x, y)
    assert (float(lon), float(lat)) == pytest.approx(ll(100, 0), abs=1e-10)
    np.testing.assert_allclose(
        g.to_xy(g.node_lonlat[:, 0], g.node_lonlat[:, 1]), g.node_xy.T, atol=1e-6
    )


@pytest.mark.parametrize("lonlat", [(LON0, LAT0), (-122.4, 37.8), (151.2, -33.9), (0.0, 89.0)])
def test_local_crs_pipeline_matches_from_crs(lonlat):
    """The directly built pipeline of a local_crs projection gives from_crs's numbers."""
    from pyproj import Transformer

    from mapfeat.graph.roadgraph import _LOCAL_CRS, _wgs84_transformers, local_crs

    crs = local_crs(*lonlat)
    assert _LOCAL_CRS.fullmatch(crs)  # the fast path is the one tested
    fwd, inv = _wgs84_transformers(crs)
    ref_fwd = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    ref_inv = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    rng = np.random.default_rng(1)
    lon = np.r_[lonlat[0] + rng.uniform(-0.5, 0.5, 500), rng.uniform(-180, 180, 100)]
    lat = np.r_[
        np.clip(lonlat[1] + rng.uniform(-0.5, 0.5, 500), -90, 90), rng.uniform(-90, 90, 100)
    ]
    x, y = ref_fwd.transform(lon, lat)
    np.testing.assert_array_equal(fwd.transform(lon, lat), (x, y))
    np.testing.assert_array_equal(inv.transform(x, y), ref_inv.transform(x, y))


def random_graph(rng: np.random.Generator, n_edges: int = 300) -> RoadGraph:
    pts = rng.uniform(-800, 800, size=(n_edges, 2))
    geoms, us, vs = [], [], []
    for i in range(n_edges):
        nv = rng.integers(2, 6)
        steps = rng.normal(0, 60, size=(nv - 1, 2))
        xy = np.vstack([pts[i], pts[i] + np.cumsum(steps, axis=0)])
        geoms.append(line(*map(tuple, xy)))
        us.append(2 * i)
        vs.append(2 * i + 1)
    oneway = rng.random(n_edges) < 0.5
    return RoadGraph.from_tables(
        pd.DataFrame({"u": us, "v": vs, "geometry": geoms, "oneway": oneway})
    )


@pytest.mark.parametrize("seed", [0, 1])
def test_nearest_edges_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    g = random_graph(rng)
    n = 400
    qx = rng.uniform(-1000, 1000, n)
    qy = rng.uniform(-1000, 1000, n)
    radius = rng.uniform(5, 120, n)
    c = g.nearest_edges(qx, qy, radius)
    assert isinstance(c, Candidates)
    assert np.all(np.diff(c.point) >= 0)
    lines = shapely.linestrings(
        g.geom_xy, indices=np.repeat(np.arange(g.n_edges), np.diff(g.geom_offsets))
    )
    pts = shapely.points(qx, qy)
    d = shapely.distance(pts[:, None], lines[None, :])  # brute force, (n, E)
    want = {(p, e) for p, e in zip(*np.nonzero(d <= radius[:, None]), strict=True)}
    got = set(zip(c.point.tolist(), c.edge.tolist(), strict=True))
    # boundary ties within 1e-9 m may differ; there are none in random data
    assert got == want
    np.testing.assert_allclose(c.dist, d[c.point, c.edge], atol=1e-6)
    # projection point lies on the edge at the reported distance and offset
    proj = shapely.points(c.px, c.py)
    np.testing.assert_allclose(shapely.distance(proj, lines[c.edge]), 0, atol=1e-6)
    np.testing.assert_allclose(np.hypot(c.px - qx[c.point], c.py - qy[c.point]), c.dist, atol=1e-9)
    np.testing.assert_allclose(c.offset, shapely.line_locate_point(lines[c.edge], proj), atol=1e-6)
    # sorted by distance inside each point
    same = c.point[1:] == c.point[:-1]
    assert np.all(c.dist[1:][same] >= c.dist[:-1][same])
    # k limits to the nearest k
    ck = g.nearest_edges(qx, qy, radius, k=2)
    for p in np.unique(c.point)[:50]:
        full = c.edge[c.point == p]
        assert ck.edge[ck.point == p].tolist() == full[:2].tolist()


def test_nearest_edges_edge_cases():
    g = plus_graph()
    # a point far away: nothing; a NaN point: nothing; an empty query
    c = g.nearest_edges([1e6, np.nan, 10.0], [1e6, 0.0, 3.0], 20.0)
    assert set(c.point.tolist()) == {2}
    assert g.nearest_edges([], [], 10).point.size == 0
    # point 3 m north of the east arm at 10 m: both directions of that arm, dist 3
    x0, y0 = g.node_xy[g.node_index(0)]
    c = g.nearest_edges([x0 + 10], [y0 + 3], 4.0)
    assert sorted(g.edge_id[c.edge].tolist()) == [10, 51]
    np.testing.assert_allclose(c.dist, 3.0, atol=0.02)
    off = dict(zip(g.edge_id[c.edge].tolist(), c.offset.tolist(), strict=True))
    assert off[10] == pytest.approx(10, abs=0.1)
    assert off[51] == pytest.approx(g.edge_len_xy[g.edge_index(51)] - 10, abs=0.1)


def test_interpolate():
    g = plus_graph()
    e10, e20, e50 = g.edge_index([10, 20, 50])
    x0, y0 = g.node_xy[g.node_index(0)]
    x, y, h = g.interpolate([e10, e20, e10], [25.0, 40.0, 1e9])
    np.testing.assert_allclose(x[:2], [x0 + 25, x0], atol=0.5)
    np.testing.assert_allclose(y[:2], [y0, y0 + 40], atol=0.5)
    np.testing.assert_allclose(h[:2], [0.0, math.pi / 2], atol=0.01)
    # offsets are clipped: beyond the end -> v
    np.testing.assert_allclose([x[2], y[2]], g.node_xy[g.edge_v[e10]], atol=1e-9)
    # the bent spur: first leg north (50 m), then east
    L = g.edge_len_xy[e50]
    xs, ys, hs = g.interpolate(np.full(3, e50), [10.0, L - 10.0, L])
    assert hs[0] == pytest.approx(math.pi / 2, abs=0.01)
    assert hs[1] == pytest.approx(0.0, abs=0.01)
    np.testing.assert_allclose([xs[2], ys[2]], g.node_xy[g.edge_v[e50]], atol=1e-9)
    # consistency with nearest_edges: interpolating the offset gives the projection point
    rng = np.random.default_rng(3)
    rg = random_graph(rng, 100)
    c = rg.nearest_edges(rng.uniform(-900, 900, 300), rng.uniform(-900, 900, 300), 80)
    px, py, _ = rg.interpolate(c.edge, c.offset)
    np.testing.assert_allclose(px, c.px, atol=1e-6)
    np.testing.assert_allclose(py, c.py, atol=1e-6)


def test_to_networkx():
    g = plus_graph()
    nxg = g.to_networkx()
    assert nxg.number_of_nodes() == 6 and nxg.number_of_edges() == 9
    assert nxg.has_edge(1, 0, key=51) and not nxg.has_edge(5, 3)
    assert nxg.nodes[0]["traffic_signals"] and nxg.nodes[0]["road_count"] == 4
    assert nxg.edges[0, 1, 10]["maxspeed_kmh"] == 60.0


def test_fast_wkb_parser_matches_shapely():
    import pyarrow as pa

    from mapfeat.graph.roadgraph import _fast_wkb_lines

    rng = np.random.default_rng(5)
    lines = [LineString(rng.uniform(-50, 50, size=(rng.integers(2, 7), 2))) for _ in range(200)]
    wkb = [shapely.to_wkb(g, byte_order=1) for g in lines]
    want, idx = shapely.get_coordinates(np.array(lines), return_index=True)
    for values in (
        np.array(wkb, dtype=object),
        pa.array(wkb, pa.binary()),
        pa.chunked_array([wkb[:50], wkb[50:]]),
    ):
        coords, counts = _fast_wkb_lines(values)
        np.testing.assert_array_equal(coords, want)
        np.testing.assert_array_equal(counts, np.bincount(idx))
    # big-endian, 3-D or a point: not handled here (shapely fallback)
    assert _fast_wkb_lines(np.array([shapely.to_wkb(lines[0], byte_order=0)], dtype=object)) is None
    assert (
        _fast_wkb_lines(
            np.array([shapely.to_wkb(LineString([(0, 0, 1), (1, 1, 1)]))], dtype=object)
        )
        is None
    )
    assert _fast_wkb_lines(np.array([shapely.to_wkb(shapely.Point(0, 0))], dtype=object)) is None
    # from_tables gives the same graph through both paths
    df = pd.DataFrame(
        {"u": [1, 2], "v": [2, 3], "geometry": [line((0, 0), (10, 0)), line((10, 0), (10, 10))]}
    )
    a = RoadGraph.from_tables(df)
    b = RoadGraph.from_tables(
        df.assign(geometry=[shapely.to_wkb(g, byte_order=0) for g in df["geometry"]])
    )
    c = RoadGraph.from_tables(df.assign(geometry=[shapely.to_wkb(g) for g in df["geometry"]]))
    np.testing.assert_array_equal(a.geom_lonlat, b.geom_lonlat)
    np.testing.assert_array_equal(a.geom_lonlat, c.geom_lonlat)


def test_failed_save_leaves_nothing(tmp_path, monkeypatch):
    import mapfeat.graph.geoparquet as gp

    g = plus_graph()

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(gp, "write_geoparquet", boom)
    with pytest.raises(OSError, match="disk full"):
        g.save(tmp_path / "a" / "b" / "graph")
    assert list(tmp_path.iterdir()) == []


def test_reverse_edge_id_column_is_checked():
    a = line((0, 0), (50, 0))
    b = line((50, 0), (0, 0))
    c = line((50, 0), (25, 10), (0, 0))
    ok = pd.DataFrame(
        {"edge_id": [7, 9], "u": [1, 2], "v": [2, 1], "geometry": [a, b], "reverse_edge_id": [9, 7]}
    )
    g = RoadGraph.from_tables(ok)
    assert g.edge_reverse.tolist() == [1, 0]
    with pytest.raises(EdgesFileError, match="not an edge_id"):
        RoadGraph.from_tables(ok.assign(reverse_edge_id=[9, 8]))
    with pytest.raises(EdgesFileError, match="not this one reversed"):
        RoadGraph.from_tables(ok.assign(geometry=[a, c]))
    # large ids survive exactly (no float round trip)
    big = 2**62 + 1
    g = RoadGraph.from_tables(
        ok.assign(
            edge_id=[big, big + 2],
            reverse_edge_id=[big + 2, big],
            osm_way_id=pd.array([big, None], dtype="Int64"),
        )
    )
    assert g.edge_id.tolist() == [big, big + 2] and g.edge_reverse.tolist() == [1, 0]
    assert g.edge_osm_way_id.tolist() == [big, -1]


@pytest.mark.parametrize(
    ("values", "expected"),
    [
        ([True, False], [True, False]),
        (pd.array([True, None], dtype="boolean"), [True, False]),
        (["yes", "no"], [True, False]),
        ([1, 0], [True, False]),
        ([1.0, float("nan")], [True, False]),
        (["true", None], [True, False]),
    ],
)
def test_oneway_column_forms(values, expected):
    df = pd.DataFrame(
        {"u": [1, 2], "v": [2, 3], "geometry": [line((0, 0), (10, 0)), line((10, 0), (20, 0))]}
    )
    g = RoadGraph.from_tables(df.assign(oneway=values))
    assert g.edge_oneway[:2].tolist() == expected
    assert g.n_edges == 2 + expected.count(False)


@pytest.mark.parametrize("bad", [[-1, 1], ["-1", "yes"], ["sometimes", "yes"]])
def test_oneway_column_rejects_non_booleans(bad):
    df = pd.DataFrame(
        {"u": [1, 2], "v": [2, 3], "geometry": [line((0, 0), (10, 0)), line((10, 0), (20, 0))]}
    )
    with pytest.raises(EdgesFileError, match="row 0: column 'oneway': not a boolean"):
        RoadGraph.from_tables(df.assign(oneway=bad))
