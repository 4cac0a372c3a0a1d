"""Readers of drive logs: timestamps, bad rows, GPX, CAN, frames (mapfeat.io)."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from mapfeat.errors import DriveLogError, TraceFileError
from mapfeat.io import parse_timestamps, read_can, read_frames, read_gps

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


@pytest.mark.parametrize(
    "name",
    [
        "no_trkpt.gpx",
        "no_trk.gpx",
        "no_trkseg.gpx",
        "com__graphhopper__matching__http__test-only-wpt.gpx",
    ],
)
def test_gpx_without_track_points(shared_data, name):
    path = shared_data / "graphhopper" / name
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
