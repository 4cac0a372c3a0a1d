"""``--edges`` import (GeoParquet, GeoJSON, GeoJSON lines), the edge-id rule, GeoParquet
metadata, and the Kubička arcs keeping their ids."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import shapely
from shapely.geometry import LineString

from mapfeat.cli import main
from mapfeat.errors import EdgesFileError
from mapfeat.graph import RoadGraph, import_edges, read_kubicka_graph
from mapfeat.graph.geoparquet import write_geoparquet
from mapfeat.graph.kubicka import kubicka_to_graph

FEATURES = [
    {"u": 1, "v": 2, "edge_id": 100, "oneway": True, "highway": "primary", "maxspeed_kmh": 60},
    {"u": 2, "v": 3, "edge_id": 7, "oneway": False, "highway": "residential"},
    {"u": 3, "v": 1, "edge_id": 55, "highway": "residential", "length_m": 999.0},
]
COORDS = [
    [[8.0, 47.0], [8.001, 47.0]],
    [[8.001, 47.0], [8.001, 47.001], [8.0015, 47.0012]],
    [[8.0015, 47.0012], [8.0, 47.0]],
]


def feature(props, coords):
    return {
        "type": "Feature",
        "properties": props,
        "geometry": {"type": "LineString", "coordinates": coords},
    }


def write_all(tmp_path):
    fc = {
        "type": "FeatureCollection",
        "features": [feature(p, c) for p, c in zip(FEATURES, COORDS, strict=True)],
    }
    gj = tmp_path / "e.geojson"
    gj.write_text(json.dumps(fc))
    gjl = tmp_path / "e.geojsonl"
    gjl.write_text("\n".join(json.dumps(f) for f in fc["features"]) + "\n")
    df = pd.DataFrame(FEATURES)
    t = pa.Table.from_pandas(df, preserve_index=False).append_column(
        "geometry", pa.array([shapely.to_wkb(LineString(c)) for c in COORDS], pa.binary())
    )
    gp = tmp_path / "e.parquet"
    write_geoparquet(t, gp, ["LineString"])
    return {"geojson": gj, "geojsonl": gjl, "geoparquet": gp}


@pytest.mark.parametrize("kind", ["geojson", "geojsonl", "geoparquet"])
def test_import_keeps_ids_and_adds_reverse(tmp_path, kind):
    path = write_all(tmp_path)[kind]
    g = import_edges(path)
    # the given ids, then one reverse edge for each row with oneway false / missing
    assert g.edge_id.tolist() == [100, 7, 55, 101, 102]
    i7, i101, i55, i102 = g.edge_index([7, 101, 55, 102])
    assert g.edge_reverse[i7] == i101 and g.edge_reverse[i55] == i102
    assert g.edge_reverse[g.edge_index(100)] == -1
    assert (g.node_id[g.edge_u[i101]], g.node_id[g.edge_v[i101]]) == (3, 2)
    assert g.edge_length[i55] == 999.0 and g.edge_length[i102] == 999.0  # given length kept
    from pyproj import Geod

    assert g.edge_length[g.edge_index(100)] == pytest.approx(
        Geod(ellps="WGS84").inv(8.0, 47.0, 8.001, 47.0)[2]
    )
    assert g.edge_maxspeed[g.edge_index(100)] == 60.0 and math.isnan(g.edge_maxspeed[i7])
    assert g.meta["counts"]["reverse_edges_added"] == 2
    # via the CLI, then reloaded: same ids
    out = tmp_path / "g"
    assert main(["graph", "--edges", str(path), "--out", str(out)]) == 0
    h = RoadGraph.load(out)
    assert h.edge_id.tolist() == g.edge_id.tolist()
    assert h.edge_reverse.tolist() == g.edge_reverse.tolist()


def test_edges_without_edge_id_get_row_numbers(tmp_path):
    p = tmp_path / "e.geojson"
    feats = [
        feature({"u": 5, "v": 6, "oneway": True}, COORDS[0]),
        feature({"u": 6, "v": 7, "oneway": "yes"}, COORDS[1]),
    ]
    p.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    g = import_edges(p)
    assert g.edge_id.tolist() == [0, 1] and g.edge_oneway.all()


@pytest.mark.parametrize(
    ("geometry", "msg"),
    [
        ({"type": "Point", "coordinates": [8, 47]}, "Point, not a LineString"),
        (None, "no geometry"),
    ],
)
def test_bad_geometry(tmp_path, geometry, msg):
    p = tmp_path / "e.geojson"
    f = {"type": "Feature", "properties": {"u": 1, "v": 2}, "geometry": geometry}
    p.write_text(json.dumps({"type": "FeatureCollection", "features": [f]}))
    with pytest.raises(EdgesFileError, match=msg):
        import_edges(p)


def test_projected_crs_is_reprojected(tmp_path, capsys):
    # Swiss LV95: E 2600000 N 1200000 is its origin, the old observatory of Bern,
    # 46 57' 3.9" N 7 26' 19.1" E; 100 m east of it is 100 m of road
    line = LineString([(2_600_000, 1_200_000), (2_600_100, 1_200_000)])
    t = pa.table({"u": [1], "v": [2], "geometry": [shapely.to_wkb(line)]})
    md = {
        b"geo": json.dumps(
            {
                "version": "1.1.0",
                "primary_column": "geometry",
                "columns": {
                    "geometry": {
                        "encoding": "WKB",
                        "geometry_types": ["LineString"],
                        "crs": "EPSG:2056",
                    }
                },
            }
        ).encode()
    }
    p = tmp_path / "e.parquet"
    pq.write_table(t.replace_schema_metadata(md), p)
    g = import_edges(p)
    lon, lat = g.node_lonlat[g.node_index(1)]
    assert lat == pytest.approx(46 + 57 / 60 + 3.9 / 3600, abs=3e-5)
    assert lon == pytest.approx(7 + 26 / 60 + 19.1 / 3600, abs=3e-5)
    assert g.edge_length[0] == pytest.approx(100.0, rel=2e-3)  # LV95 scale error < 0.2 %
    assert g.meta["source"]["crs"] == "EPSG:2056" and g.meta["source"]["reprojected"]
    assert main(["graph", "--edges", str(p), "--out", str(tmp_path / "g"), "--quiet"]) == 0
    assert "reprojected from EPSG:2056 to WGS84" in capsys.readouterr().out
    md[b"geo"] = md[b"geo"].replace(b"EPSG:2056", b"EPSG:999999")
    pq.write_table(t.replace_schema_metadata(md), p)
    with pytest.raises(EdgesFileError, match="unknown CRS"):
        import_edges(p)


def test_geoparquet_metadata_is_valid_1_1(tmp_path):
    g = import_edges(write_all(tmp_path)["geojson"])
    g.save(tmp_path / "g")
    for name, gtype in (("edges", "LineString"), ("nodes", "Point")):
        f = pq.ParquetFile(tmp_path / "g" / f"{name}.parquet")
        geo = json.loads(f.schema_arrow.metadata[b"geo"])
        # GeoParquet 1.1: required keys, WKB in a binary column, types, crs as PROJJSON
        assert geo["version"] == "1.1.0" and geo["primary_column"] == "geometry"
        col = geo["columns"]["geometry"]
        assert col["encoding"] == "WKB" and col["geometry_types"] == [gtype]
        assert f.schema_arrow.field("geometry").type == pa.binary()
        assert (
            f.schema.column(f.schema_arrow.get_field_index("geometry")).physical_type
            == "BYTE_ARRAY"
        )
        from pyproj import CRS

        assert CRS.from_json_dict(col["crs"]).to_epsg() == 4326
        geoms = shapely.from_wkb(f.read().column("geometry").to_pylist())
        assert np.allclose(col["bbox"], shapely.total_bounds(geoms))
        assert col["edges"] == "planar"


def test_kubicka_arcs_keep_ids(tmp_path, shared_data):
    track = shared_data / "kubicka2015-dev" / "00000003"
    edges, nodes = read_kubicka_graph(track)
    arcs = np.loadtxt(track / "00000003.arcs", dtype=np.int64, ndmin=2)
    xy = np.loadtxt(track / "00000003.nodes", ndmin=2)
    assert len(edges) == len(arcs)
    # to GeoJSON lines and to GeoParquet, then through the --edges CLI path
    gjl = tmp_path / "arcs.geojsonl"
    with open(gjl, "w") as fh:
        for row in edges.itertuples():
            props = {"edge_id": int(row.edge_id), "u": int(row.u), "v": int(row.v), "oneway": True}
            fh.write(json.dumps(feature(props, np.asarray(row.geometry.coords).tolist())) + "\n")
    t = pa.table(
        {
            "edge_id": edges["edge_id"].to_numpy(),
            "u": edges["u"].to_numpy(),
            "v": edges["v"].to_numpy(),
            "oneway": edges["oneway"].to_numpy(),
            "geometry": pa.array(
                shapely.to_wkb(edges["geometry"].to_numpy()).tolist(), pa.binary()
            ),
        }
    )
    gp = tmp_path / "arcs.parquet"
    write_geoparquet(t, gp, ["LineString"])
    for src in (gjl, gp):
        out = tmp_path / f"g_{src.suffix[1:]}"
        assert main(["graph", "--edges", str(src), "--out", str(out), "--quiet"]) == 0
        g = RoadGraph.load(out)
        # oneway arcs: no reverse added; a few arcs are exact duplicates of another arc
        # (parallel roads): each duplicate is cut in two at a new node in its middle
        dup = len(arcs) - len({(int(a), int(b)) for a, b in arcs})
        assert dup == 6
        assert g.n_edges == len(arcs) + dup
        assert g.meta["counts"]["parallel_roads_split"] == dup // 2  # twins once
        idx = g.edge_index(np.arange(len(arcs)))
        assert (idx >= 0).all()
        np.testing.assert_array_equal(g.node_id[g.edge_u[idx]], arcs[:, 0])
        whole = g.node_id[g.edge_v[idx]] >= 0  # a cut arc's first piece ends at a new node
        assert (~whole).sum() == dup
        np.testing.assert_array_equal(g.node_id[g.edge_v[idx]][whole], arcs[whole, 1])
        assert not np.any(g.edge_u == g.edge_v)
        np.testing.assert_allclose(g.geom_lonlat[g.geom_offsets[idx]], xy[arcs[:, 0]], atol=1e-9)
    # opposite arcs are paired as the two directions of one road
    pairs = {(int(a), int(b)) for a, b in arcs}
    g = kubicka_to_graph(track)  # arcs as they are: one edge per arc
    assert g.n_edges == len(arcs)
    has_opp = np.array([(int(b), int(a)) in pairs for a, b in arcs])
    assert ((g.edge_reverse >= 0) <= has_opp).all()
    assert (g.edge_reverse >= 0).sum() > 0.9 * has_opp.sum()


def test_saved_tables_match_checked_in_schemas(tmp_path):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "data" / "schemas"
    types = {
        "int64": pa.int64(),
        "int32": pa.int32(),
        "int16": pa.int16(),
        "float64": pa.float64(),
        "float32": pa.float32(),
        "bool": pa.bool_(),
        "string": pa.string(),
        "binary": pa.binary(),
    }
    g = import_edges(write_all(tmp_path)["geojson"])
    out = g.save(tmp_path / "g")
    for table in ("edges", "nodes"):
        spec = json.loads((root / f"{table}.json").read_text())
        assert spec["table"] == table and spec["version"] == 1
        schema = pq.read_schema(out / f"{table}.parquet")
        assert schema.names == [f["name"] for f in spec["fields"]]
        data = pq.read_table(out / f"{table}.parquet")
        for f in spec["fields"]:
            assert schema.field(f["name"]).type == types[f["type"]], f["name"]
            if not f["nullable"]:
                assert data.column(f["name"]).null_count == 0, f["name"]
            assert f["description"]


@pytest.mark.parametrize(
    ("change", "msg"),
    [
        (lambda g: g.pop("version"), "missing 'version'"),
        (lambda g: g.update(primary_column="geom"), "primary_column"),
        (lambda g: g["columns"]["geometry"].update(encoding="WKT"), "encoding"),
        (
            lambda g: g["columns"]["geometry"].update(geometry_types=["Curve"]),
            "unknown geometry type",
        ),
        (
            lambda g: g["columns"]["geometry"].update(geometry_types=["Point", "Point"]),
            "duplicates",
        ),
        (lambda g: g["columns"]["geometry"].update(bbox=[0, 1]), "bbox"),
        (lambda g: g["columns"]["geometry"].update(edges="curved"), "edges"),
    ],
)
def test_bad_geo_metadata_is_refused(tmp_path, change, msg):
    from mapfeat.errors import InputError
    from mapfeat.graph.geoparquet import geo_metadata, read_geoparquet

    t = pa.table(
        {"u": [1], "v": [2], "geometry": [shapely.to_wkb(LineString([(8, 47), (8.001, 47)]))]}
    )
    geo = geo_metadata(t, "geometry", ["LineString"])
    change(geo)
    p = tmp_path / "e.parquet"
    pq.write_table(t.replace_schema_metadata({b"geo": json.dumps(geo).encode()}), p)
    with pytest.raises(InputError, match=msg):
        read_geoparquet(p)
    with pytest.raises(EdgesFileError, match=msg):
        import_edges(p)


def test_import_with_nodes_file_carries_tags(tmp_path):
    edges = write_all(tmp_path)["geojson"]
    nodes = tmp_path / "n.geojson"
    pts = [
        {
            "type": "Feature",
            "properties": {"node_id": 2, "traffic_signals": True, "crossing": "yes"},
            "geometry": {"type": "Point", "coordinates": [8.001, 47.0]},
        },
        {
            "type": "Feature",
            "properties": {"node_id": 3, "give_way": True},
            "geometry": {"type": "Point", "coordinates": [8.0015, 47.0012]},
        },
    ]
    nodes.write_text(json.dumps({"type": "FeatureCollection", "features": pts}))
    out = tmp_path / "g"
    assert (
        main(["graph", "--edges", str(edges), "--nodes", str(nodes), "--out", str(out), "--quiet"])
        == 0
    )
    g = RoadGraph.load(out)
    i1, i2, i3 = g.node_index([1, 2, 3])
    assert g.node_traffic_signals.tolist() == [False, True, False]
    assert g.node_crossing[i2] and not g.node_crossing[i1]
    assert g.node_give_way[i3] and not g.node_stop.any()
    # the intersection count sees 3 two-way or one-way roads meeting in a triangle: 2 each
    assert g.node_road_count.tolist() == [2, 2, 2]
