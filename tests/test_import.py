"""``mapfeat import``: comma2k19 segments, Drive360 CSVs and generic CSVs into the ingest layout."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mapfeat.cli import main
from mapfeat.errors import DriveLogError, InputError
from mapfeat.io import read_can, read_frames, read_gps
from mapfeat.store import Store, ingest

UTC0_MS = 1_533_226_488_300.0  # 2018-08-02T16:14:48.3Z, the example segment's first fix
BOOT0 = 46_408.65  # boot clock (s) at that fix
OFFSET = UTC0_MS / 1000 - BOOT0
ROUTE = "b0c9d2329ad1606b|2018-08-02--08-34-47"


def _npy(path: Path, arr) -> None:
    """Write an array the way comma2k19 does: .npy format, no file extension."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:  # np.save(str) would append ".npy"
        np.save(fh, np.asarray(arr))


def _hevc(path: Path, n: int, size=(64, 48)) -> None:
    """A raw HEVC stream whose frame i has red level 6*i (so a frame's index is visible)."""
    av = pytest.importorskip("av")
    with av.open(str(path), "w", format="hevc") as c:
        s = c.add_stream("libx265", rate=20)
        s.width, s.height, s.pix_fmt = size[0], size[1], "yuv420p"
        s.options = {"x265-params": "log-level=none"}
        for i in range(n):
            img = np.zeros((size[1], size[0], 3), np.uint8)
            img[..., 0] = 6 * i
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def make_segment(root: Path, seconds: float = 2.0, video: bool = True) -> Path:
    """A comma2k19 segment in the dataset's exact layout, with known values.

    GNSS at 10 Hz (utc_timestamp in ms, boot clock t with a 4 ms jitter), CAN at 100 Hz
    (speed 10 m/s, steering 2 deg/s ramp, on their own times), frames at 20 Hz.
    """
    seg = root / "Chunk_1" / ROUTE / "40"
    n = int(seconds * 10)
    t = BOOT0 + np.arange(n) * 0.1 + np.tile([0.0, 0.004, -0.004], n)[:n]
    gnss = np.column_stack(
        [
            37.72 + np.arange(n) * 1e-5,  # lat
            np.full(n, -122.47),  # lon
            np.full(n, 8.0),  # speed m/s
            UTC0_MS + np.arange(n) * 100.0,  # utc_timestamp, ms
            np.full(n, 33.0),  # altitude
            np.full(n, 2.5),  # bearing, deg
        ]
    )
    g = seg / "processed_log" / "GNSS" / "live_gnss_ublox"
    _npy(g / "t", t)
    _npy(g / "value", gnss)
    m = int(seconds * 100)
    can_t = BOOT0 - 0.05 + np.arange(m) * 0.01
    _npy(seg / "processed_log" / "CAN" / "speed" / "t", can_t)
    _npy(seg / "processed_log" / "CAN" / "speed" / "value", np.full((m, 1), 10.0))
    steer_t = can_t - 0.003
    _npy(seg / "processed_log" / "CAN" / "steering_angle" / "t", steer_t)
    _npy(seg / "processed_log" / "CAN" / "steering_angle" / "value", 2.0 * (steer_t - BOOT0))
    k = int(seconds * 20)
    _npy(seg / "global_pose" / "frame_times", BOOT0 - 0.1 + np.arange(k) * 0.05)
    if video:
        _hevc(seg / "video.hevc", k)
    return seg


SAFE_ID = "b0c9d2329ad1606b_2018-08-02--08-34-47--40"


