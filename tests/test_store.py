"""The feature store: schemas, atomic writes, manifests, views, ingest, query."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from mapfeat.cli import main
from mapfeat.errors import InputError, SchemaError, StoreError
from mapfeat.store import Store, ingest, load_schema, open_store
from mapfeat.store.schemas import SCHEMA_DIR, TABLES

T0 = pd.Timestamp("2024-05-01T08:00:00", tz="UTC")
SPEC_FEATURES = [
    "dist_intersection_m",
    "dist_traffic_light_m",
    "dist_pedestrian_crossing_m",
    "dist_yield_sign_m",
    "speed_limit_kmh",
    "free_flow_speed_kmh",
    "curvature_1pm",
    "turn_number",
    "our_road_heading_deg",
    "other_roads_heading_deg",
    "future_heading_1m_deg",
    "future_heading_5m_deg",
    "future_heading_10m_deg",
    "future_heading_20m_deg",
    "future_heading_50m_deg",
]
ALL_VIEWS = [*TABLES, "samples", "scenario_a", "scenario_b", "scenario_c"]


def _secs(ts: pd.Series) -> list[float]:
    return [round(x, 6) for x in (ts - T0).dt.total_seconds().tolist()]


def _features(n: int, step_s: float = 0.1, **cols) -> pd.DataFrame:
    df = pd.DataFrame(
        {
            "ts": T0 + pd.to_timedelta(np.arange(n) * step_s, unit="s"),
            "segment": 0,
            "s_m": np.arange(n, dtype=float),
        }
    )
    for k, v in cols.items():
        df[k] = v
    return df


def _snapshot(root: Path) -> dict[str, tuple[int, int, bytes]]:
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.stat()
        out[str(p.relative_to(root))] = (
            (st.st_ino, st.st_mtime_ns, p.read_bytes()) if p.is_file() else (0, 0, b"dir")
        )
    return out


# --------------------------------------------------------------------------- schemas
def test_schema_files_load_and_features_are_spec():
    for table in TABLES:
        schema = load_schema(table)
        doc = json.loads((SCHEMA_DIR / f"{table}.json").read_text())
        assert doc["table"] == table and doc["version"] >= 1
        assert schema.names == [f["name"] for f in doc["fields"]]
        assert schema.field("drive_id").type == pa.string()
    feats = load_schema("features")
    assert feats.names == [
        "drive_id",
        "ts",
        "segment",
        "s_m",
        "edge_id",
        *SPEC_FEATURES,
        "free_flow_source",
    ]
    assert feats.field("turn_number").type == pa.int16()
    assert feats.field("other_roads_heading_deg").type == pa.list_(pa.float32())
    assert feats.field("ts").type == pa.timestamp("us", tz="UTC")
    assert load_schema("matched").field("edge_id").nullable


# ------------------------------------------------------------------------ write/read
def test_relative_store_root_writes_reads_and_records_errors(tmp_path, monkeypatch):
    """A store given as a relative path (the demo's default) works like an absolute one."""
    monkeypatch.chdir(tmp_path)
    store = Store("rel/st")
    df = _features(3)
    path = store.write("features", "d1", df, {"fingerprint": "fp"})
    assert path.resolve() == (tmp_path / "rel/st/features/v2/drive_id=d1/part-0.parquet")
    assert len(store.read("features", "d1")) == 3
    store.record_error("ingest", "d2", "bad file")
    assert store.errors("ingest")["drive_id"].tolist() == ["d2"]
    assert not list((tmp_path / "rel").rglob("*.tmp"))


def test_write_read_roundtrip(tmp_path):
    store = Store(tmp_path / "st")
    df = _features(5, other_roads_heading_deg=[[90.0, -90.0], None, [], [1.5], [2.0]])
    df["edge_id"] = pd.array([7, None, 7, 8, 8], dtype="Int64")
    df["turn_number"] = [1, 1, 0, 2, 2]
    path = store.write("features", "00000042", df.iloc[::-1], {"fingerprint": "fp1"})
    assert path == tmp_path / "st/features/v2/drive_id=00000042/part-0.parquet"
    # the file itself: zstd, drive_id inside as a string, sorted by ts, schema embedded
    meta = pq.ParquetFile(path).metadata
    assert meta.row_group(0).column(0).compression == "ZSTD"
    raw = pq.read_table(path)
    assert raw.column("drive_id").to_pylist() == ["00000042"] * 5
    assert raw.schema.metadata[b"mapfeat.table"] == b"features"
    back = store.read("features", "00000042")
    assert str(back["ts"].dtype) == "datetime64[us, UTC]"
    assert _secs(back["ts"]) == [0.0, 0.1, 0.2, 0.3, 0.4]
    assert back["drive_id"].tolist() == ["00000042"] * 5
    assert back["edge_id"].tolist()[:2] == [7, pd.NA]
    assert back["other_roads_heading_deg"].iloc[0].tolist() == [90.0, -90.0]
    assert back["dist_intersection_m"].isna().all()  # missing nullable column -> NULL
    assert store.drive_ids("features") == ["00000042"]
    assert store.drive_ids("gps") == []
    man = json.loads((path.parent / "_manifest.json").read_text())
    assert man["fingerprint"] == "fp1" and man["rows"] == 5 and man["table"] == "features"
    assert store.manifest("features", "00000042")["fingerprint"] == "fp1"


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"bogus": 1}, "columns not in schema features v1: bogus"),
        ({"segment": None}, "missing required column 'segment'"),
        ({"turn_number": 1.5}, "cannot cast"),
        ({"drive_id": "other"}, "ids other than"),
    ],
)
def test_write_rejects_bad_frames(tmp_path, bad, match):
    store = Store(tmp_path)
    df = _features(3)
    for k, v in bad.items():
        if v is None:
            df = df.drop(columns=k)
        else:
            df[k] = v
    with pytest.raises((SchemaError, StoreError), match=match):
        store.write("features", "d1", df, {})
    assert not any(tmp_path.rglob("*.parquet"))


