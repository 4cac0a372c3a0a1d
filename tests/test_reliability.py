"""The bad-input catalogue (issue 10), driven through the CLI (``mapfeat.cli.main``).

Every case puts one bad drive (or map, or store) beside good ones and checks what a user
relies on: the exact one-line error (file, drive, cause), the exit code, that nothing
partial is left behind, that the other drives were processed and that the failure is a
row of the ``errors`` table. See ``docs/reliability.md`` for the catalogue as a table.
"""

from __future__ import annotations

import gzip
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from mapfeat.cli import main
from mapfeat.store import Store

GOOD = "good"
BAD = "bad"


# --------------------------------------------------------------------------- helpers
def cli(capsys, *argv: str) -> tuple[int, list[str], str]:
    """Run ``mapfeat ARGV`` in-process: exit code, ``mapfeat ...`` stderr lines, stdout."""
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    lines = [ln.strip() for ln in cap.err.replace("\r", "\n").splitlines()]
    return rc, [ln for ln in lines if ln.startswith("mapfeat ")], cap.out


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> dict:
    """One small simulated town (2 drives x 1 min) and its graph, built once."""
    root = tmp_path_factory.mktemp("sim")
    assert main(["simulate", "--out", str(root / "sim"), "--minutes", "1", "--no-frames",
                 "--drives", "2", "--seed", "3", "--quiet", "--no-truth-features"]) == 0  # fmt: skip
    assert (
        main(["graph", "--osm", str(root / "sim" / "town.osm"), "--out", str(root / "graph")]) == 0
    )
    drive = root / "sim" / "drives" / "drive_000"
    gps = pd.read_csv(drive / "gps.csv")
    return {"root": root, "drive": drive, "gps": gps, "graph": root / "graph"}


def make_src(tmp_path: Path, sim: dict, bad: dict[str, bytes] | None = None) -> Path:
    """``SRC/drives/good`` (a copy of a simulated drive) plus ``SRC/drives/bad``."""
    src = tmp_path / "src"
    shutil.copytree(sim["drive"], src / "drives" / GOOD)
    if bad is not None:
        (src / "drives" / BAD).mkdir(parents=True)
        for name, data in bad.items():
            (src / "drives" / BAD / name).write_bytes(data)
    return src


def csv_bytes(df: pd.DataFrame) -> bytes:
    return df.to_csv(index=False).encode()


def errors_of(store: Path, stage: str) -> dict[str, str]:
    err = Store(store).errors(stage)
    return dict(zip(err["drive_id"], err["reason"], strict=True))


def ingest_one_bad(capsys, tmp_path, sim, files: dict[str, bytes]):
    src = make_src(tmp_path, sim, files)
    store = tmp_path / "store"
    rc, lines, out = cli(capsys, "ingest", "--src", src, "--store", store, "--workers", "1")
    return src, store, rc, lines, out


def assert_ingest_rejected(store: Path, rc: int, lines: list[str], reason: str) -> None:
    """Exit 1 (some drives done), one line naming drive+file+cause, good drive in, errors row."""
    assert rc == 1
    assert lines == [f"mapfeat ingest: drive {BAD!r}: {reason}"]
    st = Store(store)
    assert st.drive_ids("gps") == [GOOD]
    assert not (store / "gps" / f"drive_id={BAD}").exists()  # nothing partial
    assert errors_of(store, "ingest") == {BAD: reason}


# ------------------------------------------------------------------ GPS: values in rows
def test_gps_nan_inf_rows_dropped_and_counted(capsys, tmp_path, sim):
    gps = sim["gps"].copy()
    gps.loc[3, "lat"] = np.nan
    gps.loc[5, "lon"] = np.inf
    gps.loc[7, "lat"] = -np.inf
    src, store, rc, lines, _ = ingest_one_bad(capsys, tmp_path, sim, {"gps.csv": csv_bytes(gps)})
    assert rc == 0 and lines == []
    st = Store(store)
    assert len(st.read("gps", BAD)) == len(gps) - 3
    assert st.manifest("gps", BAD)["counts"]["nonfinite_coords"] == 3
    assert st.drive_ids("gps") == [BAD, GOOD]