# ------------------------------------------------------------------------------ comma2k19
def test_comma2k19_segment_to_ingest_layout(tmp_path, capsys):
    from PIL import Image

    seg = make_segment(tmp_path)
    assert main(["import", "comma2k19", str(seg), "--out", str(tmp_path / "src")]) == 0
    out = capsys.readouterr().out
    assert "utc_timestamp read as epoch milliseconds" in out
    assert f"boot clock -> UTC offset {OFFSET:.3f} s" in out
    drive = tmp_path / "src" / "drives" / SAFE_ID  # the route id's '|' made safe
    gps, counts = read_gps(drive / "gps.parquet")
    assert len(gps) == 20 and counts["bad_ts"] == 0
    assert gps["ts"].iloc[0] == pd.Timestamp(int(UTC0_MS), unit="ms", tz="UTC")
    assert gps["speed_kmh"].iloc[0] == pytest.approx(28.8) and gps["heading_deg"].iloc[0] == 2.5
    can, _ = read_can(drive / "can.parquet")
    # boot -> UTC: the median offset, despite the GNSS time jitter
    t_boot = (can["ts"] - pd.Timestamp(0, tz="UTC")).dt.total_seconds().to_numpy() - OFFSET
    np.testing.assert_allclose(t_boot[:3], BOOT0 - 0.05 + np.arange(3) * 0.01, atol=2e-6)
    np.testing.assert_allclose(can["speed_kmh"], 36.0)
    # steering interpolated to the speed sample times (2 deg/s ramp); held past its end
    np.testing.assert_allclose(can["steering_deg"][:-1], 2.0 * (t_boot - BOOT0)[:-1], atol=1e-4)
    assert can["steering_deg"].iloc[-1] == pytest.approx(2.0 * (BOOT0 + 1.937 - BOOT0))
    frames, fcounts = read_frames(drive / "frames.parquet")
    assert len(frames) == 20 and fcounts["image_absent"] == 0  # 20 fps -> 10 Hz
    ft = (frames["ts"] - pd.Timestamp(0, tz="UTC")).dt.total_seconds().to_numpy() - OFFSET
    np.testing.assert_allclose(ft, BOOT0 - 0.1 + np.arange(20) * 0.1, atol=2e-6)
    # the kept frames are video frames 0, 2, 4, ...: red level 6 * index
    red = [np.asarray(Image.open(io.BytesIO(b)))[..., 0].mean() for b in frames["image"]]
    np.testing.assert_allclose(red[:5], [0, 12, 24, 36, 48], atol=4)
    # ingest follows
    rows = ingest(tmp_path / "src", tmp_path / "store", workers=1)
    assert rows[0]["status"] == "ok" and Store(tmp_path / "store").drive_ids("frames") == [SAFE_ID]


def test_comma2k19_without_video_frame_times_only(tmp_path, capsys):
    seg = make_segment(tmp_path, video=False)
    assert (
        main(["import", "comma2k19", str(seg), "--out", str(tmp_path / "src"), "--drive-id", "c1"])
        == 0
    )
    assert "no video.hevc: 20 frame times at 10 Hz without images" in capsys.readouterr().out
    rows = ingest(tmp_path / "src", tmp_path / "store", workers=1)
    assert rows[0]["status"] == "ok"
    st = Store(tmp_path / "store")
    assert st.read("frames", "c1")["image"].isna().all() and len(st.read("gps", "c1")) == 20


def test_comma2k19_bad_layouts(tmp_path, capsys):
    from mapfeat.io.comma2k19 import import_comma2k19

    seg = make_segment(tmp_path, video=False)
    (seg / "processed_log" / "CAN" / "speed" / "value").unlink()
    with pytest.raises(DriveLogError, match=r"CAN/speed/value: missing"):
        import_comma2k19(seg, tmp_path / "src")
    _npy(seg / "processed_log" / "CAN" / "speed" / "value", np.ones((5, 1)))
    with pytest.raises(DriveLogError, match=r"CAN/speed: t has 200 rows, value 5"):
        import_comma2k19(seg, tmp_path / "src")
    assert not (tmp_path / "src" / "drives").exists() or not any(
        (tmp_path / "src" / "drives").iterdir()
    )
    rc = main(["import", "comma2k19", str(tmp_path / "nope"), "--out", str(tmp_path / "src")])
    assert rc == 2 and "not a comma2k19 segment folder" in capsys.readouterr().err


def test_comma2k19_existing_drive_needs_force(tmp_path):
    from mapfeat.io.comma2k19 import Comma2k19Config, import_comma2k19

    seg = make_segment(tmp_path, video=False)
    cfg = Comma2k19Config(video=False)
    import_comma2k19(seg, tmp_path / "src", config=cfg)
    with pytest.raises(InputError, match="drive folder exists"):
        import_comma2k19(seg, tmp_path / "src", config=cfg)
    import_comma2k19(seg, tmp_path / "src", config=cfg, force=True)
    assert [p.name for p in (tmp_path / "src" / "drives").iterdir()] == [SAFE_ID]