def test_write_rejects_nulls_and_naive_ts_is_utc(tmp_path):
    store = Store(tmp_path)
    df = pd.DataFrame({"ts": pd.to_datetime([1, 2], unit="s"), "lat": [1.0, np.nan], "lon": 2.0})
    with pytest.raises(SchemaError, match="row 1: NULL in non-nullable column 'lat'"):
        store.write("gps", "d", df, {})
    df["lat"] = 1.0
    store.write("gps", "d", df, {})
    assert store.read("gps", "d")["ts"].iloc[0] == pd.Timestamp(1, unit="s", tz="UTC")


@pytest.mark.parametrize("drive_id", ["../x", "/abs", "a/b", "a\x00b", "..", ".hidden", "", 42])
def test_unsafe_drive_ids_never_escape(tmp_path, drive_id):
    root = tmp_path / "st"
    store = Store(root)
    df = pd.DataFrame({"ts": [T0], "lat": [1.0], "lon": [2.0]})
    with pytest.raises(InputError, match="drive id"):
        store.write("gps", drive_id, df, {})
    with pytest.raises(InputError):
        store.record_error("ingest", drive_id, "x")
    assert sorted(p.name for p in tmp_path.rglob("*")) == []


def test_failed_write_leaves_store_as_before(tmp_path, monkeypatch):
    store = Store(tmp_path / "st")
    store.write(
        "gps", "a", pd.DataFrame({"ts": [T0], "lat": [1.0], "lon": [2.0]}), {"fingerprint": "1"}
    )
    before = _snapshot(store.root)
    real = pq.write_table

    def half_then_fail(table, where, **kw):
        real(table.slice(0, 1), where, **kw)  # bytes hit the temp file ...
        where.write(b"\x00" * 100)
        raise OSError(28, "No space left on device")  # ... then the disk fills up

    monkeypatch.setattr(pq, "write_table", half_then_fail)
    new = pd.DataFrame(
        {"ts": [T0, T0 + pd.Timedelta(1, "s")], "lat": [5.0, 6.0], "lon": [2.0, 2.0]}
    )
    for drive in ("a", "b"):  # replacing a partition, and creating a new one
        with pytest.raises(StoreError, match="No space left"):
            store.write("gps", drive, new, {"fingerprint": "2"})
    assert _snapshot(store.root) == before
    monkeypatch.undo()
    assert store.read("gps", "a")["lat"].tolist() == [1.0]
    assert open_store(store.root).execute("select count(*) from gps").fetchone() == (1,)


def test_fingerprint_and_is_current(tmp_path):
    store = Store(tmp_path)
    a = store.fingerprint({"x": 1, "p": {"b": 2, "a": [1, 2]}, "path": Path("/q")})
    b = store.fingerprint({"path": Path("/q"), "p": {"a": [1, 2], "b": 2}, "x": 1})
    assert a == b and a.startswith("sha256:")
    assert store.fingerprint({"x": 2}) != store.fingerprint({"x": 1})
    assert not store.is_current("gps", "d", a)
    store.write(
        "gps", "d", pd.DataFrame({"ts": [T0], "lat": [1.0], "lon": [2.0]}), {"fingerprint": a}
    )
    assert store.is_current("gps", "d", a)
    assert not store.is_current("gps", "d", store.fingerprint({"x": 2}))


def test_errors_record_and_clear(tmp_path):
    store = Store(tmp_path)
    store.record_error("match", "d1", "no candidate\nwithin 50 m")
    store.record_error("match", "d1", "second try failed")  # replaces
    store.record_error("extract", "d2", "boom")
    rows = (
        open_store(tmp_path)
        .execute("select stage, drive_id, reason from errors order by stage")
        .fetchall()
    )
    assert rows == [("extract", "d2", "boom"), ("match", "d1", "second try failed")]
    assert store.drive_ids("errors") == ["d1", "d2"]
    store.clear_error("match", "d1")
    store.clear_error("match", "never")
    assert store.errors()["drive_id"].tolist() == ["d2"]


# ----------------------------------------------------------------------------- views
def test_every_view_exists_on_an_empty_store(tmp_path):
    for root in (tmp_path / "missing", tmp_path):
        con = open_store(root)
        for view in ALL_VIEWS:
            assert con.execute(f"select count(*) from {view}").fetchone() == (0,), view
        for table in TABLES:
            names = [r[0] for r in con.execute(f"describe {table}").fetchall()]
            assert names == load_schema(table).names
        samples = [r[0] for r in con.execute("describe samples").fetchall()]
        assert samples[-4:] == ["steering_deg", "speed_kmh", "can_ts", "frame_ts"]
        assert con.execute("select typeof(ts) from features").fetchall() == []


