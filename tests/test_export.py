"""``mapfeat export``: Drive360 CSV (round trip through ``import drive360``), GeoJSON, GPX."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from mapfeat.cli import main
from mapfeat.io import read_gps
from mapfeat.io.drive360 import DRIVE360_FEATURES
from mapfeat.store import Store, ingest

DRIVE = "00000042"  # must stay a string, zeros included, through CSV and back
T0 = pd.Timestamp("2024-05-01T08:00:00Z")
N = 30  # 3 s of 0.1 s steps


def _ts(seconds) -> pd.Series:
    return pd.Series(T0 + pd.to_timedelta(np.asarray(seconds, dtype=float), unit="s")).astype(
        "datetime64[us, UTC]"
    )


@pytest.fixture()
def store(tmp_path) -> Store:
    """A store with one drive's logs, match and features, written by hand."""
    st = Store(tmp_path / "store")
    fix_t = np.array([0.0, 1.0, 2.0, 3.0])
    lat = 47.0 + np.array([0.0, 1e-4, 2e-4, 3e-4])
    st.write(
        "gps",
        DRIVE,
        pd.DataFrame({"ts": _ts(fix_t), "lat": lat + 2e-6, "lon": 8.0, "speed_kmh": 40.0}),
        {},
    )
    st.write(
        "matched",
        DRIVE,
        pd.DataFrame(
            {
                "ts": _ts(fix_t),
                "edge_id": [5, 5, 6, 6],
                "offset_m": [1.0, 12.0, 2.0, 13.0],
                "snap_lat": lat,
                "snap_lon": 8.0,
                "dist_m": 0.2,
                "segment": np.int32(0),
                "prob": 0.9,
            }
        ),
        {},
    )
    st.write(
        "route",
        DRIVE,
        pd.DataFrame({"segment": [0, 0], "seq": [0, 1], "edge_id": [5, 6]}).astype(
            {"segment": "int32", "seq": "int32"}
        ),
        {},
    )
    can_t = np.arange(0, 3.0, 0.05)
    st.write(
        "can",
        DRIVE,
        pd.DataFrame(
            {"ts": _ts(can_t), "steering_deg": np.round(can_t * 10, 2), "speed_kmh": 40.0 + can_t}
        ),
        {},
    )
    step = np.arange(N) * 0.1
    rng = np.random.default_rng(3)
    feats = pd.DataFrame(
        {
            "ts": _ts(step),
            "segment": np.int32(0),
            "s_m": step * 11.0,
            "edge_id": 5,
            "dist_intersection_m": np.where(step < 2, 60 - step * 11, np.nan),
            "dist_traffic_light_m": np.nan,
            "dist_pedestrian_crossing_m": 33.25,
            "dist_yield_sign_m": np.where(step > 1, 100.5, np.nan),
            "speed_limit_kmh": 50.0,
            "free_flow_speed_kmh": 43.75,
            "curvature_1pm": rng.uniform(0, 0.02, N),
            "turn_number": pd.array([2] * 20 + [None] * 10, dtype="Int16"),
            "our_road_heading_deg": -87.5,
            "other_roads_heading_deg": [[92.5, 180.0]] * 10 + [[]] * 10 + [None] * 10,
            "future_heading_1m_deg": rng.uniform(-5, 5, N),
            "future_heading_5m_deg": rng.uniform(-10, 10, N),
            "future_heading_10m_deg": rng.uniform(-20, 20, N),
            "future_heading_20m_deg": rng.uniform(-40, 40, N),
            "future_heading_50m_deg": rng.uniform(-90, 90, N),
        }
    )
    st.write("features", DRIVE, feats, {})
    return st