@pytest.mark.shared
def test_comma2k19_real_example_segment(shared_data, tmp_path):
    """The real example segment: its times agree with the route name's start time."""
    from mapfeat.io.comma2k19 import import_comma2k19

    seg = shared_data / "comma2k19-example"
    if not seg.is_dir():
        pytest.skip(f"{seg} not found")
    res = import_comma2k19(seg, tmp_path / "src", drive_id="ex")
    assert res["rows"] == {"gps": 579, "can": 4974, "frames": 600}
    assert res["spread_s"] < 0.1  # about 0.06 s on this segment
    gps, _ = read_gps(tmp_path / "src" / "drives" / "ex" / "gps.parquet")
    # route 2018-08-02--08-34-47 is local time (PDT, UTC-7); segment 40 starts 40 min in
    start = pd.Timestamp("2018-08-02T15:34:47Z") + pd.Timedelta(minutes=40)
    assert abs((gps["ts"].iloc[0] - start).total_seconds()) < 60
    assert gps["lat"].between(37.7, 37.8).all() and gps["lon"].between(-122.5, -122.4).all()
    can, _ = read_can(tmp_path / "src" / "drives" / "ex" / "can.parquet")
    # CAN on UTC through the boot-clock offset: within a second of the GNSS span
    assert abs((can["ts"].iloc[0] - gps["ts"].iloc[0]).total_seconds()) < 1.0
    # CAN speed and GNSS speed agree (both from the same car, m/s -> km/h)
    merged = pd.merge_asof(gps, can.rename(columns={"speed_kmh": "can_kmh"}), on="ts")
    assert (merged["speed_kmh"] - merged["can_kmh"]).abs().median() < 2.0


# -------------------------------------------------------------------------------- Drive360
def drive360_csv(path: Path, chapters=("7", "12"), n=20) -> pd.DataFrame:
    rows = []
    for ch in chapters:
        for i in range(n):
            rows.append(
                {
                    "chapter": ch,
                    "cameraFront": f"Sample1/{ch}/cameraFront/img{i:05d}.jpg",
                    "cameraRear": "",
                    "tomtom": "",
                    "canSteering": -3.5 + i,
                    "canSpeed": 30 + i * 0.5,
                    "hereMmLatitude": 47.37 + i * 1e-5,
                    "hereMmLongitude": 8.54,
                    "hereSpeedLimit": 50.0,
                    "hereSpeedLimit_2": 50.0,
                    "hereFreeFlowSpeed": 42.0,
                    "hereSignal": 120.0 - i,
                    "hereYield": np.nan,
                    "herePedestrian": 30.0,
                    "hereIntersection": 80.0 - i,
                    "hereMmIntersection": 80.0,
                    "hereSegmentExitHeading": 90.0,
                    "hereSegmentEntryHeading": 0.0,
                    "hereSegmentOthersHeading": "[-90.0, 180.0]" if i % 2 else "[]",
                    "hereCurvature": 0.001,
                    "hereCurrentHeading": 10.0,
                    "here1mHeading": 0.5,
                    "here5mHeading": 1.0,
                    "here10mHeading": 2.0,
                    "here20mHeading": 4.0,
                    "here50mHeading": 9.0,
                    "hereTurnNumber": 2,
                }
            )
    df = pd.DataFrame(rows)
    df.to_csv(path, index=False)
    return df


def _jpeg() -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (8, 8), (200, 10, 10)).save(buf, format="JPEG")
    return buf.getvalue()