def test_samples_asof_alignment(tmp_path):
    store = Store(tmp_path)
    grid = np.round(np.arange(0, 3.0, 0.1), 1)  # 30 steps
    store.write("features", "A", _features(len(grid)), {})
    store.write("features", "B", _features(3), {})
    can_t = np.array([0.05, 0.5, 0.55, 1.0, 2.5, 2.95])  # irregular, with gaps
    store.write(
        "can",
        "A",
        pd.DataFrame(
            {
                "ts": T0 + pd.to_timedelta(can_t, unit="s"),
                "steering_deg": np.arange(len(can_t), dtype=float) * 10,
                "speed_kmh": 20.0 + np.arange(len(can_t)),
            }
        ),
        {},
    )
    # drive B's CAN sits right on A's grid: it must never leak into A
    store.write(
        "can",
        "B",
        pd.DataFrame(
            {"ts": T0 + pd.to_timedelta(grid, unit="s"), "steering_deg": -1.0, "speed_kmh": 1.0}
        ),
        {},
    )
    frames_t = np.array([0.0, 1.0, 1.0])
    store.write(
        "frames",
        "A",
        pd.DataFrame(
            {
                "ts": T0 + pd.to_timedelta(frames_t, unit="s"),
                "camera": ["front", "front", "rear"],
                "image": [b"x"] * 3,
            }
        ),
        {},
    )
    got = (
        open_store(tmp_path)
        .execute(
            "select ts, steering_deg, speed_kmh, frame_ts from samples "
            "where drive_id = 'A' order by ts"
        )
        .df()
    )
    assert len(got) == len(grid)
    # hand-worked expectation: latest CAN at or before t, used only if within 0.2 s
    expect_steer = []
    for t in grid:
        before = [i for i, c in enumerate(can_t) if c <= t + 1e-9]
        ok = before and t - can_t[before[-1]] <= 0.2 + 1e-9
        expect_steer.append(before[-1] * 10.0 if ok else None)
    steer = [None if pd.isna(v) else v for v in got["steering_deg"]]
    assert steer == expect_steer
    assert steer[:3] == [None, 0.0, 0.0] and steer[5:8] == [10.0, 20.0, 20.0] and steer[10] == 30.0
    assert got["speed_kmh"].iloc[6] == 22.0
    frame = [None if pd.isna(v) else round((v - T0).total_seconds(), 3) for v in got["frame_ts"]]
    assert frame[:10] == [0.0] * 10  # frame at 0.0 joined up to 1.0 s later
    assert frame[10:21] == [1.0] * 11 and frame[21:] == [None] * 9


def test_scenario_views(tmp_path):
    rows = [
        # light, crossing, limit, curvature, intersection -> (a, b, c)
        (30.0, None, 50.0, 0.0, 10.0),  # A and C
        (30.0, None, 60.0, 0.0, None),  # none
        (None, 39.9, 30.0, 0.0, 150.0),  # A
        (None, 40.0, 30.0, 0.0, 19.99),  # C (crossing not < 40)
        (None, None, 80.0, 0.02, None),  # B (no intersection)
        (None, None, 80.0, 0.02, 101.0),  # B
        (None, None, 80.0, 0.02, 100.0),  # none (intersection not > 100)
        (None, None, 80.0, 0.01, None),  # none (curvature not > 0.01)
    ]
    df = _features(
        len(rows),
        dist_traffic_light_m=[r[0] for r in rows],
        dist_pedestrian_crossing_m=[r[1] for r in rows],
        speed_limit_kmh=[r[2] for r in rows],
        curvature_1pm=[r[3] for r in rows],
        dist_intersection_m=[r[4] for r in rows],
    )
    store = Store(tmp_path)
    store.write("features", "x", df, {})
    # CAN every 0.25 s: some steps have a sample within 0.2 s, some do not
    can_t = np.arange(0, 1.0, 0.25)
    store.write(
        "can",
        "x",
        pd.DataFrame(
            {
                "ts": T0 + pd.to_timedelta(can_t, unit="s"),
                "steering_deg": can_t * 100,
                "speed_kmh": 50.0,
            }
        ),
        {},
    )
    con = open_store(tmp_path)

    def members(view):
        return [int(r[0]) for r in con.execute(f"select s_m from {view} order by s_m").fetchall()]

    assert members("scenario_a") == [0, 2]
    assert members("scenario_b") == [4, 5]
    assert members("scenario_c") == [0, 3]

    # the scenario views carry the same CAN alignment as samples (steps at 0.1 s)
    def steer(view):
        return con.execute(f"select s_m, steering_deg from {view} order by s_m").fetchall()

    # step i is at 0.1 i s; latest CAN at or before it, at most 0.2 s old
    assert steer("scenario_a") == [(0.0, 0.0), (2.0, 0.0)]
    assert steer("scenario_b") == [(4.0, 25.0), (5.0, 50.0)]
    assert steer("scenario_c") == [(0.0, 0.0), (3.0, 25.0)]
    from mapfeat.store import SCENARIOS

    for view, cond in SCENARIOS.items():
        a = con.execute(f"select * from {view} order by ts").df()
        b = con.execute(f"select * from samples where {cond} order by ts").df()
        pd.testing.assert_frame_equal(a, b)