def test_gps_all_nan_rejected(capsys, tmp_path, sim):
    gps = sim["gps"].copy()
    gps["lon"] = "nan"
    src, store, rc, lines, _ = ingest_one_bad(capsys, tmp_path, sim, {"gps.csv": csv_bytes(gps)})
    f = src / "drives" / BAD / "gps.csv"
    reason = f"TraceFileError: {f}: no usable GPS fix (row 1: lat/lon missing, NaN or infinite)"
    assert_ingest_rejected(store, rc, lines, reason)


def test_gps_out_of_range_rows_dropped_all_rejected(capsys, tmp_path, sim):
    gps = sim["gps"].copy()
    gps.loc[2, "lat"] = 91.0
    gps.loc[4, "lon"] = -180.5
    src = make_src(tmp_path / "a", sim, {"gps.csv": csv_bytes(gps)})
    rc, lines, _ = cli(capsys, "ingest", "--src", src, "--store", tmp_path / "s1", "--workers", "1")
    assert rc == 0 and lines == []
    st = Store(tmp_path / "s1")
    assert st.manifest("gps", BAD)["counts"]["out_of_range_coords"] == 2
    kept = st.read("gps", BAD)
    assert len(kept) == len(gps) - 2 and kept["lat"].abs().max() <= 90

    gps["lat"] = 123.4
    src, store, rc, lines, _ = ingest_one_bad(capsys, tmp_path, sim, {"gps.csv": csv_bytes(gps)})
    f = src / "drives" / BAD / "gps.csv"
    reason = (
        f"TraceFileError: {f}: no usable GPS fix "
        "(row 1: lat/lon out of range [-90, 90] / [-180, 180])"
    )
    assert_ingest_rejected(store, rc, lines, reason)


def test_gps_unsorted_and_duplicate_timestamps(capsys, tmp_path, sim):
    gps = sim["gps"]
    shuffled = pd.concat([gps.iloc[::-1], gps.iloc[10:15]])  # reversed, plus 5 exact copies
    src, store, rc, lines, _ = ingest_one_bad(
        capsys, tmp_path, sim, {"gps.csv": csv_bytes(shuffled)}
    )
    assert rc == 0 and lines == []
    st = Store(store)
    got = st.read("gps", BAD)
    assert len(got) == len(gps)
    assert got["ts"].is_monotonic_increasing and not got["ts"].duplicated().any()
    np.testing.assert_allclose(got["lat"].to_numpy(), gps["lat"].to_numpy())
    counts = st.manifest("gps", BAD)["counts"]
    assert counts["duplicates"] == 5 and counts["unsorted"] > 0


def test_gps_timestamps_without_timezone_are_utc(capsys, tmp_path, sim):
    gps = sim["gps"].copy()
    ts = pd.to_datetime(gps["ts"], unit="s", utc=True)
    gps["ts"] = ts.dt.strftime("%Y-%m-%dT%H:%M:%S")  # no offset
    src, store, rc, lines, _ = ingest_one_bad(capsys, tmp_path, sim, {"gps.csv": csv_bytes(gps)})
    assert rc == 0 and lines == []
    st = Store(store)
    got = st.read("gps", BAD)
    assert str(got["ts"].dt.tz) == "UTC"
    assert (got["ts"] == ts.dt.floor("s").astype("datetime64[us, UTC]")).all()
    assert st.manifest("gps", BAD)["counts"]["naive_ts"] == len(gps)


def test_gps_mixed_units_epoch_milliseconds_rejected(capsys, tmp_path, sim):
    """Epoch units by magnitude: ms rows among s are dropped; a file in ms is read as ms."""
    gps = sim["gps"].copy()
    mixed = gps.copy()
    mixed.loc[:9, "ts"] = mixed.loc[:9, "ts"] * 1000.0
    src = make_src(tmp_path / "a", sim, {"gps.csv": csv_bytes(mixed)})
    rc, lines, _ = cli(capsys, "ingest", "--src", src, "--store", tmp_path / "s1", "--workers", "1")
    assert rc == 0 and lines == []
    st = Store(tmp_path / "s1")
    assert st.manifest("gps", BAD)["counts"]["bad_ts"] == 10
    assert len(st.read("gps", BAD)) == len(gps) - 10

    in_ms = gps.assign(ts=gps["ts"] * 1000.0)
    src, store, rc, lines, out = ingest_one_bad(
        capsys, tmp_path, sim, {"gps.csv": csv_bytes(in_ms)}
    )
    assert rc == 0 and lines == []
    assert "gps.csv: epoch times read as milliseconds (detected by magnitude)" in out
    got = Store(store).read("gps", BAD)
    want = pd.to_datetime(gps["ts"], unit="s", utc=True).dt.round("us")
    assert (got["ts"].to_numpy() == want.sort_values().to_numpy()).all()