def test_drive360_round_trip(tmp_path, store, capsys):
    out = tmp_path / "d360.csv"
    assert (
        main(
            [
                "export",
                "--store",
                str(store.root),
                "--drive",
                DRIVE,
                "--format",
                "drive360",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert f"export: wrote {out}" in capsys.readouterr().out
    csv = pd.read_csv(out, dtype={"chapter": str})
    # the columns a Drive360 loader reads, at 10 Hz
    for col in (
        "chapter",
        "cameraFront",
        "canSteering",
        "canSpeed",
        "hereMmLatitude",
        "hereMmLongitude",
        *DRIVE360_FEATURES,
    ):
        assert col in csv.columns
    assert len(csv) == N and (csv["chapter"] == DRIVE).all()
    # CAN at or before each step; positions interpolated between matched fixes
    np.testing.assert_allclose(csv["canSteering"], np.round(np.arange(N) * 0.1 * 10, 2), atol=1e-9)
    np.testing.assert_allclose(
        csv["hereMmLatitude"].iloc[[0, 5, 10]], [47.0, 47.00005, 47.0001], atol=1e-12
    )
    # import it back, ingest, and compare with the features written
    assert main(["import", "drive360", str(out), "--out", str(tmp_path / "src")]) == 0
    rows = ingest(tmp_path / "src", tmp_path / "store2", workers=1)
    assert rows[0]["drive_id"] == DRIVE and rows[0]["status"] == "ok"
    st2 = Store(tmp_path / "store2")
    ref = pd.read_parquet(
        tmp_path / "store2" / "features" / "drive360" / f"drive_id={DRIVE}" / "part-0.parquet"
    )
    orig = store.read("features", DRIVE)
    assert ref["ts"].tolist() == orig["ts"].tolist()  # the ts column keeps the clock
    for col in DRIVE360_FEATURES.values():
        a, b = ref[col], orig[col]
        if col == "other_roads_heading_deg":
            assert [None if v is None else list(v) for v in a] == [
                None if v is None else list(v) for v in b
            ]
        else:
            assert a.isna().tolist() == b.isna().tolist(), col
            np.testing.assert_array_equal(a.dropna().to_numpy(), b.dropna().to_numpy(), err_msg=col)
    ref_file = (
        tmp_path / "store2" / "features" / "drive360" / f"drive_id={DRIVE}" / "part-0.parquet"
    )
    assert str(pq.read_schema(ref_file).field("turn_number").type) == "int16"  # as in features
    can = st2.read("can", DRIVE)
    np.testing.assert_allclose(can["steering_deg"], csv["canSteering"])


def test_drive360_export_needs_features(tmp_path, store, capsys):
    store.write("gps", "nofeat", pd.DataFrame({"ts": _ts([0.0]), "lat": [1.0], "lon": [2.0]}), {})
    rc = main(
        [
            "export",
            "--store",
            str(store.root),
            "--drive",
            "nofeat",
            "--format",
            "drive360",
            "--out",
            str(tmp_path / "x.csv"),
        ]
    )
    assert (
        rc == 2
        and "drive 'nofeat': no features in the store (run mapfeat extract)"
        in capsys.readouterr().err
    )
    rc = main(
        [
            "export",
            "--store",
            str(store.root),
            "--drive",
            "nope",
            "--format",
            "gpx",
            "--out",
            str(tmp_path / "x.gpx"),
        ]
    )
    assert rc == 2 and "no drive 'nope' in the store" in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists() and not (tmp_path / "x.gpx").exists()


def test_geojson_route_and_fixes(tmp_path, store):
    out = tmp_path / "d.geojson"
    assert (
        main(
            [
                "export",
                "--store",
                str(store.root),
                "--drive",
                DRIVE,
                "--format",
                "geojson",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    doc = json.loads(out.read_text())
    assert doc["type"] == "FeatureCollection"
    lines = [f for f in doc["features"] if f["geometry"]["type"] == "LineString"]
    points = [f for f in doc["features"] if f["geometry"]["type"] == "Point"]
    assert len(lines) == 1 and len(points) == 4
    assert lines[0]["geometry"]["coordinates"] == [[8.0, 47.0 + k * 1e-4] for k in range(4)]
    gps = store.read("gps", DRIVE)
    assert [p["geometry"]["coordinates"] for p in points] == gps[["lon", "lat"]].to_numpy().tolist()
    assert [p["properties"]["edge_id"] for p in points] == [5, 5, 6, 6]
    assert points[0]["properties"]["ts"] == "2024-05-01T08:00:00.000000Z"


def test_gpx_export_reads_back_as_the_fixes(tmp_path, store):
    d = tmp_path / "out"  # a new path without a suffix: a folder, one file per drive
    assert main(["export", "--store", str(store.root), "--format", "gpx", "--out", str(d)]) == 0
    path = d / f"{DRIVE}.gpx"
    df, counts = read_gps(path)  # the track: the fixes (the matched route is an <rte>)
    gps = store.read("gps", DRIVE)
    assert df["ts"].tolist() == gps["ts"].tolist()
    np.testing.assert_allclose(df["lat"], gps["lat"], atol=1e-8)
    assert counts["naive_ts"] == 0
    assert path.read_text().count("<rtept") == 4


def test_geojson_route_follows_the_graph(tmp_path, store):
    import shapely

    from mapfeat.graph import RoadGraph

    a, b, c = (8.0, 47.0), (8.0, 47.00015), (8.0005, 47.0003)  # edge 6 bends
    edges = pd.DataFrame(
        [
            {"edge_id": 5, "u": 0, "v": 1, "geometry": shapely.LineString([a, b]), "oneway": True},
            {
                "edge_id": 6,
                "u": 1,
                "v": 2,
                "geometry": shapely.LineString([b, (8.0, 47.0003), c]),
                "oneway": True,
            },
        ]
    ).assign(highway="residential")
    RoadGraph.from_tables(edges).save(tmp_path / "g")
    out = tmp_path / "d.geojson"
    argv = ["export", "--store", str(store.root), "--format", "geojson", "--out", str(out)]
    assert main([*argv, "--graph", str(tmp_path / "g")]) == 0
    (line,) = [
        f for f in json.loads(out.read_text())["features"] if f["geometry"]["type"] == "LineString"
    ]
    assert line["properties"]["geometry_from"] == "graph"
    np.testing.assert_allclose(
        line["geometry"]["coordinates"], [a, b, (8.0, 47.0003), c], atol=1e-9
    )