def test_views_union_old_and_new_files(tmp_path):
    store = Store(tmp_path)
    store.write(
        "matched",
        "new",
        pd.DataFrame({"ts": [T0], "segment": [0], "edge_id": [5], "prob": [0.5]}),
        {},
    )
    # an older file written before `prob` existed, without hive-visible types
    old = tmp_path / "matched" / "drive_id=00000042" / "part-0.parquet"
    old.parent.mkdir(parents=True)
    pq.write_table(
        pa.table(
            {
                "drive_id": ["00000042"],
                "ts": pa.array([T0.value // 1000], pa.timestamp("us", tz="UTC")),
                "segment": pa.array([1], pa.int32()),
                "edge_id": pa.array([None], pa.int64()),
            }
        ),
        old,
    )
    rows = (
        open_store(tmp_path)
        .execute("select drive_id, typeof(drive_id), edge_id, prob from matched order by drive_id")
        .fetchall()
    )
    assert rows == [("00000042", "VARCHAR", None, None), ("new", "VARCHAR", 5, 0.5)]


# ---------------------------------------------------------------------------- ingest
def _kubicka_src(shared_data: Path, root: Path, tracks: list[str]) -> dict[str, pd.DataFrame]:
    """Kubička tracks (lon, lat, relative t) as gps.csv drives with a base epoch."""
    base = 1_400_000_000.0
    out = {}
    for t in tracks:
        src = pd.read_csv(shared_data / "kubicka2015-dev" / t / f"{t}.track", sep="\t", header=None)
        src.columns = ["lon", "lat", "t"]
        d = root / "drives" / t
        d.mkdir(parents=True)
        pd.DataFrame({"ts": base + src["t"], "lat": src["lat"], "lon": src["lon"]}).to_csv(
            d / "gps.csv", index=False, float_format="%.9f"
        )
        out[t] = src
    return out


TRACKS = ["00000090", "00000093", "00000003"]


@pytest.fixture
def kubicka(shared_data, tmp_path):
    src = tmp_path / "src"
    return src, _kubicka_src(shared_data, src, TRACKS)


def test_ingest_kubicka_matches_source(kubicka, tmp_path, capsys):
    src, tracks = kubicka
    store = tmp_path / "store"
    rows = ingest(src, store, workers=1)
    assert [r["status"] for r in rows] == ["ok"] * 3
    st = Store(store)
    assert st.drive_ids("gps") == sorted(TRACKS)
    for t, raw in tracks.items():
        expect = raw.drop_duplicates().sort_values("t", kind="stable")
        got = st.read("gps", t)
        assert len(got) == len(expect)
        np.testing.assert_allclose(got["lat"], expect["lat"], atol=1e-9)
        np.testing.assert_allclose(got["lon"], expect["lon"], atol=1e-9)
        secs = (got["ts"] - pd.Timestamp(1_400_000_000, unit="s", tz="UTC")).dt.total_seconds()
        np.testing.assert_allclose(secs, expect["t"], atol=1e-6)
        man = st.manifest("gps", t)
        assert man["counts"]["rows_in"] == len(raw)
        assert man["inputs"][0]["path"] == f"drives/{t}/gps.csv"
        assert man["inputs"][0]["size"] == (src / "drives" / t / "gps.csv").stat().st_size
    # drive ids stay strings through the CLI, including a leading-zero id
    assert (
        main(["query", "--store", str(store), "select distinct drive_id from gps order by 1"]) == 0
    )
    out = capsys.readouterr().out
    assert "00000090" in out and "00000003" in out
    csv = tmp_path / "ids.csv"
    assert (
        main(
            [
                "query",
                "--store",
                str(store),
                "select drive_id, count(*) n from gps group by 1 order by 1",
                "--format",
                "csv",
                "--out",
                str(csv),
            ]
        )
        == 0
    )
    back = pd.read_csv(csv, dtype={"drive_id": str})
    assert back["drive_id"].tolist() == sorted(TRACKS)
    assert back["n"].sum() == sum(len(r.drop_duplicates()) for r in tracks.values())


def test_ingest_rerun_writes_nothing_and_force_rewrites(kubicka, tmp_path):
    src, _ = kubicka
    store = tmp_path / "store"
    ingest(src, store, workers=1)
    before = _snapshot(store)
    rows = ingest(src, store, workers=1)
    assert [r["status"] for r in rows] == ["skipped"] * 3
    assert _snapshot(store) == before
    # touching a file without changing it is still current (hash, not mtime)
    f = src / "drives" / TRACKS[0] / "gps.csv"
    os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10**9))
    assert ingest(src, store, workers=1)[0]["status"] == "skipped"
    # changing one drive's input rewrites that drive only
    text = f.read_text().splitlines()
    f.write_text("\n".join(text[:-1]) + "\n")
    rows = ingest(src, store, workers=1)
    assert [r["status"] for r in rows] == ["skipped", "ok", "skipped"]  # sorted ids: 03, 90, 93
    after_change = _snapshot(store)
    rows = ingest(src, store, force=True, workers=1)
    assert [r["status"] for r in rows] == ["ok"] * 3
    forced = _snapshot(store)
    data = [k for k in forced if k.endswith("part-0.parquet")]
    assert data and all(forced[k][0] != after_change[k][0] for k in data)  # new files


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_ingest_bad_drives_recorded_others_go_on(shared_data, tmp_path, capsys):
    src, store = tmp_path / "src", tmp_path / "store"
    d = src / "drives"
    _write(d / "good" / "gps.csv", "ts,lat,lon\n1,2,3\n2,2.1,3\n2,2.1,3\n")
    _write(d / "good" / "can.csv", "ts,steering_deg,speed_kmh\n1,0,10\n1.1,800,10\n")
    _write(d / "nogps" / "can.csv", "ts,steering_deg,speed_kmh\n1,0,10\n")
    _write(d / "allnan" / "gps.csv", "ts,lat,lon\n1,nan,3\n2,,3\n")
    (d / "notrkpt").mkdir()
    (d / "notrkpt" / "trace.gpx").write_bytes(
        (shared_data / "graphhopper" / "no_trkpt.gpx").read_bytes()
    )
    _write(d / "badcan" / "gps.csv", "ts,lat,lon\n1,2,3\n")
    _write(d / "badcan" / "can.csv", "ts,steering\n1,0\n")
    _write(d / "bad id" / "gps.csv", "ts,lat,lon\n1,2,3\n")
    code = main(["ingest", "--src", str(src), "--store", str(store), "--workers", "1"])
    assert code == 1
    cap = capsys.readouterr()
    assert "6 drives: 1 written" in cap.out and "5 failed" in cap.out
    st = Store(store)
    assert st.drive_ids("gps") == ["good"]
    assert st.drive_ids("can") == ["good"]  # badcan's valid gps is not written either
    good = st.manifest("gps", "good")["counts"]
    assert good["duplicates"] == 1 and good["rows_out"] == 2
    assert st.manifest("can", "good")["counts"]["steering_out_of_range"] == 1
    errs = dict(
        open_store(store)
        .execute("select drive_id, reason from errors where stage='ingest'")
        .fetchall()
    )
    assert set(errs) == {"nogps", "allnan", "notrkpt", "badcan"}
    assert "no GPS log" in errs["nogps"]
    assert "no usable GPS fix" in errs["allnan"] and "allnan/gps.csv" in errs["allnan"]
    assert "no track points" in errs["notrkpt"]
    assert "missing column(s) steering_deg" in errs["badcan"]
    assert "invalid drive id 'bad id'" in cap.err
    assert not list(store.rglob("*bad id*"))
    # fixing a drive clears its error
    _write(d / "nogps" / "gps.csv", "ts,lat,lon\n1,2,3\n")
    ingest(src, store, drives=["nogps"], workers=1)
    assert "nogps" not in st.errors("ingest")["drive_id"].tolist()