def test_gps_mixed_units_degrees_e7_rejected(capsys, tmp_path, sim):
    """Coordinates as integer 1e-7 degrees are out of range, not silently rescaled."""
    gps = sim["gps"].copy()
    gps["lat"] = (gps["lat"] * 1e7).round().astype("int64")
    gps["lon"] = (gps["lon"] * 1e7).round().astype("int64")
    src, store, rc, lines, _ = ingest_one_bad(capsys, tmp_path, sim, {"gps.csv": csv_bytes(gps)})
    f = src / "drives" / BAD / "gps.csv"
    reason = (
        f"TraceFileError: {f}: no usable GPS fix "
        "(row 1: lat/lon out of range [-90, 90] / [-180, 180])"
    )
    assert_ingest_rejected(store, rc, lines, reason)


# ----------------------------------------------------------------------------- files
def test_file_empty(capsys, tmp_path, sim):
    src, store, rc, lines, _ = ingest_one_bad(capsys, tmp_path, sim, {"gps.csv": b""})
    f = src / "drives" / BAD / "gps.csv"
    assert_ingest_rejected(store, rc, lines, f"TraceFileError: {f}: empty file")


def test_file_truncated_csv_keeps_complete_rows(capsys, tmp_path, sim):
    data = csv_bytes(sim["gps"])
    cut = data[: data.rindex(b"\n", 0, len(data) - 1) + 12]  # last row cut mid-number
    src, store, rc, lines, _ = ingest_one_bad(capsys, tmp_path, sim, {"gps.csv": cut})
    assert rc == 0 and lines == []
    st = Store(store)
    assert len(st.read("gps", BAD)) == len(sim["gps"]) - 1
    assert st.manifest("gps", BAD)["counts"]["nonfinite_coords"] == 1


