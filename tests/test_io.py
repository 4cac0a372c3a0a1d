"""Readers of drive logs: timestamps, bad rows, GPX, CAN, frames (mapfeat.io)."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from mapfeat.errors import DriveLogError, InputError, TraceFileError
from mapfeat.io import notes, parse_timestamps, read_can, read_frames, read_gps, safe_drive_id

PNG = b"\x89PNG\r\n\x1a\n" + b"\x00" * 24
JPG = b"\xff\xd8\xff\xe0" + b"\x00" * 24
T0 = 1_700_000_000  # 2023-11-14T22:13:20Z


def test_timestamps_iso_epoch_naive_and_garbage():
    raw = pd.Series(
        [
            "2024-01-01T00:00:00Z",
            "2024-01-01T01:00:00",  # naive -> UTC, counted
            str(T0 + 0.25),  # epoch seconds as text
            "not a time",
            None,
            "2024-01-01T02:00:00+02:00",
            "2024-01-01 00:00:00.123456-0500",
            "99999999999999",  # milliseconds-like number: rejected, not guessed
        ]
    )
    ts, counts = parse_timestamps(raw)
    assert str(ts.dtype) == "datetime64[us, UTC]"
    want = [
        pd.Timestamp("2024-01-01T00:00:00", tz="UTC"),
        pd.Timestamp("2024-01-01T01:00:00", tz="UTC"),
        pd.Timestamp(int((T0 + 0.25) * 1e6), unit="us", tz="UTC"),
        pd.NaT,
        pd.NaT,
        pd.Timestamp("2024-01-01T00:00:00", tz="UTC"),
        pd.Timestamp("2024-01-01T05:00:00.123456", tz="UTC"),
        pd.NaT,
    ]
    for got, exp in zip(ts, want, strict=True):
        assert (pd.isna(got) and pd.isna(exp)) or got == exp
    assert counts["naive_ts"] == 1


def test_gps_csv_bad_rows_counted(tmp_path):
    # row: ts, lat, lon, speed_kmh
    lines = [
        f"{T0 + 2},50.002,10.0,30",  # kept
        f"{T0 + 0},50.000,10.0,30",  # kept (unsorted before)
        f"{T0 + 1},50.001,10.0,30",  # kept
        f"{T0 + 1},50.001,10.0,30",  # exact duplicate -> dropped
        f"{T0 + 3},nan,10.0,30",  # NaN -> dropped
        f"{T0 + 4},50.0,inf,30",  # inf -> dropped
        f"{T0 + 5},91.0,10.0,30",  # lat out of range
        f"{T0 + 6},50.0,-180.5,30",  # lon out of range
        "yesterday,50.0,10.0,30",  # bad timestamp
        f"{T0 + 7},50.007,10.0,250",  # speed out of range -> NULL, row kept
        "2023-11-14T22:13:28,50.008,10.0,31",  # naive ISO (T0 + 8) -> UTC
    ]
    path = tmp_path / "gps.csv"
    path.write_text("ts,lat,lon,speed_kmh\n" + "\n".join(lines) + "\n")
    df, counts = read_gps(path)
    assert counts == {
        "rows_in": 11,
        "naive_ts": 1,
        "speed_nulled": 1,
        "bad_ts": 1,
        "nonfinite_coords": 2,
        "out_of_range_coords": 2,
        "duplicates": 1,
        "unsorted": 1,  # one descent among the kept rows (T0+2 -> T0+0)
        "rows_out": 5,
    }
    secs = (df["ts"] - pd.Timestamp(T0, unit="s", tz="UTC")).dt.total_seconds().tolist()
    assert secs == [0, 1, 2, 7, 8]
    assert df["lat"].tolist() == [50.0, 50.001, 50.002, 50.007, 50.008]
    assert np.isnan(df["speed_kmh"].iloc[3]) and df["speed_kmh"].iloc[4] == 31
    assert str(df["ts"].dtype) == "datetime64[us, UTC]"


def test_gps_all_rows_bad_names_file_and_row(tmp_path):
    path = tmp_path / "gps.csv"
    path.write_text(f"ts,lat,lon\n{T0},95,10\n{T0 + 1},nan,10\n")
    with pytest.raises(
        TraceFileError, match=r"gps\.csv: no usable GPS fix \(row 1: lat/lon out of range"
    ):
        read_gps(path)


@pytest.mark.parametrize(
    "text, cause",
    [
        ("ts,lat\n1,2\n", r"missing column\(s\) lon"),
        ("", "empty file"),
        ("ts,lat,lon\n", "no rows"),
    ],
)
def test_gps_unusable_files(tmp_path, text, cause):
    path = tmp_path / "gps.csv"
    path.write_text(text)
    with pytest.raises(TraceFileError, match=cause):
        read_gps(path)
    with pytest.raises(TraceFileError, match="no such file"):
        read_gps(tmp_path / "missing.csv")


def test_gps_parquet_timestamps_and_heading(tmp_path):
    naive = pd.to_datetime([T0 + 1, T0], unit="s")  # naive -> UTC, counted, unsorted
    tbl = pa.table(
        {
            "ts": pa.array(naive.astype("datetime64[ms]")),
            "lat": [1.0, 2.0],
            "lon": [3.0, 4.0],
            "heading_deg": [370.0, -90.0],
        }
    )
    path = tmp_path / "gps.parquet"
    pq.write_table(tbl, path)
    df, counts = read_gps(path)
    assert counts["naive_ts"] == 2 and counts["unsorted"] == 1 and counts["heading_wrapped"] == 2
    assert df["lat"].tolist() == [2.0, 1.0]
    assert df["heading_deg"].tolist() == [270.0, 10.0]
    assert df["ts"].iloc[0] == pd.Timestamp(T0, unit="s", tz="UTC")


def test_gpx_issue70_matches_file(shared_data):
    path = shared_data / "graphhopper" / "issue-70.gpx"
    text = path.read_text()
    pts = re.findall(r'<trkpt lat="([-\d.]+)" lon="([-\d.]+)">.*?<time>([^<]+)</time>', text)
    df, counts = read_gps(path)
    assert len(pts) == 17 and len(df) == 17 and counts["rows_out"] == 17
    assert df["lat"].tolist() == [float(p[0]) for p in pts]
    assert df["lon"].tolist() == [float(p[1]) for p in pts]
    assert df["ts"].tolist() == [pd.Timestamp(p[2]) for p in pts]
    assert (df["ts"].diff().dropna() == pd.Timedelta(minutes=1)).all()


_GPX = '<gpx xmlns="http://www.topografix.com/GPX/1/1" creator="test" version="1.1">\n{}</gpx>'
# GPX files without a track point, in the shapes real exporters write
NO_TRACK_POINTS = {
    "no_trkpt.gpx": "  <trk>\n    <trkseg>\n    </trkseg>\n  </trk>\n",
    "no_trk.gpx": "",
    "no_trkseg.gpx": "  <trk>\n    <name>t</name>\n  </trk>\n",
    "only-wpt.gpx": '  <wpt lat="51.5" lon="12.3"><name>a</name></wpt>\n'
    '  <wpt lat="51.6" lon="12.4"><name>b</name></wpt>\n',
}


@pytest.mark.parametrize("name", sorted(NO_TRACK_POINTS))
def test_gpx_without_track_points(tmp_path, name):
    path = tmp_path / name
    path.write_text(_GPX.format(NO_TRACK_POINTS[name]))
    with pytest.raises(TraceFileError, match=re.escape(name) + ".*no track points"):
        read_gps(path)


def test_gpx_degenerate_inputs(shared_data):
    # issue-127: two identical fixes without <time>: 1 s steps are synthesized.
    df, counts = read_gps(shared_data / "graphhopper" / "issue-127.gpx")
    assert len(df) == 2 and counts["ts_synthesized"] == 2
    assert (df["ts"].diff().iloc[1]) == pd.Timedelta(seconds=1)
    # issue-13: 29 fixes, all with the same timestamp: kept (none is an exact duplicate).
    df, counts = read_gps(shared_data / "graphhopper" / "issue-13.gpx")
    assert len(df) == 29 and df["ts"].nunique() == 1


def test_gpx_rejects_doctype_and_garbage(tmp_path):
    evil = tmp_path / "evil.gpx"
    evil.write_text(
        '<?xml version="1.0"?><!DOCTYPE gpx [<!ENTITY x "y">]><gpx><trk><trkseg>'
        '<trkpt lat="1" lon="2"><time>2020-01-01T00:00:00Z</time></trkpt></trkseg></trk></gpx>'
    )
    with pytest.raises(TraceFileError, match="DOCTYPE"):
        read_gps(evil)
    broken = tmp_path / "broken.gpx"
    broken.write_text("<gpx><trk><trkseg><trkpt lat='1'")
    with pytest.raises(TraceFileError, match="not valid GPX"):
        read_gps(broken)


def test_gpx_1_0_speed_converted(tmp_path):
    path = tmp_path / "t.gpx"
    path.write_text(
        '<gpx version="1.0" xmlns="http://www.topografix.com/GPX/1/0"><trk><trkseg>'
        '<trkpt lat="1" lon="2"><time>2020-01-01T00:00:01Z</time><speed>10</speed></trkpt>'
        '<trkpt lat="1.1" lon="2"><time>2020-01-01T00:00:00Z</time><speed>5</speed></trkpt>'
        '<trkpt lat="1.2" lon="2"></trkpt>'
        "</trkseg></trk></gpx>"
    )
    df, counts = read_gps(path)
    assert counts["bad_ts"] == 1 and counts["unsorted"] == 1
    assert df["speed_kmh"].tolist() == pytest.approx([18.0, 36.0])


def test_gpx_1_1_speed_and_course_from_extensions(tmp_path):
    # GPX 1.1 has no speed or course: Garmin's TrackPointExtension v2 and OsmAnd write
    # them in <extensions> (m/s, degrees); the matcher's dead reckoning uses the speed
    path = tmp_path / "t.gpx"
    path.write_text(
        '<gpx version="1.1" xmlns="http://www.topografix.com/GPX/1/1" '
        'xmlns:gpxtpx="http://www.garmin.com/xmlschemas/TrackPointExtension/v2" '
        'xmlns:osmand="https://osmand.net"><trk><trkseg>'
        '<trkpt lat="1" lon="2"><time>2020-01-01T00:00:00Z</time><extensions>'
        "<gpxtpx:TrackPointExtension><gpxtpx:speed>6.86</gpxtpx:speed>"
        "<gpxtpx:course>271.06</gpxtpx:course></gpxtpx:TrackPointExtension>"
        "</extensions></trkpt>"
        '<trkpt lat="1.001" lon="2"><time>2020-01-01T00:00:01Z</time><extensions>'
        "<osmand:speed>5</osmand:speed></extensions></trkpt>"
        '<trkpt lat="1.002" lon="2"><time>2020-01-01T00:00:02Z</time></trkpt>'
        "</trkseg></trk></gpx>"
    )
    df, _ = read_gps(path)
    assert df["speed_kmh"].iloc[:2].tolist() == pytest.approx([6.86 * 3.6, 18.0])
    assert np.isnan(df["speed_kmh"].iloc[2])
    assert df["heading_deg"].iloc[0] == pytest.approx(271.06)
    assert np.isnan(df["heading_deg"].iloc[1:]).all()


def test_can_ranges(tmp_path):
    path = tmp_path / "can.csv"
    path.write_text(
        "ts,steering_deg,speed_kmh\n"
        f"{T0 + 0.2},-720,0\n"  # bounds are valid
        f"{T0 + 0.1},720,180\n"
        f"{T0 + 0.3},721,50\n"  # steering out of range
        f"{T0 + 0.4},10,-1\n"  # speed out of range
        f"{T0 + 0.5},10,181\n"
        f"{T0 + 0.6},,50\n"  # missing
        f"{T0 + 0.6},,50\n"
        f"{T0 + 0.7},5,50\n"
        f"{T0 + 0.7},5,50\n"  # duplicate
    )
    df, counts = read_can(path)
    assert counts["steering_out_of_range"] == 1
    assert counts["speed_out_of_range"] == 2
    assert counts["nonfinite"] == 2
    assert counts["duplicates"] == 1 and counts["unsorted"] == 1 and counts["rows_out"] == 3
    assert df["steering_deg"].tolist() == [720, -720, 5]
    bad = tmp_path / "bad.csv"
    bad.write_text("ts,steering_deg,speed_kmh\n1,9999,1\n")
    with pytest.raises(
        DriveLogError, match=r"bad\.csv: no usable CAN sample \(row 1: steering_deg"
    ):
        read_can(bad)


def test_frames_folder(tmp_path):
    d = tmp_path / "frames"
    (d / "rear").mkdir(parents=True)
    (d / f"{T0 + 1}.png").write_bytes(PNG)
    (d / f"{T0}.5.jpg").write_bytes(JPG)
    (d / "2023-11-14T22:13:22Z.png").write_bytes(PNG)
    (d / f"{T0 + 9}.png").write_bytes(b"not an image")  # bad bytes
    (d / "notatime.png").write_bytes(PNG)  # bad name
    (d / "README.txt").write_text("hi")  # skipped
    (d / "rear" / f"{T0 + 1}.png").write_bytes(PNG)
    df, counts = read_frames(d)
    assert counts["bad_image"] == 1 and counts["bad_ts"] == 1 and counts["skipped_files"] == 1
    assert counts["rows_out"] == 4
    secs = (df["ts"] - pd.Timestamp(T0, unit="s", tz="UTC")).dt.total_seconds().tolist()
    assert secs == [0.5, 1, 1, 2]
    assert sorted(df["camera"][df["ts"] == df["ts"].iloc[1]]) == ["front", "rear"]
    assert df["path"].iloc[0] == f"frames/{T0}.5.jpg"
    assert df["image"].iloc[0] == JPG


def test_frames_parquet(tmp_path):
    path = tmp_path / "frames.parquet"
    pq.write_table(pa.table({"ts": [float(T0 + 1), float(T0)], "image": [PNG, b"xx"]}), path)
    df, counts = read_frames(path)
    assert counts["bad_image"] == 1 and len(df) == 1 and df["camera"].iloc[0] == "front"
    with pytest.raises(DriveLogError, match="no such file"):
        read_frames(tmp_path / "nope.parquet")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DriveLogError, match="no image files"):
        read_frames(empty)


# ------------------------------------------------------------------ epochs, zones, years
def test_epoch_unit_detected_by_magnitude():
    s = T0 + np.array([0.0, 0.1, 0.2])
    for scale, unit in ((1, None), (1e3, "ms"), (1e6, "us"), (1e9, "ns")):
        ts, counts = parse_timestamps(pd.Series(s * scale))
        got = (ts - pd.Timestamp(T0, unit="s", tz="UTC")).dt.total_seconds().to_numpy()
        np.testing.assert_allclose(got, [0.0, 0.1, 0.2], atol=1e-6)
        if unit:
            assert counts[f"epoch_{unit}"] == 3
        assert not any(k.startswith("epoch_") for k in counts) or unit
    # a minority in another unit is out of 1970..2100 and dropped, not rescaled
    ts, counts = parse_timestamps(pd.Series([str(T0 * 1000), str(T0 * 1000 + 5), str(T0)]))
    assert ts.isna().tolist() == [False, False, True]
    assert counts["epoch_ms"] == 2 and counts["epoch_other_unit_row"] == 3
    assert (
        notes(counts, "f")[1] == "f: row 3: 1 epoch time(s) in another unit than the rest dropped"
    )


def test_gps_csv_in_milliseconds_is_read_with_a_note(tmp_path):
    # comma2k19's utc_timestamp is in milliseconds: it used to be "unparseable timestamp"
    path = tmp_path / "gps.csv"
    path.write_text(f"ts,lat,lon\n{T0 * 1000},47.0,8.0\n{T0 * 1000 + 100},47.0001,8.0\n")
    df, counts = read_gps(path)
    assert len(df) == 2 and counts["epoch_ms"] == 2
    assert df["ts"].iloc[1] - df["ts"].iloc[0] == pd.Timedelta(milliseconds=100)
    assert notes(counts, "gps.csv") == [
        "gps.csv: epoch times read as milliseconds (detected by magnitude)"
    ]


def test_local_times_with_tz_and_the_utc_note(tmp_path):
    path = tmp_path / "gps.csv"
    # winter (UTC+1) and summer (UTC+2) in Zurich, plus one time with its own offset
    path.write_text(
        "ts,lat,lon\n2024-01-15T12:00:00,47,8\n2024-07-15 12:00:00,47,8\n"
        "2024-07-15T12:00:00Z,47,8\n"
    )
    df, counts = read_gps(path, tz="Europe/Zurich")
    want = ["2024-01-15T11:00:00Z", "2024-07-15T10:00:00Z", "2024-07-15T12:00:00Z"]
    assert df["ts"].tolist() == [pd.Timestamp(w) for w in want]
    assert counts["naive_ts"] == 2
    assert notes(counts, "f", "Europe/Zurich") == [
        "f: 2 time(s) without a UTC offset read as Europe/Zurich local time"
    ]
    _, counts = read_gps(path)
    assert "give --tz ZONE if they are local time" in notes(counts, "f")[0]
    with pytest.raises(InputError, match="unknown time zone 'Mars/Olympus'"):
        read_gps(path, tz="Mars/Olympus")


def test_times_outside_1970_2100_dropped_with_row_in_the_note(tmp_path):
    path = tmp_path / "t.gpx"
    path.write_text(
        '<gpx><trk><trkseg><trkpt lat="1" lon="2"><time>2020-01-01T00:00:00Z</time></trkpt>'
        '<trkpt lat="1.1" lon="2"><time>2150-01-01T00:00:00Z</time></trkpt>'
        '<trkpt lat="1.2" lon="2"><time>1960-01-01T00:00:00Z</time></trkpt>'
        "</trkseg></trk></gpx>"
    )
    df, counts = read_gps(path)
    assert len(df) == 1 and counts["bad_ts"] == 2 and counts["ts_out_of_years"] == 2
    assert notes(counts, str(path)) == [
        f"{path}: row 2: 2 time(s) before 1970 or after 2100 dropped"
    ]


# ----------------------------------------------------------------------------- GPX safety
def test_gpx_utf16_doctype_and_entities_refused(tmp_path):
    doc = (
        '<?xml version="1.0" encoding="UTF-16"?>\n'
        '<!DOCTYPE gpx [<!ENTITY lol "1"><!ENTITY lol2 "&lol;&lol;">]>\n'
        '<gpx><trk><trkseg><trkpt lat="&lol;" lon="2">'
        "<time>2020-01-01T00:00:00Z</time></trkpt></trkseg></trk></gpx>"
    )
    path = tmp_path / "evil16.gpx"
    path.write_bytes(doc.encode("utf-16"))  # BOM + UTF-16: no ASCII "<!DOCTYPE" bytes
    assert b"<!DOCTYPE" not in path.read_bytes()
    with pytest.raises(TraceFileError, match="evil16.gpx: GPX with DOCTYPE"):
        read_gps(path)
    # the same document without the DTD, in UTF-16, still reads
    plain = tmp_path / "ok16.gpx"
    plain.write_bytes(re.sub(r"<!DOCTYPE.*\]>\n", "", doc).replace("&lol;", "1").encode("utf-16"))
    df, _ = read_gps(plain)
    assert df["lat"].tolist() == [1.0]


def test_gpx_without_times_sparse_trace_stays_one_segment(tmp_path):
    """Fixes 400 m apart without <time>: 1 s steps (400 m/s) broke the trace at every fix."""
    import shapely

    from mapfeat.graph import RoadGraph
    from mapfeat.match import match_trace

    lat0, lon0 = 47.4, 8.5
    dlon = 400 / (6371008.8 * np.cos(np.radians(lat0))) * 180 / np.pi
    lons = lon0 + dlon * np.arange(1, 20)
    pts = "".join(f'<trkpt lat="{lat0}" lon="{lo:.7f}"></trkpt>' for lo in lons)
    path = tmp_path / "sparse.gpx"
    path.write_text(f"<gpx><trk><trkseg>{pts}</trkseg></trk></gpx>")
    df, counts = read_gps(path)
    assert counts["ts_synthesized"] == 19 and len(df) == 19
    steps = df["ts"].diff().dt.total_seconds().to_numpy()[1:]
    np.testing.assert_allclose(steps, 400 / 15.0, rtol=1e-3)  # along the path at 15 m/s
    assert "times synthesized along the path at 15 m/s" in notes(counts, "sparse.gpx")[0]
    road = shapely.LineString([(lon0, lat0), (lon0 + dlon * 21, lat0)])
    graph = RoadGraph.from_tables(
        pd.DataFrame(
            [
                {
                    "edge_id": 0,
                    "u": 0,
                    "v": 1,
                    "geometry": road,
                    "oneway": False,
                    "highway": "residential",
                }
            ]
        )
    )
    res = match_trace(graph, df)
    assert res.matched["edge_id"].notna().all()
    assert res.matched["segment"].nunique() == 1


# --------------------------------------------------------------------- frames without images
def test_frames_with_times_but_no_image_bytes_are_kept(tmp_path):
    path = tmp_path / "frames.parquet"
    pq.write_table(pa.table({"ts": [float(T0 + 1), float(T0)]}), path)  # no image column
    df, counts = read_frames(path)
    assert len(df) == 2 and df["image"].isna().all() and counts["image_absent"] == 2
    assert df["camera"].tolist() == ["front", "front"]
    assert "2 frame(s) without image bytes kept as times only" in notes(counts, "f")[0]
    mixed = tmp_path / "mixed.parquet"
    pq.write_table(
        pa.table({"ts": [float(T0), float(T0 + 1), float(T0 + 2)], "image": [PNG, None, b"junk"]}),
        mixed,
    )
    df, counts = read_frames(mixed)
    assert df["image"].tolist() == [PNG, None]
    assert counts["image_absent"] == 1 and counts["bad_image"] == 1


def test_safe_drive_id():
    assert safe_drive_id("b0c9d2329ad1606b|2018-08-02--08-34-47--40") == (
        "b0c9d2329ad1606b_2018-08-02--08-34-47--40"
    )
    assert safe_drive_id("../x") == "x" and safe_drive_id("a/b..c") == "a_b_c"
    assert safe_drive_id("..") == "drive"


# ------------------------------------------------------------------- ingest of such logs
def _ingest(capsys, src, store, *extra):
    from mapfeat.cli import main

    capsys.readouterr()
    rc = main(["ingest", "--src", str(src), "--store", str(store), "--workers", "1", *extra])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_ingest_keeps_a_drive_whose_frames_have_no_images(tmp_path, capsys):
    from mapfeat.store import Store

    d = tmp_path / "src" / "drives" / "d1"
    d.mkdir(parents=True)
    (d / "gps.csv").write_text(f"ts,lat,lon\n{T0},47,8\n{T0 + 1},47.0001,8\n")
    (d / "can.csv").write_text(f"ts,steering_deg,speed_kmh\n{T0},1.5,30\n")
    pq.write_table(pa.table({"ts": [float(T0), T0 + 0.05]}), d / "frames.parquet")
    rc, out, err = _ingest(capsys, tmp_path / "src", tmp_path / "store")
    assert rc == 0, err
    st = Store(tmp_path / "store")
    assert len(st.read("gps", "d1")) == 2 and len(st.read("can", "d1")) == 1
    frames = st.read("frames", "d1")
    assert len(frames) == 2 and frames["image"].isna().all()
    assert "ingest: note: drive 'd1': frames.parquet: 2 frame(s) without image bytes" in out


def test_ingest_tz_and_millisecond_notes(tmp_path, capsys):
    from mapfeat.store import Store

    d = tmp_path / "src" / "drives" / "d1"
    d.mkdir(parents=True)
    (d / "gps.csv").write_text(
        "ts,lat,lon\n2024-01-15 12:00:00,47,8\n2024-01-15 12:00:01,47,8.0001\n"
    )
    (d / "can.csv").write_text(f"ts,steering_deg,speed_kmh\n{T0 * 1000},1.5,30\n")
    rc, out, _ = _ingest(capsys, tmp_path / "src", tmp_path / "s1")
    assert rc == 0
    assert "gps.csv: 2 time(s) without a UTC offset read as UTC (give --tz ZONE" in out
    assert "can.csv: epoch times read as milliseconds (detected by magnitude)" in out
    assert Store(tmp_path / "s1").read("gps", "d1")["ts"].iloc[0] == pd.Timestamp(
        "2024-01-15T12:00:00Z"
    )
    rc, out, _ = _ingest(capsys, tmp_path / "src", tmp_path / "s2", "--tz", "Europe/Zurich")
    assert rc == 0 and "read as Europe/Zurich local time" in out
    st = Store(tmp_path / "s2")
    assert st.read("gps", "d1")["ts"].iloc[0] == pd.Timestamp("2024-01-15T11:00:00Z")
    assert st.manifest("gps", "d1")["params"]["tz"] == "Europe/Zurich"
    rc, _, err = _ingest(capsys, tmp_path / "src", tmp_path / "s3", "--tz", "Nowhere/Land")
    assert rc == 2 and "unknown time zone 'Nowhere/Land'" in err


def test_ingest_suggests_a_safe_drive_id(tmp_path, capsys):
    src = tmp_path / "src" / "drives"
    for name in ("ok", "b0c9d2329ad1606b|2018-08-02--08-34-47--40"):
        (src / name).mkdir(parents=True)
        (src / name / "gps.csv").write_text(f"ts,lat,lon\n{T0},47,8\n")
    rc, _, err = _ingest(capsys, tmp_path / "src", tmp_path / "store")
    assert rc == 1
    assert "rename the folder, e.g. to 'b0c9d2329ad1606b_2018-08-02--08-34-47--40'" in err


def test_match_gps_prints_dropped_years_with_the_row(tmp_path, capsys):
    import shapely

    from mapfeat.cli import main
    from mapfeat.graph import RoadGraph

    road = shapely.LineString([(8.5, 47.4), (8.51, 47.4)])
    graph = RoadGraph.from_tables(
        pd.DataFrame(
            [
                {
                    "edge_id": 0,
                    "u": 0,
                    "v": 1,
                    "geometry": road,
                    "oneway": False,
                    "highway": "primary",
                }
            ]
        )
    )
    graph.save(tmp_path / "g")
    pts = [(0, "2020-01-01T00:00:00Z"), (1, "2150-01-01T00:00:00Z"), (2, "2020-01-01T00:00:02Z")]
    trk = "".join(
        f'<trkpt lat="47.4" lon="{8.5 + 0.0002 * (i + 1)}"><time>{t}</time></trkpt>' for i, t in pts
    )
    gpx = tmp_path / "f.gpx"
    gpx.write_text(f"<gpx><trk><trkseg>{trk}</trkseg></trk></gpx>")
    argv = [
        "match",
        "--graph",
        str(tmp_path / "g"),
        "--gps",
        str(gpx),
        "--out",
        str(tmp_path / "o"),
    ]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert f"match: note: {gpx}: row 2: 1 time(s) before 1970 or after 2100 dropped" in err