# ----------------------------------------------------------------------------- query
def test_query_cli_errors_are_one_line_and_read_only(tmp_path, capsys):
    store = Store(tmp_path / "st")
    store.write("gps", "00000042", pd.DataFrame({"ts": [T0], "lat": [1.0], "lon": [2.0]}), {})
    before = _snapshot(store.root)
    bad = [
        "select nope from gps",
        "selec 1",
        "drop view gps",
        "copy gps to 'x.csv'",
        f"copy gps to '{store.root}/gps/x.csv'",
        "create table t as select 1",
        "select 1; select 2",
        "explain analyze copy gps to 'y.csv'",
        "pragma enable_profiling",
        "select * from read_csv('/etc/passwd')",
    ]
    for sql in bad:
        assert main(["query", "--store", str(store.root), sql]) == 2, sql
        err = capsys.readouterr().err
        assert err.startswith("mapfeat query: error: ") and err.count("\n") == 1, err
        assert "Traceback" not in err
    assert _snapshot(store.root) == before
    out = tmp_path / "o.parquet"
    assert main(["query", "--store", str(store.root), "select * from gps", "--out", str(out)]) == 0
    assert pq.read_table(out).column("drive_id").to_pylist() == ["00000042"]
    inside = store.root / "x.parquet"
    assert main(["query", "--store", str(store.root), "select 1", "--out", str(inside)]) == 2
    assert not inside.exists()
    assert main(["query", "--store", str(store.root), "describe samples"]) == 0
    assert "frame_ts" in capsys.readouterr().out


def test_store_readable_without_mapfeat(tmp_path):
    """The recipes of docs/store.md: plain DuckDB and pyarrow, no mapfeat involved."""
    import duckdb
    import pyarrow.dataset as ds

    store = Store(tmp_path)
    for did in ("00000042", "7"):
        store.write("features", did, _features(4, dist_intersection_m=10.0), {})
        store.write(
            "can",
            did,
            pd.DataFrame(
                {
                    "ts": T0 + pd.to_timedelta([0.0, 0.2], unit="s"),
                    "steering_deg": 1.0,
                    "speed_kmh": 9.0,
                }
            ),
            {},
        )
    con = duckdb.connect()
    con.execute("SET TimeZone = 'UTC'")
    src = (
        "read_parquet('{}/*/part-0.parquet', hive_partitioning = true, "
        "hive_types = {{'drive_id': VARCHAR}}, union_by_name = true)"
    )
    con.execute(f"CREATE VIEW features AS SELECT * FROM {src.format(tmp_path / 'features/v2')}")
    con.execute(f"CREATE VIEW can AS SELECT * FROM {src.format(tmp_path / 'can')}")
    rows = con.execute(
        "SELECT f.drive_id, count(c.steering_deg) FROM features f ASOF LEFT JOIN can c "
        "ON f.drive_id = c.drive_id AND f.ts >= c.ts GROUP BY 1 ORDER BY 1"
    ).fetchall()
    assert rows == [("00000042", 4), ("7", 4)]
    feats = ds.dataset(tmp_path / "features" / "v2", format="parquet", partitioning=None)
    df = feats.to_table().to_pandas()
    assert sorted(df["drive_id"].unique()) == ["00000042", "7"]
    assert str(df["ts"].dtype) == "datetime64[us, UTC]"


def test_samples_view_matches_its_schema_file(tmp_path):
    con = open_store(tmp_path)
    got = [(r[0], r[1]) for r in con.execute("describe samples").fetchall()]
    from mapfeat.store.schemas import duckdb_type

    want = [(f.name, duckdb_type(f.type)) for f in load_schema("samples")]
    assert got == want


