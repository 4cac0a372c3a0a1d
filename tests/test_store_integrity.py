"""The store's integrity: bit rot, stale and orphaned data, quarantine, frame images.

Every case builds its store in code (ingest of small CSV drives, or ``Store.write`` with
the manifests the jobs write) and damages it the way disks and people do: single-bit
flips inside a partition's data pages, a truncated file, ``rm -rf`` of an input
partition, an outside rewrite of a partition without a manifest, a killed writer's temp
file and a missing sidecar, a decompression-bomb PNG and a truncated PNG among a drive's
frames.
"""

from __future__ import annotations

import io
import json
import random
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from mapfeat.cli import main
from mapfeat.errors import StoreError
from mapfeat.store import Store, ingest, open_store
from mapfeat.store.store import _HOST

T0 = pd.Timestamp("2024-05-01T08:00:00Z")


# --------------------------------------------------------------------------- helpers
def cli(capsys, *argv) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def gps_frame(n: int, lat0: float = 48.1, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    return pd.DataFrame(
        {
            "ts": T0 + pd.to_timedelta(np.arange(n) * 0.1, unit="s"),
            "lat": lat0 + np.cumsum(rng.normal(0, 1e-5, n)),
            "lon": 11.5 + np.cumsum(rng.normal(0, 1e-5, n)),
            "speed_kmh": rng.uniform(0, 60, n),
        }
    )


def make_src(tmp_path: Path, drives: dict[str, int]) -> Path:
    """``SRC/drives/<id>/gps.csv`` with ``n`` fixes each (epoch seconds)."""
    src = tmp_path / "src"
    for k, (drive, n) in enumerate(drives.items()):
        d = src / "drives" / drive
        d.mkdir(parents=True)
        df = gps_frame(n, lat0=48.1 + k * 0.01, seed=k)
        df["ts"] = df["ts"].astype("int64") / 1e9
        df.to_csv(d / "gps.csv", index=False, float_format="%.7f")
    return src


def page_ranges(path: Path) -> list[tuple[int, int]]:
    """Byte ranges of every column chunk's pages (headers and data) in a Parquet file."""
    md = pq.ParquetFile(path).metadata
    out = []
    for rg in range(md.num_row_groups):
        for c in range(md.num_columns):
            cc = md.row_group(rg).column(c)
            start = cc.dictionary_page_offset if cc.has_dictionary_page else cc.data_page_offset
            out.append((start, start + cc.total_compressed_size))
    return out


def flip(data: bytes, ranges, rng: random.Random) -> tuple[bytes, int]:
    a, b = rng.choice(ranges)
    pos = rng.randrange(a, b)
    out = bytearray(data)
    out[pos] ^= 1 << rng.randrange(8)
    return bytes(out), pos


def png_bytes(w: int, h: int) -> bytes:
    """A noisy RGB PNG (a few bytes per pixel: truncating it cuts into the image data)."""
    from PIL import Image

    pixels = np.random.default_rng(w * h).integers(0, 256, (h, w, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, "PNG")
    return buf.getvalue()


def bomb_png(side: int = 20000) -> bytes:
    """A well-formed ``side`` x ``side`` 1-bit PNG: zlib of zero rows, ~a few hundred kB
    for 20000² (400 Mpx, 1.2 GB decoded as RGB)."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return (
            struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        )

    row = b"\x00" * (1 + (side + 7) // 8)
    comp = zlib.compressobj(9)
    idat = b"".join(comp.compress(row) for _ in range(side)) + comp.flush()
    ihdr = struct.pack(">IIBBBBB", side, side, 1, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


# ------------------------------------------------------------------------- bit rot
def test_bit_flips_in_data_pages_never_read_back_silently(tmp_path):
    store = Store(tmp_path / "st")
    df = gps_frame(3000)
    path = store.write("gps", "d", df, {"fingerprint": "f"})
    good = path.read_bytes()
    ranges = page_ranges(path)
    rng = random.Random(7)
    raised = 0
    for _ in range(60):
        bad, pos = flip(good, ranges, rng)
        path.write_bytes(bad)
        try:
            back = store.read("gps", "d")
        except StoreError as exc:
            assert "unreadable partition" in str(exc)
            raised += 1
        else:  # a flip in a page header's statistics: the values are untouched
            for col in ("ts", "lat", "lon", "speed_kmh"):
                assert np.array_equal(back[col].to_numpy(), df[col].to_numpy()), (pos, col)
        # whatever the bit, the partition is reported damaged and is never "current"
        assert not store.is_current("gps", "d", "f"), pos
        assert store.check("gps", "d") is not None, pos
        assert store.check("gps", "d", deep=True) is not None, pos
        with pytest.raises(StoreError, match="damaged partition"):
            store.input_fingerprint("gps", "d")
    # the page CRCs catch nearly every flip on read (the rest hit page-header statistics
    # and leave the values intact); the content hash catches all
    assert raised >= 50
    path.write_bytes(good)
    assert store.check("gps", "d", deep=True) is None and store.is_current("gps", "d", "f")


def test_sidecar_holds_the_files_content_hash(tmp_path):
    import hashlib

    store = Store(tmp_path)
    path = store.write("gps", "d", gps_frame(10), {"fingerprint": "f"})
    side = json.loads((path.parent / "_manifest.json").read_text())
    assert side["content"] == {
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "size": path.stat().st_size,
    }
    footer = store.manifest("gps", "d")
    assert {k: v for k, v in side.items() if k != "content"} == footer


def test_verify_lists_damage_quarantines_and_force_ingest_repairs(capsys, tmp_path):
    src = make_src(tmp_path, {"A": 2000, "B": 300})
    st_dir = tmp_path / "store"
    assert cli(capsys, "ingest", "--src", src, "--store", st_dir, "--workers", 1)[0] == 0
    rc, out, _ = cli(capsys, "verify", "--store", st_dir)
    assert rc == 0 and "2 partitions checked: 0 damaged, 0 stale" in out
    path = st_dir / "gps" / "drive_id=A" / "part-0.parquet"
    bad, _ = flip(path.read_bytes(), page_ranges(path), random.Random(3))
    path.write_bytes(bad)
    # match/extract read through Store: the bad page fails the read
    with pytest.raises(StoreError):
        Store(st_dir).read("gps", "A")
    rc, out, err = cli(capsys, "verify", "--store", st_dir)
    assert rc == 1
    assert [ln for ln in out.splitlines() if ln.startswith("damaged")] == [
        ln for ln in out.splitlines() if ln.startswith("damaged: gps/drive_id=A: ")
    ]
    assert "1 damaged, 0 stale" in out and "mapfeat verify: 1 damaged" in err
    assert set(Store(st_dir).quarantined()) == {("gps", "A")}
    # quarantined: left out of the views (one warning line), the rest reads
    capsys.readouterr()
    con = open_store(st_dir)
    assert con.execute("SELECT DISTINCT drive_id FROM gps").fetchall() == [("B",)]
    warn = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("mapfeat")]
    assert len(warn) == 1 and "gps/drive_id=A (quarantined: " in warn[0]
    assert con.execute("SELECT stage, drive_id FROM errors").fetchall() == [("quarantine_gps", "A")]
    # the source is unchanged, yet ingest rewrites the damaged partition (never current)
    rc, out, _ = cli(capsys, "ingest", "--src", src, "--store", st_dir, "--workers", 1)
    assert rc == 0 and "1 written" in out
    assert len(Store(st_dir).read("gps", "A")) == 2000
    assert Store(st_dir).quarantined() == {}  # the rewrite lifted the quarantine
    assert cli(capsys, "verify", "--store", st_dir)[0] == 0


# ---------------------------------------------------------------------- truncation
def test_truncated_partition_is_left_out_and_ingest_repairs_it(capsys, tmp_path):
    src = make_src(tmp_path, {"A": 500, "B": 400})
    st_dir = tmp_path / "store"
    assert cli(capsys, "ingest", "--src", src, "--store", st_dir, "--workers", 1)[0] == 0
    path = st_dir / "gps" / "drive_id=A" / "part-0.parquet"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    q = "SELECT drive_id, count(*) AS n FROM gps GROUP BY 1 ORDER BY 1"
    csv = tmp_path / "q.csv"

    def query(sql: str) -> tuple[int, list[str], str]:
        rc, _, err = cli(capsys, "query", "--store", st_dir, sql, "--format", "csv", "--out", csv)
        return rc, csv.read_text().replace('"', "").split() if rc == 0 else [], err

    rc, out, err = query(q)
    assert rc == 0, err
    assert out == ["drive_id,n", "B,400"]
    lines = [ln for ln in err.splitlines() if ln.startswith("mapfeat")]
    assert len(lines) == 1 and "gps/drive_id=A (truncated" in lines[0]
    rc, out, _ = query("SELECT stage, drive_id FROM errors")
    assert out == ["stage,drive_id", "quarantine_gps,A"]
    rc, out, err = cli(capsys, "ingest", "--src", src, "--store", st_dir, "--force", "--workers", 1)
    assert rc == 0, err
    assert len(Store(st_dir).read("gps", "A")) == 500
    rc, out, err = query(q)
    assert out == ["drive_id,n", "A,500", "B,400"] and "warning" not in err


def test_truncated_partition_is_rewritten_by_a_plain_ingest_too(tmp_path):
    src = make_src(tmp_path, {"A": 100})
    ingest(src, tmp_path / "st", workers=1)
    path = tmp_path / "st" / "gps" / "drive_id=A" / "part-0.parquet"
    path.write_bytes(path.read_bytes()[:-100])
    rows = ingest(src, tmp_path / "st", workers=1)
    assert rows[0]["status"] == "ok" and rows[0]["written"] == ["gps"]
    assert len(Store(tmp_path / "st").read("gps", "A")) == 100


def test_damaged_error_record_does_not_hide_the_others(tmp_path):
    store = Store(tmp_path)
    store.record_error("match", "a", "x")
    store.record_error("match", "b", "y")
    rec = tmp_path / "errors" / "stage=match" / "drive_id=a" / "part-0.parquet"
    rec.write_bytes(rec.read_bytes()[:20])
    assert store.errors()["drive_id"].tolist() == ["b"]
    assert open_store(tmp_path).execute("SELECT drive_id FROM errors").fetchall() == [("b",)]


# ------------------------------------------------------------ stale and orphaned data
def _write_derived(store: Store, drive: str) -> None:
    """matched/route/features of one drive, with the lineage the jobs record."""
    gps_fp = store.manifest("gps", drive)["fingerprint"]
    ts = store.read("gps", drive)["ts"]
    man = {"fingerprint": f"m-{gps_fp}", "inputs": {"gps": gps_fp, "can": None}}
    store.write("route", drive, pd.DataFrame({"segment": [0], "seq": [0], "edge_id": [1]}), man)
    store.write(
        "matched",
        drive,
        pd.DataFrame({"ts": ts, "edge_id": 1, "segment": 0, "offset_m": 1.0}),
        man,
    )
    inputs = {
        "matched": store.manifest("matched", drive)["fingerprint"],
        "route": store.manifest("route", drive)["fingerprint"],
        "can": None,
        "params": {},
    }
    store.write(
        "features",
        drive,
        pd.DataFrame({"ts": ts, "segment": 0, "s_m": 1.0}),
        {"fingerprint": store.fingerprint(inputs), "inputs": inputs},
    )


@pytest.fixture()
def derived_store(tmp_path) -> Path:
    src = make_src(tmp_path, {"A": 30, "B": 20})
    st_dir = tmp_path / "store"
    ingest(src, st_dir, workers=1)
    for d in ("A", "B"):
        _write_derived(Store(st_dir), d)
    return st_dir


def test_removed_input_hides_the_drive_and_verify_says_stale(capsys, derived_store):
    st = Store(derived_store)
    shutil.rmtree(derived_store / "gps" / "drive_id=B")
    capsys.readouterr()
    con = open_store(derived_store)
    assert con.execute("SELECT DISTINCT drive_id FROM samples").fetchall() == [("A",)]
    assert con.execute("SELECT DISTINCT drive_id FROM matched").fetchall() == [("A",)]
    assert st.stale_inputs("features", "A") == [] and st.stale_inputs("matched", "A") == []
    assert st.stale_inputs("matched", "B") == ["gps (gone)"]
    err = capsys.readouterr().err
    assert "matched/drive_id=B (its gps partition is gone" in err
    rc, out, _ = cli(capsys, "verify", "--store", derived_store)
    assert rc == 1
    stale = sorted(ln.split(":")[1].strip() for ln in out.splitlines() if ln.startswith("stale"))
    assert stale == ["matched/drive_id=B", "route/drive_id=B"]
    assert "computed from inputs since gps (gone)" in out


def test_changed_input_makes_derived_stale(capsys, derived_store, tmp_path):
    st = Store(derived_store)
    # an outside tool rewrites B's gps (no manifest): the lineage sees the change
    path = derived_store / "gps" / "drive_id=B" / "part-0.parquet"
    tbl = pq.read_table(path).replace_schema_metadata(None)
    pq.write_table(tbl.set_column(2, "lat", pa.array(np.full(len(tbl), 10.0))), path)
    (path.parent / "_manifest.json").unlink()
    assert st.stale_inputs("matched", "B") == ["gps (changed)"]
    assert st.stale_inputs("features", "B") == []  # its match is unchanged ...
    rc, out, _ = cli(capsys, "verify", "--store", derived_store)
    assert rc == 1 and "stale: matched/drive_id=B" in out  # ... but verify names the match


def test_partition_without_manifest_has_a_content_fingerprint(tmp_path):
    from mapfeat.extract.store_job import _part_fp
    from mapfeat.match.config import MatchConfig
    from mapfeat.match.store_job import drive_fingerprint

    store = Store(tmp_path)
    part = tmp_path / "gps" / "drive_id=X" / "part-0.parquet"
    part.parent.mkdir(parents=True)
    df = gps_frame(50)
    df.insert(0, "drive_id", "X")
    pq.write_table(pa.Table.from_pandas(df, preserve_index=False), part)
    cfg = MatchConfig(odometry=False)
    fp1 = drive_fingerprint(store, "X", {}, cfg)
    p1 = _part_fp(store, "gps", "X")
    df["lat"] += 0.8  # the same rows and columns, other values
    pq.write_table(pa.Table.from_pandas(df, preserve_index=False), part)
    assert drive_fingerprint(store, "X", {}, cfg) != fp1
    assert _part_fp(store, "gps", "X") != p1 and p1.startswith("content:sha256:")


@pytest.fixture(scope="module")
def line_graph(tmp_path_factory) -> Path:
    """A graph of one straight two-way road (from a GeoJSON edges file)."""
    root = tmp_path_factory.mktemp("graph")
    feats = [
        {
            "type": "Feature",
            "properties": {"u": 1, "v": 2, "edge_id": 1, "oneway": False, "highway": "primary"},
            "geometry": {"type": "LineString", "coordinates": [[11.5, 48.1], [11.52, 48.1]]},
        }
    ]
    (root / "e.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    assert main(["graph", "--edges", str(root / "e.geojson"), "--out", str(root / "g")]) == 0
    return root / "g"


def test_jobs_follow_a_removed_input(derived_store, line_graph):
    from mapfeat.extract.store_job import extract_store
    from mapfeat.match.store_job import match_store

    st = Store(derived_store)
    shutil.rmtree(derived_store / "gps" / "drive_id=B")
    # extract no longer takes B's features as current: its match has lost its gps
    rows = {r["drive_id"]: r for r in extract_store(derived_store, line_graph, workers=1)}
    assert rows["B"]["status"] == "error" and "stale" in rows["B"]["reason"]
    assert "gps (gone)" in rows["B"]["reason"]
    # match removes the orphaned match; then extract removes the orphaned features
    match_store(derived_store, line_graph, workers=1)
    assert "B" not in st.drive_ids("matched") and "B" not in st.drive_ids("route")
    extract_store(derived_store, line_graph, workers=1)
    assert "B" not in st.drive_ids("features")
    assert not (derived_store / "features" / "v1" / "drive_id=B").exists()


# --------------------------------------------------------------- sweeps at ingest
def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_ingest_sweeps_dead_writers_temp_files_and_missing_sidecars(tmp_path):
    src = make_src(tmp_path, {"A": 40})
    st_dir = tmp_path / "st"
    ingest(src, st_dir, workers=1)
    pdir = st_dir / "gps" / "drive_id=A"
    tmp = pdir / f".part-0.parquet.{_HOST}.{_dead_pid()}.{'0' * 32}.tmp"
    tmp.write_bytes(b"half a file")
    good = (pdir / "_manifest.json").read_text()
    (pdir / "_manifest.json").unlink()
    rows = ingest(src, st_dir, workers=1)
    assert rows[0]["status"] == "skipped"  # nothing to write, yet the sweep ran
    assert not tmp.exists()
    assert (pdir / "_manifest.json").read_text() == good


def test_sweep_never_hashes_a_damaged_file_as_good(tmp_path):
    store = Store(tmp_path)
    path = store.write("gps", "d", gps_frame(2000), {"fingerprint": "f"})
    bad, _ = flip(path.read_bytes(), page_ranges(path)[1:2], random.Random(1))
    path.write_bytes(bad)
    (path.parent / "_manifest.json").unlink()
    store.sweep_temp("gps", "d")
    assert not (path.parent / "_manifest.json").exists()
    assert "bad data page" in store.check("gps", "d")


# ------------------------------------------------------------------ frames images
def _frames_src(tmp_path: Path, images: dict[str, bytes]) -> Path:
    src = make_src(tmp_path, {"A": 30})
    fdir = src / "drives" / "A" / "frames"
    fdir.mkdir()
    for name, data in images.items():
        (fdir / name).write_bytes(data)
    return src


@pytest.mark.parametrize(
    ("make", "cause"),
    [
        (lambda: bomb_png(20000), "decompression bomb: Image size (400000000 pixels)"),
        (lambda: bomb_png(5000), "5000x5000 PNG image: larger than a camera frame"),
        (lambda: png_bytes(64, 48)[:-12], "unreadable image: truncated PNG file"),
        (lambda: png_bytes(64, 48)[:2000], "unreadable image: Truncated File Read"),
    ],
    ids=["bomb", "too-large", "truncated-end", "truncated-data"],
)
def test_bad_frame_images_are_rejected_at_ingest(capsys, tmp_path, make, cause):
    t = int(T0.timestamp())
    src = _frames_src(
        tmp_path, {f"{t}.png": png_bytes(64, 48), f"{t + 1}.png": make(), f"{t + 2}.png": b""}
    )
    (src / "drives" / "A" / "frames" / f"{t + 2}.png").write_bytes(png_bytes(64, 48))
    st_dir = tmp_path / "st"
    rc, out, err = cli(capsys, "ingest", "--src", src, "--store", st_dir, "--workers", 1)
    assert rc == 1
    lines = [ln for ln in err.splitlines() if ln.startswith("mapfeat")]
    assert len(lines) == 1
    assert lines[0].startswith(
        f"mapfeat ingest: rejected: drive A: frames: row 1 (frames/{t + 1}.png): "
    )
    assert cause in lines[0]
    st = Store(st_dir)
    assert st.drive_ids("gps") == ["A"] and st.drive_ids("frames") == []
    reason = st.errors("ingest").set_index("drive_id")["reason"]["A"]
    assert reason == lines[0].removeprefix("mapfeat ingest: rejected: ")
    # fixed at the source: the next run writes the frames and clears the error
    (src / "drives" / "A" / "frames" / f"{t + 1}.png").write_bytes(png_bytes(64, 48))
    assert cli(capsys, "ingest", "--src", src, "--store", st_dir, "--workers", 1)[0] == 0
    assert len(st.read("frames", "A")) == 3 and st.errors().empty


def test_frame_check_accepts_real_frames_and_names_the_row():
    from PIL import Image

    from mapfeat.store.verify import check_frame_images

    jpg = io.BytesIO()
    Image.new("RGB", (1164, 874)).save(jpg, "JPEG")
    df = pd.DataFrame(
        {
            "ts": [T0, T0, T0],
            "image": [png_bytes(1920, 1080), jpg.getvalue(), None],
            "path": [None, None, None],
        }
    )
    check_frame_images(df, "drive x: frames")  # a 1080p PNG, a comma2k19-size JPEG, none
    df.loc[1, "image"] = jpg.getvalue()[:-300]
    with pytest.raises(Exception, match=r"^drive x: frames: row 1 \(ts .*\): truncated JPEG"):
        check_frame_images(df, "drive x: frames")


def test_verify_store_api_counts(derived_store):
    from mapfeat.store.verify import verify_store

    checked, findings = verify_store(derived_store)
    assert checked == 2 * 4 and findings == []


def test_open_store_verify_leaves_out_a_rotten_partition(capsys, tmp_path):
    store = Store(tmp_path)
    for d in ("a", "b"):
        store.write("gps", d, gps_frame(2000), {"fingerprint": "f"})
    path = Path(store.path("gps", "a"))
    lat = page_ranges(path)[2]  # the lat column chunk
    rng = random.Random(5)
    for _ in range(20):  # a flip that changes a latitude, which DuckDB reads silently
        bad, _ = flip(path.read_bytes(), [lat], rng)
        path.write_bytes(bad)
        try:
            silent = open_store(tmp_path).execute("SELECT count(*) FROM gps").fetchone()
        except Exception:  # noqa: BLE001 - this flip broke the page: try another
            store.write("gps", "a", gps_frame(2000), {"fingerprint": "f"})
            continue
        break
    assert silent == (4000,)
    capsys.readouterr()
    con = open_store(tmp_path, verify=True)
    assert con.execute("SELECT DISTINCT drive_id FROM gps").fetchall() == [("b",)]
    assert "gps/drive_id=a (content hash mismatch" in capsys.readouterr().err
    stages = con.execute("SELECT stage, drive_id FROM errors").fetchall()
    assert stages == [("quarantine_gps", "a")]


def test_sweep_adds_the_hash_to_an_older_sidecar(tmp_path):
    store = Store(tmp_path)
    path = store.write("gps", "d", gps_frame(20), {"fingerprint": "f"})
    side = path.parent / "_manifest.json"
    full = side.read_text()
    older = {k: v for k, v in json.loads(full).items() if k != "content"}
    side.write_text(json.dumps(older, sort_keys=True, indent=1) + "\n")  # as written before
    store.sweep_temp("gps", "d")
    assert "content" in json.loads(side.read_text()) and side.read_text() == full