def test_drive360_import_and_reference_version(tmp_path, capsys):
    csv = tmp_path / "train.csv"
    drive360_csv(csv)
    img = tmp_path / "imgs" / "Sample1" / "7" / "cameraFront" / "img00000.jpg"
    img.parent.mkdir(parents=True)
    img.write_bytes(_jpeg())
    rc = main(
        [
            "import",
            "drive360",
            str(csv),
            "--out",
            str(tmp_path / "src"),
            "--images",
            str(tmp_path / "imgs"),
        ]
    )
    assert rc == 0
    assert "0.1 s steps from 2000-01-01T00:00:00Z" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "src" / "drives").iterdir()) == ["12", "7"]
    rows = ingest(tmp_path / "src", tmp_path / "store", workers=1)
    assert [r["status"] for r in rows] == ["ok", "ok"]
    assert "features/drive360" in rows[1]["written"]
    st = Store(tmp_path / "store")
    can = st.read("can", "7")
    assert can["steering_deg"].tolist() == [-3.5 + i for i in range(20)]
    assert (can["ts"].diff().dropna() == pd.Timedelta(milliseconds=100)).all()
    frames = st.read("frames", "7")
    assert frames["image"].notna().sum() == 1 and frames["path"].iloc[1].endswith("img00001.jpg")
    # the HERE features: a separate version under mapfeat's column names, typed as features
    ref = pd.read_parquet(
        tmp_path / "store" / "features" / "drive360" / "drive_id=7" / "part-0.parquet"
    )
    assert ref["dist_intersection_m"].tolist() == [80.0 - i for i in range(20)]
    assert ref["turn_number"].dtype == "int16" and ref["dist_yield_sign_m"].isna().all()
    assert list(ref["other_roads_heading_deg"].iloc[1]) == [-90.0, 180.0]
    assert list(ref["other_roads_heading_deg"].iloc[0]) == []
    assert ref["hereMmIntersection"].iloc[0] == 80.0
    # never mixed with mapfeat's own features (features/v1, the features view)
    from mapfeat.store import open_store

    assert open_store(tmp_path / "store").execute("select count(*) from features").fetchone() == (
        0,
    )
    # a second ingest writes nothing
    again = ingest(tmp_path / "src", tmp_path / "store", workers=1)
    assert [r["status"] for r in again] == ["skipped", "skipped"]


def test_drive360_bad_csv(tmp_path, capsys):
    bad = tmp_path / "x.csv"
    bad.write_text("chapter,canSpeed\n1,2\n")
    rc = main(["import", "drive360", str(bad), "--out", str(tmp_path / "src")])
    err = capsys.readouterr().err
    assert rc == 2 and "not a Drive360 CSV: missing column(s) cameraFront, canSteering" in err


# ------------------------------------------------------------------------------- generic CSV
BMW = (
    "Time,Latitude,Longitude,Speed,Steering\n"
    "2019-05-06 14:00:00.0,48.1351,11.5820,31.0,-2.5\n"
    "2019-05-06 14:00:00.1,48.13511,11.5820,31.5,-2.0\n"
    "2019-05-06 14:00:00.2,48.13512,11.5820,32.0,-1.5\n"
)
COLS = "ts=Time,lat=Latitude,lon=Longitude,speed=Speed,steering=Steering"


def test_csv_local_time_mph_to_utc_kmh(tmp_path, capsys):
    f = tmp_path / "bmw.csv"
    f.write_text(BMW)
    args = ["import", "csv", str(f), "--out", str(tmp_path / "src"), "--columns", COLS]
    assert main([*args, "--speed-unit", "mph"]) == 2  # a local time without --tz
    assert (
        "row 1: time '2019-05-06 14:00:00.0' has no UTC offset: give --tz"
        in capsys.readouterr().err
    )
    assert main([*args, "--tz", "Europe/Berlin"]) == 2  # speed without unit
    assert "needs --speed-unit" in capsys.readouterr().err
    assert main([*args, "--speed-unit", "mph", "--tz", "Europe/Berlin"]) == 0
    assert "3 local time(s) in Europe/Berlin converted to UTC" in capsys.readouterr().out
    gps, counts = read_gps(tmp_path / "src" / "drives" / "bmw" / "gps.parquet")
    assert counts["naive_ts"] == 0  # stored with its zone: no assumption left for ingest
    assert gps["ts"].iloc[0] == pd.Timestamp("2019-05-06T12:00:00Z")  # CEST = UTC+2
    np.testing.assert_allclose(gps["speed_kmh"], np.array([31.0, 31.5, 32.0]) * 1.609344)
    can, _ = read_can(tmp_path / "src" / "drives" / "bmw" / "can.parquet")
    assert can["steering_deg"].tolist() == [-2.5, -2.0, -1.5]