def test_ingest_parquet_logs_and_frames(tmp_path):
    src, store = tmp_path / "src", tmp_path / "store"
    d = src / "drives" / "0007"
    d.mkdir(parents=True)
    t = 1_700_000_000 + np.arange(20) * 0.1
    pq.write_table(pa.table({"ts": t, "lat": 47.0 + t * 0, "lon": 8.0 + t * 0}), d / "gps.parquet")
    pq.write_table(
        pa.table({"ts": t[::2], "steering_deg": np.arange(10.0), "speed_kmh": np.full(10, 30.0)}),
        d / "can.parquet",
    )
    (d / "frames").mkdir()
    png = _tiny_png()  # a whole image: ingest checks each frame's header and end
    for s in (0.0, 0.5, 1.0):
        (d / "frames" / f"{1_700_000_000 + s:.1f}.png").write_bytes(png)
    rows = ingest(src, store, workers=1)
    assert rows[0]["status"] == "ok" and rows[0]["rows"] == {"gps": 20, "can": 10, "frames": 3}
    st = Store(store)
    fr = st.read("frames", "0007")
    assert fr["image"].tolist() == [png] * 3 and fr["path"].iloc[1] == "frames/1700000000.5.png"
    man = st.manifest("frames", "0007")
    assert [r["path"] for r in man["inputs"]] == [
        f"drives/0007/frames/{1_700_000_000 + s:.1f}.png" for s in (0.0, 0.5, 1.0)
    ]
    # a second frames source next to the first is ambiguous: the drive fails, data stays
    pq.write_table(pa.table({"ts": [1.0], "image": [png]}), d / "frames.parquet")
    rows = ingest(src, store, workers=1)
    assert rows[0]["status"] == "error" and "several frames logs" in rows[0]["reason"]
    assert st.read("frames", "0007")["ts"].tolist() == fr["ts"].tolist()


def _tiny_png() -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (4, 3)).save(buf, "PNG")
    return buf.getvalue()