def test_file_truncated_parquet(capsys, tmp_path, sim):
    full = tmp_path / "full.parquet"
    pq.write_table(pa.Table.from_pandas(sim["gps"], preserve_index=False), full)
    data = full.read_bytes()
    src, store, rc, lines, _ = ingest_one_bad(
        capsys, tmp_path, sim, {"gps.parquet": data[: len(data) // 2]}
    )
    f = src / "drives" / BAD / "gps.parquet"
    reason = (
        f"TraceFileError: {f}: unreadable: Could not open Parquet input source '{f}': "
        "Parquet magic bytes not found in footer. Either the file is corrupted or this is "
        "not a parquet file."
    )
    assert_ingest_rejected(store, rc, lines, reason)


def test_file_wrong_encoding_utf16(capsys, tmp_path, sim):
    data = sim["gps"].to_csv(index=False).encode("utf-16")
    src, store, rc, lines, _ = ingest_one_bad(capsys, tmp_path, sim, {"gps.csv": data})
    f = src / "drives" / BAD / "gps.csv"
    reason = (
        f"TraceFileError: {f}: unreadable: 'utf-8' codec can't decode byte 0xff in "
        "position 0: invalid start byte"
    )
    assert_ingest_rejected(store, rc, lines, reason)


def test_file_latin1_bytes_rejected_naming_the_file(capsys, tmp_path, sim):
    """Latin-1 bytes (even in a column mapfeat ignores) stop the file, which is named."""
    gps = sim["gps"].copy()
    gps["note"] = "Zürich"
    data = gps.to_csv(index=False).encode("latin-1")
    src, store, rc, lines, _ = ingest_one_bad(capsys, tmp_path, sim, {"gps.csv": data})
    f = src / "drives" / BAD / "gps.csv"
    assert rc == 1 and len(lines) == 1
    assert lines[0].startswith(f"mapfeat ingest: drive 'bad': TraceFileError: {f}: unreadable: ")
    assert "codec can't decode" in lines[0]
    assert Store(store).drive_ids("gps") == [GOOD]


_GPX_HEAD = '<gpx xmlns="http://www.topografix.com/GPX/1/1" creator="test" version="1.1">\n'
# GPX files with no track point, in the three ways real exporters write them
EMPTY_GPX = {
    "no_trk.gpx": _GPX_HEAD + "</gpx>",
    "no_trkseg.gpx": _GPX_HEAD + "  <trk>\n    <name>t</name>\n  </trk>\n</gpx>",
    "no_trkpt.gpx": _GPX_HEAD + "  <trk>\n    <trkseg>\n    </trkseg>\n  </trk>\n</gpx>",
}


@pytest.mark.parametrize("name", sorted(EMPTY_GPX))
def test_file_gpx_without_track_points(capsys, tmp_path, sim, name):
    data = EMPTY_GPX[name].encode()
    src, store, rc, lines, _ = ingest_one_bad(capsys, tmp_path, sim, {name: data})
    f = src / "drives" / BAD / name
    text = data.decode("utf-8", "replace")
    kind = " (only route/way points)" if ("<rtept" in text or "<wpt" in text) else ""
    reason = f"TraceFileError: {f}: GPX holds no track points (<trkpt>){kind}"
    assert_ingest_rejected(store, rc, lines, reason)


def test_file_csv_missing_columns(capsys, tmp_path, sim):
    gps = sim["gps"].drop(columns=["lon"])
    src, store, rc, lines, _ = ingest_one_bad(capsys, tmp_path, sim, {"gps.csv": csv_bytes(gps)})
    f = src / "drives" / BAD / "gps.csv"
    reason = f"TraceFileError: {f}: missing column(s) lon (columns: ts, lat, accuracy_m)"
    assert_ingest_rejected(store, rc, lines, reason)


def test_file_parquet_wrong_types(capsys, tmp_path, sim):
    gps = sim["gps"].copy()
    tbl = pa.table(
        {
            "ts": pa.array([True] * len(gps)),  # booleans are no timestamps
            "lat": pa.array(gps["lat"]),
            "lon": pa.array(gps["lon"]),
        }
    )
    p = tmp_path / "x.parquet"
    pq.write_table(tbl, p)
    src, store, rc, lines, _ = ingest_one_bad(
        capsys, tmp_path, sim, {"gps.parquet": p.read_bytes()}
    )
    f = src / "drives" / BAD / "gps.parquet"
    reason = (
        f"TraceFileError: {f}: no usable GPS fix "
        "(row 1: unparseable timestamp (use ISO-8601 or epoch seconds))"
    )
    assert_ingest_rejected(store, rc, lines, reason)


# ------------------------------------------------------------- GPS: traces at match time
@pytest.fixture(scope="module")
def match_cases(tmp_path_factory, sim) -> dict:
    """A store holding the good drive plus one drive per match-time case, matched once."""
    gps = sim["gps"]
    ts = gps["ts"].to_numpy()
    cases: dict[str, pd.DataFrame] = {}
    cases["single"] = gps.iloc[:1]
    one = gps.copy()
    one["ts"] = ts[0]
    cases["onets"] = one
    gap = gps.copy()
    gap.loc[30:, "ts"] = ts[30:] + 3 * 86400.0
    cases["gapdays"] = gap
    dup = gps.copy()
    dup.loc[1::5, "ts"] = ts[0:-1:5][: len(dup.loc[1::5])]  # every 5th fix repeats a ts
    cases["dupts"] = dup
    jump = gps.copy()
    jump.loc[30, "lat"] = jump.loc[30, "lat"] + 0.09  # ~10 km north, one fix
    cases["jump"] = jump
    far = gps.copy()
    far["lat"] = far["lat"] + 1.0  # ~111 km from every road
    cases["far"] = far
    swapped = gps.copy()
    swapped["lat"], swapped["lon"] = gps["lon"].to_numpy(), gps["lat"].to_numpy()
    cases["swapped"] = swapped
    root = tmp_path_factory.mktemp("matchcases")
    src = root / "src"
    shutil.copytree(sim["drive"], src / "drives" / GOOD)
    for name, df in cases.items():
        (src / "drives" / name).mkdir(parents=True)
        df.to_csv(src / "drives" / name / "gps.csv", index=False)
    store = root / "store"
    # 0 today; 1 once an all-at-one-timestamp trace is refused at ingest (see the xfail)
    assert main(["ingest", "--src", str(src), "--store", str(store), "--workers", "1"]) in (0, 1)
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = main(["match", "--graph", str(sim["graph"]), "--store", str(store), "--workers", "1"])
    lines = [ln for ln in err.getvalue().splitlines() if ln.startswith("mapfeat ")]
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        xrc = main(
            ["extract", "--graph", str(sim["graph"]), "--store", str(store), "--workers", "1"]
        )
    return {"store": store, "rc": rc, "lines": lines, "cases": cases, "extract_rc": xrc}


def _matched(mc: dict, drive: str) -> pd.DataFrame:
    return Store(mc["store"]).read("matched", drive)


def test_match_single_fix(match_cases):
    m = _matched(match_cases, "single")
    assert len(m) == 1 and m["edge_id"].notna().all()
    assert len(Store(match_cases["store"]).read("route", "single")) == 1


def test_match_duplicate_timestamps_with_different_positions(match_cases):
    """Fixes sharing a timestamp (not exact copies) are kept: one matched row per fix."""
    st = Store(match_cases["store"])
    n = len(match_cases["cases"]["dupts"])
    gps = st.read("gps", "dupts")
    assert len(gps) == n and gps["ts"].duplicated().sum() == len(range(1, n, 5))
    m = st.read("matched", "dupts")
    assert len(m) == n and m["edge_id"].notna().all()


def test_match_gap_of_days_splits_segments(match_cases):
    m = _matched(match_cases, "gapdays")
    assert len(m) == len(match_cases["cases"]["gapdays"])
    seg = m["segment"].to_numpy()
    assert (seg[:30] == seg[0]).all() and (seg[30:] == seg[30]).all() and seg[30] != seg[0]


def test_match_10km_jump_leaves_that_fix_unmatched(match_cases):
    m = _matched(match_cases, "jump")
    assert len(m) == len(match_cases["cases"]["jump"])
    assert m["edge_id"].isna().tolist() == [i == 30 for i in range(len(m))]
    good = _matched(match_cases, GOOD)
    assert m["edge_id"].notna().sum() == len(m) - 1 and good["edge_id"].notna().all()


def test_extract_beside_bad_traces(match_cases, sim):
    """Every drive gets features or an errors row; the good one its full 0.1 s grid."""
    st = Store(match_cases["store"])
    assert match_cases["extract_rc"] in (0, 1)
    failed = set(errors_of(match_cases["store"], "extract"))
    assert set(st.drive_ids("features")) | failed == set(st.drive_ids("matched"))
    ts = sim["gps"]["ts"]
    grid = round((ts.iloc[-1] - ts.iloc[0]) / 0.1) + 1
    assert len(st.read("features", GOOD)) == grid
    assert len(st.read("features", "single")) == 1


def test_match_other_drives_done(match_cases):
    st = Store(match_cases["store"])
    assert GOOD in st.drive_ids("matched")
    assert len(st.read("matched", GOOD)) == len(st.read("gps", GOOD))


def test_match_far_from_every_road_is_an_error(match_cases):
    assert match_cases["rc"] == 1
    assert "far" in errors_of(match_cases["store"], "match")
    assert "far" not in Store(match_cases["store"]).drive_ids("matched")
    assert any("drive far:" in ln and "road" in ln for ln in match_cases["lines"])


def test_match_lat_lon_swapped_detected_from_graph_bounds(match_cases):
    reasons = errors_of(match_cases["store"], "match")
    assert "swapped" in reasons.get("swapped", "")
    assert any(ln.startswith("mapfeat match: drive swapped:") and "swapped" in ln
               for ln in match_cases["lines"])  # fmt: skip


def test_gps_all_fixes_at_one_timestamp_is_kept_and_flagged(match_cases):
    """Documented repair (docs/match.md): no time axis, so the matcher drops its speed
    bound and follows the fixes; ingest flags the drive in its manifest."""
    st = Store(match_cases["store"])
    assert "onets" in st.drive_ids("gps")
    assert "onets" not in errors_of(match_cases["store"], "ingest")
    counts = json.dumps(st.manifest("gps", "onets"))
    assert '"all_one_timestamp"' in counts
    route = st.read("route", "onets")
    assert len(route) >= 1


def test_match_single_trace_file_bad_input_leaves_no_output(capsys, tmp_path, sim):
    f = tmp_path / "trace.csv"
    f.write_bytes(b"")
    out = tmp_path / "out"
    rc, lines, _ = cli(capsys, "match", "--graph", sim["graph"], "--gps", f, "--out", out)
    assert rc == 2
    assert lines == [f"mapfeat match: error: {f}: empty file"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trace.csv"]


# ------------------------------------------------------------------------------ maps
def _graph_fails(capsys, tmp_path, osm: Path, cause: str) -> None:
    out = tmp_path / "g"
    rc, lines, _ = cli(capsys, "graph", "--osm", osm, "--out", out)
    assert rc == 2
    assert len(lines) == 1
    assert lines == [f"mapfeat graph: error: {osm}: {cause}"]
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_map_truncated_pbf(capsys, tmp_path):
    import osmium

    import mapfeat

    tiny_town = Path(mapfeat.__file__).resolve().parent / "data" / "tiny_town.osm"
    pbf = tmp_path / "whole.osm.pbf"
    with osmium.SimpleWriter(str(pbf)) as writer:
        for obj in osmium.FileProcessor(str(tiny_town)):
            writer.add(obj)
    data = pbf.read_bytes()
    osm = tmp_path / "cut.osm.pbf"
    osm.write_bytes(data[: len(data) // 2])
    _graph_fails(
        capsys,
        tmp_path,
        osm,
        "not a readable OSM file (truncated or corrupt?): PBF error: unexpected EOF",
    )


def test_map_xml_not_osm(capsys, tmp_path):
    osm = tmp_path / "x.osm"
    osm.write_text('<?xml version="1.0"?>\n<gpx version="1.1"><trk/></gpx>\n')
    _graph_fails(capsys, tmp_path, osm, "XML is not OSM (root element <gpx>, expected <osm>)")


def test_map_doctype_entities_refused(capsys, tmp_path):
    osm = tmp_path / "lol.osm"
    osm.write_text(
        '<?xml version="1.0"?>\n<!DOCTYPE osm [<!ENTITY a "aaaaaaaaaa">'
        '<!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;">]>\n'
        '<osm version="0.6"><node id="1" lat="0" lon="0"><tag k="name" v="&b;"/></node></osm>\n'
    )
    _graph_fails(
        capsys, tmp_path, osm, "XML with a DOCTYPE or entity declaration is refused (unsafe)"
    )


def test_map_doctype_in_gzip_refused(capsys, tmp_path):
    osm = tmp_path / "lol.osm.gz"
    osm.write_bytes(
        gzip.compress(
            b'<?xml version="1.0"?>\n<!DOCTYPE osm SYSTEM "file:///etc/passwd">\n'
            b'<osm version="0.6"></osm>\n'
        )  # fmt: skip
    )
    _graph_fails(
        capsys, tmp_path, osm, "XML with a DOCTYPE or entity declaration is refused (unsafe)"
    )


OSM_HEAD = '<?xml version="1.0"?>\n<osm version="0.6">\n'


def test_map_ways_with_missing_nodes(capsys, tmp_path):
    """A way that names a node the file lacks keeps its present nodes; the rest builds."""
    nodes = "".join(
        f'<node id="{i}" lat="47.37{i}" lon="8.54{i}" version="1"/>\n' for i in range(1, 5)
    )
    ways = (
        '<way id="10" version="1"><nd ref="1"/><nd ref="2"/><nd ref="3"/>'
        '<tag k="highway" v="residential"/></way>\n'
        '<way id="11" version="1"><nd ref="3"/><nd ref="99"/><nd ref="4"/>'
        '<tag k="highway" v="residential"/></way>\n'
        '<way id="12" version="1"><nd ref="98"/><nd ref="97"/>'
        '<tag k="highway" v="residential"/></way>\n'
    )
    osm = tmp_path / "missing.osm"
    osm.write_text(OSM_HEAD + nodes + ways + "</osm>\n")
    out = tmp_path / "g"
    rc, lines, _ = cli(capsys, "graph", "--osm", osm, "--out", out)
    assert rc == 0 and lines == []
    edges = pq.read_table(out / "edges.parquet").to_pandas()
    assert set(edges["osm_way_id"]) <= {10, 11}
    assert 10 in set(edges["osm_way_id"])
    assert {int(n) for n in pq.read_table(out / "nodes.parquet")["node_id"].to_pylist()} <= {
        1,
        2,
        3,
        4,
    }


def test_map_no_drivable_road(capsys, tmp_path):
    nodes = "".join(f'<node id="{i}" lat="47.37{i}" lon="8.54{i}"/>\n' for i in range(1, 4))
    way = (
        '<way id="10"><nd ref="1"/><nd ref="2"/><nd ref="3"/><tag k="highway" v="footway"/></way>\n'
    )
    osm = tmp_path / "paths.osm"
    osm.write_text(OSM_HEAD + nodes + way + "</osm>\n")
    _graph_fails(capsys, tmp_path, osm, "no drivable road (motorway…living_street) in the file")


# ---------------------------------------------------------------------------- stores
@pytest.fixture()
def ingested(capsys, tmp_path, sim) -> Path:
    src = make_src(tmp_path, sim)
    shutil.copytree(sim["drive"], src / "drives" / BAD)
    store = tmp_path / "store"
    rc, lines, _ = cli(capsys, "ingest", "--src", src, "--store", store, "--workers", "1")
    assert rc == 0 and lines == []
    return store


def _bump_schema_version(path: Path, version: int = 99) -> None:
    tbl = pq.read_table(path)
    meta = dict(tbl.schema.metadata)
    meta[b"mapfeat.schema_version"] = str(version).encode()
    man = json.loads(meta[b"mapfeat.manifest"])
    man["schema_version"] = version
    meta[b"mapfeat.manifest"] = json.dumps(man).encode()
    pq.write_table(tbl.replace_schema_metadata(meta), path)


def test_store_newer_schema_version(capsys, ingested, sim):
    _bump_schema_version(ingested / "gps" / f"drive_id={BAD}" / "part-0.parquet")
    rc, lines, _ = cli(
        capsys, "match", "--graph", sim["graph"], "--store", ingested, "--workers", "1"
    )
    assert rc == 1
    reason = errors_of(ingested, "match")[BAD]
    assert "newer" in reason or "v99" in reason
    assert Store(ingested).drive_ids("matched") == [GOOD]


def test_store_partition_from_killed_job(capsys, ingested, sim):
    """A killed writer's temp file is invisible to readers and swept by the next write."""
    pdir = ingested / "gps" / f"drive_id={BAD}"
    stale = pdir / ".part-0.parquet.0123456789abcdef.tmp"
    stale.write_bytes(b"PAR1 half a file")
    old = time.time() - 2 * 3600
    os.utime(stale, (old, old))
    half = ingested / "gps" / "drive_id=half"  # killed before the rename: no part-0.parquet
    half.mkdir()
    (half / ".part-0.parquet.fedcba9876543210.tmp").write_bytes(b"PAR1 half")
    st = Store(ingested)
    assert st.drive_ids("gps") == [BAD, GOOD]
    rc, lines, out = cli(capsys, "query", "--store", ingested,
                         "SELECT drive_id, count(*) AS n FROM gps GROUP BY 1 ORDER BY 1")  # fmt: skip
    assert rc == 0 and lines == []
    assert "half" not in out and f"{len(sim['gps'])}" in out
    rc, lines, _ = cli(capsys, "ingest", "--src", ingested.parent / "src", "--store", ingested,
                       "--workers", "1", "--force")  # fmt: skip
    assert rc == 0 and lines == []
    assert not stale.exists()
    assert {p.name for p in pdir.iterdir()} == {"_manifest.json", "part-0.parquet"}


def test_store_read_only(capsys, ingested, sim, monkeypatch):
    """Writes that fail with EROFS give one line per drive and an exit code of 2.

    The tests run as root, where ``chmod`` does not stop writes; the read-only disk is
    simulated at the system-call boundary (``os.replace`` raising EROFS), which is the code
    path a real read-only mount takes.
    """
    import errno

    real = os.replace

    def erofs(a, b, *args, **kw):
        if str(ingested) in os.fspath(b):
            raise OSError(errno.EROFS, "Read-only file system")
        return real(a, b, *args, **kw)

    monkeypatch.setattr(os, "replace", erofs)
    before = sorted(str(p.relative_to(ingested)) for p in ingested.rglob("*"))
    rc, lines, _ = cli(
        capsys, "match", "--graph", sim["graph"], "--store", ingested, "--workers", "1"
    )
    assert rc == 2  # every drive failed: the job could not go on
    assert lines == [
        f"mapfeat match: drive {d}: StoreError: {ingested}/route/drive_id={d}/part-0.parquet: "
        "write failed: Read-only file system"
        for d in (BAD, GOOD)
    ]
    after = sorted(str(p.relative_to(ingested)) for p in ingested.rglob("*"))
    assert [p for p in after if p not in before and not p.endswith(("matched", "route"))] == []
    assert not [p for p in after if p.endswith(".tmp")]