@pytest.mark.parametrize(
    ("scale", "word"),
    [(1, "seconds"), (1e3, "milliseconds"), (1e6, "microseconds"), (1e9, "nanoseconds")],
)
def test_csv_epoch_units_detected_and_printed(tmp_path, capsys, scale, word):
    t0 = 1_557_144_000  # 2019-05-06T12:00:00Z
    f = tmp_path / "log.csv"
    f.write_text("t;la;lo\n" + "".join(f"{int((t0 + i) * scale)};48.1;11.5\n" for i in range(3)))
    rc = main(
        [
            "import",
            "csv",
            str(f),
            "--out",
            str(tmp_path / "src"),
            "--columns",
            "ts=t,lat=la,lon=lo",
            "--sep",
            ";",
        ]
    )
    assert rc == 0
    assert f"log.csv: t read as epoch {word} (detected by magnitude" in capsys.readouterr().out
    gps, _ = read_gps(tmp_path / "src" / "drives" / "log" / "gps.parquet")
    assert gps["ts"].tolist() == [pd.Timestamp(t0 + i, unit="s", tz="UTC") for i in range(3)]


def test_csv_column_map_errors(tmp_path, capsys):
    f = tmp_path / "a.csv"
    f.write_text(BMW)
    for cols, msg in (
        ("ts=Time,lat=Latitude", "missing lon"),
        ("ts=Time,lat=Latitude,lon=Lng", "no column(s) 'Lng' (columns: Time, Latitude"),
        ("ts=Time,lat=Latitude,lon=Longitude,alt=H", "unknown field 'alt'"),
        ("ts=Time,lat=Latitude,lon", "'lon' is not FIELD=COLUMN"),
    ):
        rc = main(
            [
                "import",
                "csv",
                str(f),
                "--out",
                str(tmp_path / "src"),
                "--columns",
                cols,
                "--tz",
                "UTC",
            ]
        )
        assert rc == 2 and msg in capsys.readouterr().err
    assert not (tmp_path / "src" / "drives").exists()


def test_csv_drive_column_splits_drives(tmp_path):
    from mapfeat.io.csvimport import import_csv

    f = tmp_path / "trips.csv"
    f.write_text(
        "trip,ts,lat,lon\na|1,2020-01-01T00:00:00Z,1,2\na|1,2020-01-01T00:00:01Z,1,2\nb,2020-01-01T00:00:00Z,3,4\n"
    )
    res = import_csv(f, tmp_path / "src", columns="drive=trip,ts=ts,lat=lat,lon=lon")
    assert res["drives"] == {"a_1": {"gps": 2}, "b": {"gps": 1}}
    assert "drive 'a|1' -> drive id 'a_1'" in res["notes"]


def test_comma2k19_bad_values_are_dropped_or_refused(tmp_path):
    from mapfeat.io.comma2k19 import Comma2k19Config, import_comma2k19

    seg = make_segment(tmp_path, video=False)
    g = seg / "processed_log" / "GNSS" / "live_gnss_ublox"
    v = np.load(g / "value")
    v[3, 3] = np.nan  # a fix without utc_timestamp
    v[4, 0] = np.inf
    _npy(g / "value", v)
    res = import_comma2k19(seg, tmp_path / "src", drive_id="d", config=Comma2k19Config(video=False))
    assert res["rows"]["gps"] == 20
    gps, counts = read_gps(tmp_path / "src" / "drives" / "d" / "gps.parquet")
    assert len(gps) == 18 and counts["bad_ts"] == 1 and counts["nonfinite_coords"] == 1
    _npy(g / "t", np.array(["a", "b"]))
    with pytest.raises(DriveLogError, match=r"live_gnss_ublox/t: not numbers"):
        import_comma2k19(seg, tmp_path / "src2")
    (g / "t").write_bytes(b"garbage, not an npy file")
    with pytest.raises(DriveLogError, match=r"live_gnss_ublox/t: not a numpy array"):
        import_comma2k19(seg, tmp_path / "src2")


def test_comma2k19_route_folder_imports_each_segment(tmp_path, capsys):
    import shutil

    seg = make_segment(tmp_path, video=False)
    shutil.copytree(seg, seg.parent / "41")
    route = seg.parent
    assert main(["import", "comma2k19", str(route), "--out", str(tmp_path / "src")]) == 0
    out = capsys.readouterr().out
    assert "40: no video.hevc" in out and "41: no video.hevc" in out
    names = sorted(p.name for p in (tmp_path / "src" / "drives").iterdir())
    assert names == [SAFE_ID, SAFE_ID.replace("--40", "--41")]
    rc = main(["import", "comma2k19", str(route), "--out", str(tmp_path / "x"), "--drive-id", "a"])
    assert rc == 2 and "holds 2 segments" in capsys.readouterr().err