def test_killed_writer_leaves_a_readable_partition(tmp_path):
    """SIGKILL a process in the middle of rewriting a partition, many times over."""
    import signal
    import subprocess
    import sys
    import time

    code = (
        "import sys, numpy as np, pandas as pd\n"
        "from mapfeat.store import Store\n"
        "st = Store(sys.argv[1]); n = 100_000\n"
        "ts = pd.Timestamp('2024-01-01', tz='UTC') + pd.to_timedelta(np.arange(n), unit='s')\n"
        "i = 0\n"
        "while True:\n"
        "    st.write('gps', 'k', pd.DataFrame({'ts': ts, 'lat': float(i % 90), 'lon': 1.0}), {})\n"
        "    print(i, flush=True); i += 1\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE)
    try:
        proc.stdout.readline()  # the first write is complete
        time.sleep(0.35)  # now somewhere inside a later write
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    part = tmp_path / "gps" / "drive_id=k" / "part-0.parquet"
    tbl = pq.read_table(part)
    assert tbl.num_rows == 100_000 and len(set(tbl.column("lat").to_pylist())) == 1
    assert open_store(tmp_path).execute("select count(*) from gps").fetchone() == (100_000,)
    leftovers = [
        p.name for p in part.parent.iterdir() if p.name not in ("part-0.parquet", "_manifest.json")
    ]
    assert all(n.startswith(".") for n in leftovers)  # at most a hidden temp file


def test_views_fill_columns_missing_from_later_files(tmp_path):
    """The first file has every column (fast path): later, older files read as NULL."""
    store = Store(tmp_path)
    store.write(
        "gps", "a", pd.DataFrame({"ts": [T0], "lat": [1.0], "lon": [2.0], "speed_kmh": [5.0]}), {}
    )
    old = tmp_path / "gps" / "drive_id=b" / "part-0.parquet"
    old.parent.mkdir(parents=True)
    pq.write_table(
        pa.table(
            {
                "drive_id": ["b"],
                "ts": pa.array([T0.value // 1000], pa.timestamp("us", tz="UTC")),
                "lat": [3.0],
                "lon": [4.0],
                "extra_nullable": [7],  # a column a newer schema version added
            }
        ),
        old,
    )
    con = open_store(tmp_path)
    rows = con.execute(
        "select drive_id, lat, speed_kmh, accuracy_m, extra_nullable from gps order by drive_id"
    ).fetchall()
    assert rows == [("a", 1.0, 5.0, None, None), ("b", 3.0, None, None, 7)]
    assert Store(tmp_path).read("gps", "b")["speed_kmh"].isna().all()


def test_ingest_cli_exit_codes(tmp_path, capsys):
    src, store = tmp_path / "src", tmp_path / "store"
    assert main(["ingest", "--src", str(src), "--store", str(store)]) == 2  # no source
    assert "source folder not found" in capsys.readouterr().err
    (src / "drives").mkdir(parents=True)
    assert main(["ingest", "--src", str(src), "--store", str(store)]) == 2  # no drives
    _write(src / "drives" / "x" / "gps.csv", "ts,lat,lon\nnope,1,2\n")
    assert main(["ingest", "--src", str(src), "--store", str(store), "--workers", "1"]) == 2
    assert "no usable GPS fix (row 1: unparseable timestamp" in capsys.readouterr().err
    _write(src / "drives" / "y" / "gps.csv", "ts,lat,lon\n2024-01-01T00:00:00,1,2\n")
    assert main(["ingest", "--src", str(src), "--store", str(store), "--workers", "1"]) == 1
    assert Store(store).manifest("gps", "y")["counts"]["naive_ts"] == 1
    assert not (store / "gps" / "drive_id=x").exists()


def test_stale_temp_files_are_removed_on_next_write(tmp_path):
    store = Store(tmp_path)
    df = pd.DataFrame({"ts": [T0], "lat": [1.0], "lon": [2.0]})
    store.write("gps", "d", df, {})
    pdir = tmp_path / "gps" / "drive_id=d"
    stale, fresh = pdir / ".part-0.parquet.old.tmp", pdir / ".part-0.parquet.new.tmp"
    stale.write_bytes(b"half")
    fresh.write_bytes(b"in flight")
    os.utime(stale, (0, 0))
    store.write("gps", "d", df, {})
    assert not stale.exists() and fresh.exists()


@pytest.mark.parametrize("as_uri", [False, True])
def test_sweep_restores_the_sidecar_a_dead_writer_did_not_write(tmp_path, as_uri):
    # a writer killed between renaming the data file into place and writing the sidecar
    # leaves no sidecar (first write) or the previous write's (a rewrite); the sweep at
    # the end of a job writes it again from the footer
    store = Store(tmp_path.as_uri() if as_uri else tmp_path)
    df = pd.DataFrame({"ts": [T0], "lat": [1.0], "lon": [2.0]})
    side = tmp_path / "gps" / "drive_id=d" / "_manifest.json"
    store.write("gps", "d", df, {"fingerprint": "1"})
    old = side.read_text()
    store.write("gps", "d", df, {"fingerprint": "2"})
    good = side.read_text()
    assert json.loads(good)["fingerprint"] == "2" and good != old
    for broken in (None, old):
        if broken is None:
            side.unlink()
        else:
            side.write_text(broken)
        store.sweep_temp("gps", "d")
        assert side.read_text() == good
    mtime = side.stat().st_mtime_ns
    store.sweep_temp("gps", "d")  # nothing to do: not rewritten
    assert side.stat().st_mtime_ns == mtime
    store.sweep_temp("gps", "absent")  # no partition: nothing happens
    assert not (tmp_path / "gps" / "drive_id=absent").exists()


# ------------------------------------------------------------------- store as a URI


def test_store_uri_ingest_read_views_query_and_rerun(kubicka, tmp_path, capsys):
    src, tracks = kubicka
    local = tmp_path / "uri store"  # a space: the URI is percent-encoded
    uri = local.as_uri()
    assert uri.startswith("file:///") and "%20" in uri
    rows = ingest(src, uri, workers=1)
    assert [r["status"] for r in rows] == ["ok"] * 3
    st = Store(uri)
    assert st.remote is not None and st.root == uri and st.exists()
    assert st.path("gps", TRACKS[0]) == f"{uri}/gps/drive_id={TRACKS[0]}/part-0.parquet"
    assert (local / "gps" / f"drive_id={TRACKS[0]}" / "part-0.parquet").is_file()
    assert (local / "gps" / f"drive_id={TRACKS[0]}" / "_manifest.json").is_file()
    assert not list(local.rglob("*.tmp"))
    assert st.drive_ids("gps") == sorted(TRACKS)
    # the same bytes as a store given as a plain path
    plain = Store(local)
    for t, raw in tracks.items():
        got = st.read("gps", t)
        assert len(got) == len(raw.drop_duplicates())
        pd.testing.assert_frame_equal(got, plain.read("gps", t))
        assert st.manifest("gps", t) == plain.manifest("gps", t)
    assert st.manifest("gps", "nope") is None
    # writes through the URI: features, errors
    st.write("features", TRACKS[0], _features(3), {"fingerprint": "f"})
    assert st.is_current("features", TRACKS[0], "f")
    st.record_error("match", "00000042", "no graph")
    assert st.drive_ids("errors") == ["00000042"]
    assert st.errors("match")["reason"].tolist() == ["no graph"]
    assert plain.errors("match")["reason"].tolist() == ["no graph"]
    st.clear_error("match", "00000042")
    assert st.errors().empty and not (local / "errors" / "stage=match").exists()
    con = open_store(uri)
    assert {r[0] for r in con.execute("SHOW TABLES").fetchall()} >= set(ALL_VIEWS)
    assert con.execute("select count(*) from gps").fetchone()[0] == sum(
        len(r.drop_duplicates()) for r in tracks.values()
    )
    assert con.execute("select count(*) from samples").fetchone() == (3,)
    con.close()
    assert main(["query", "--store", uri, "select distinct drive_id from gps order by 1"]) == 0
    out = capsys.readouterr().out
    assert "00000090" in out and "00000003" in out
    out_csv = tmp_path / "n.csv"
    sql = "select drive_id, count(*) n from gps group by 1 order by 1"
    assert main(["query", "--store", uri, sql, "--out", str(out_csv)]) == 0
    assert pd.read_csv(out_csv, dtype={"drive_id": str})["drive_id"].tolist() == sorted(TRACKS)
    inside = local / "x.csv"
    assert main(["query", "--store", uri, sql, "--out", str(inside)]) == 2
    assert "inside the store" in capsys.readouterr().err
    # a second run writes nothing; --force rewrites through the URI
    before = _snapshot(local)
    assert [r["status"] for r in ingest(src, uri, workers=1)] == ["skipped"] * 3
    assert _snapshot(local) == before
    assert main(["ingest", "--src", str(src), "--store", uri, "--workers", "1"]) == 0
    assert _snapshot(local) == before
    assert [r["status"] for r in ingest(src, uri, force=True, workers=1)] == ["ok"] * 3
    assert main(["query", "--store", (tmp_path / "none").as_uri(), "select 1"]) == 2
    assert "not found" in capsys.readouterr().err


def test_store_uri_failed_write_leaves_store_as_before(tmp_path, monkeypatch):
    uri = (tmp_path / "st").as_uri()
    store = Store(uri)
    assert not store.exists() and store.drive_ids("gps") == []
    assert open_store(uri).execute("select count(*) from samples").fetchone() == (0,)
    store.write(
        "gps", "a", pd.DataFrame({"ts": [T0], "lat": [1.0], "lon": [2.0]}), {"fingerprint": "1"}
    )
    before = _snapshot(tmp_path / "st")
    real = pq.write_table

    def half_then_fail(table, where, **kw):
        real(table.slice(0, 1), where, **kw)
        where.write(b"\x00" * 100)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(pq, "write_table", half_then_fail)
    new = pd.DataFrame({"ts": [T0, T0 + pd.Timedelta(1, "s")], "lat": [5.0, 6.0], "lon": [2.0] * 2})
    for drive in ("a", "b"):
        with pytest.raises(StoreError, match="No space left"):
            store.write("gps", drive, new, {"fingerprint": "2"})
    assert _snapshot(tmp_path / "st") == before
    monkeypatch.undo()
    assert store.read("gps", "a")["lat"].tolist() == [1.0]
    with pytest.raises(StoreError, match="no such partition"):
        store.read("gps", "b")
    (tmp_path / "file").write_text("x")
    with pytest.raises(StoreError, match="not a directory"):
        Store((tmp_path / "file").as_uri())


def test_scenario_views_equal_samples_filtered_randomised(tmp_path):
    """The scenario views' CAN/frame joins equal ``samples WHERE cond`` on messy data."""
    from mapfeat.store import SCENARIOS

    rng = np.random.default_rng(7)
    store = Store(tmp_path)
    for drive in ("d1", "00000002"):
        n = 400
        df = _features(
            n,
            dist_traffic_light_m=np.where(rng.random(n) < 0.5, rng.uniform(0, 80, n), np.nan),
            dist_pedestrian_crossing_m=rng.uniform(0, 80, n),
            speed_limit_kmh=rng.choice([30.0, 50.0, 80.0], n),
            curvature_1pm=rng.exponential(0.01, n),
            dist_intersection_m=rng.choice([5.0, 15.0, 150.0, np.nan], n),
        )
        # CAN ~70 Hz with gaps, jitter and samples exactly at the tolerance
        m = 3000
        us = np.sort(rng.choice(45_000_000, m, replace=False)).astype("int64")
        us[:50] = (np.arange(50) * 100_000 + 100_000) - 200_000  # exactly 0.2 s before steps
        us = np.unique(us)
        us = us[(us // 1_000_000) % 7 != 3]  # whole seconds without CAN
        steer = rng.normal(0, 30, len(us))
        can = pd.DataFrame(
            {"ts": T0 + pd.to_timedelta(us, unit="us"), "steering_deg": steer, "speed_kmh": 40.0}
        )
        store.write("features", drive, df, {})
        store.write("can", drive, can, {})
        ft = np.sort(rng.choice(40_000, 900, replace=False))  # ms grid
        ft = ft[~np.isin((ft // 1000) % 7, (2, 3))] * 1_000  # and 2 s gaps
        frames = pd.DataFrame(
            {
                "ts": T0 + pd.to_timedelta(np.repeat(ft, 2), unit="us"),
                "camera": ["front", "rear"] * len(ft),
            }
        )
        store.write("frames", drive, frames, {})
    con = open_store(tmp_path)
    for view, cond in SCENARIOS.items():
        a = con.execute(f"select * from {view} order by drive_id, ts").df()
        b = con.execute(f"select * from samples where {cond} order by drive_id, ts").df()
        assert len(a) > 20 and a["steering_deg"].notna().any() and a["frame_ts"].notna().any()
        assert a["can_ts"].isna().any() and a["frame_ts"].isna().any()
        pd.testing.assert_frame_equal(a, b)


def test_object_store_writes_final_key_once_complete(tmp_path, monkeypatch):
    """Object-store path (no atomic rename): serialised in memory, then one upload."""
    uri = (tmp_path / "obj").as_uri()
    store = Store(uri)
    store.remote.atomic_rename = False  # behave like S3 on a local filesystem
    gps = pd.DataFrame({"ts": [T0], "lat": [1.0], "lon": [2.0]})
    store.write("gps", "a", gps, {"fingerprint": "1"})
    before = _snapshot(tmp_path / "obj")
    real = pq.write_table

    def half_then_fail(table, where, **kw):
        real(table, where, **kw)
        raise OSError(5, "connection reset")

    monkeypatch.setattr(pq, "write_table", half_then_fail)
    with pytest.raises(StoreError, match="connection reset"):
        store.write("gps", "a", gps.assign(lat=9.0), {"fingerprint": "2"})
    monkeypatch.undo()
    assert _snapshot(tmp_path / "obj") == before
    assert not [p for p in (tmp_path / "obj").rglob("*") if p.name.endswith(".tmp")]
    assert store.read("gps", "a")["lat"].tolist() == [1.0]
    store.record_error("ingest", "a", "x")
    store.clear_error("ingest", "a")
    assert store.errors().empty


def test_s3_uri_builds_s3_globs():
    pytest.importorskip("pyarrow._s3fs")
    from mapfeat.store._remote import RemoteRoot
    from mapfeat.store.views import _glob

    r = RemoteRoot("s3://bucket/prefix/?region=us-east-1")
    assert r.fs.type_name == "s3" and not r.atomic_rename
    assert _glob(r, "features") == "'s3://bucket/prefix/features/v2/*/part-0.parquet'"
    assert _glob(r, "errors") == "'s3://bucket/prefix/errors/*/*/part-0.parquet'"
    assert r.uri_of("gps/x") == "s3://bucket/prefix/gps/x?region=us-east-1"
