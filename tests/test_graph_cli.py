"""``mapfeat graph`` through the CLI: success, summary, and bad input (one line, exit 2,
no output folder left behind)."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import duckdb
import osmium
import pytest

from mapfeat.cli import main
from mapfeat.graph import RoadGraph

TINY_TOWN = Path(__file__).resolve().parents[1] / "mapfeat" / "data" / "tiny_town.osm"


def to_pbf(src: Path, dst: Path) -> Path:
    w = osmium.SimpleWriter(str(dst))
    try:
        for obj in osmium.FileProcessor(str(src)):
            w.add(obj)
    finally:
        w.close()
    return dst


def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    rc = main(["graph", *args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_cli_builds_tiny_town(tmp_path, capsys):
    out = tmp_path / "g"
    rc, stdout, _ = run_cli(["--osm", str(TINY_TOWN), "--out", str(out)], capsys)
    assert rc == 0
    assert "23 nodes, 47 directed edges" in stdout and "2 traffic signals, 2 crossings" in stdout
    names = sorted(p.name for p in out.iterdir())
    assert names == [".mapfeat-output.json", "edges.parquet", "meta.json", "nodes.parquet"]
    meta = json.loads((out / "meta.json").read_text())
    assert meta["version"] == 1 and meta["source"]["kind"] == "osm"
    assert meta["projection"]["proj"].startswith("+proj=tmerc")
    assert meta["counts"]["edges"] == 47 and "speed_limit_kmh_by_highway" in meta["defaults"]
    assert "built_at" in meta
    # DuckDB without extensions
    rows = duckdb.sql(f"select count(*), sum(length_m) > 0 from '{out}/edges.parquet'").fetchall()
    assert rows == [(47, True)]
    assert RoadGraph.load(out).n_edges == 47
    # the service flag
    rc, stdout, _ = run_cli(["--osm", str(TINY_TOWN), "--out", str(out), "--service"], capsys)
    assert rc == 0 and "50 directed edges" in stdout


def bad_inputs(tmp_path: Path) -> dict[str, tuple[list[str], str]]:
    pbf = to_pbf(TINY_TOWN, tmp_path / "town.osm.pbf")
    trunc = tmp_path / "trunc.osm.pbf"
    trunc.write_bytes(pbf.read_bytes()[: pbf.stat().st_size // 2])
    trunc_xml = tmp_path / "trunc.osm"
    trunc_xml.write_bytes(TINY_TOWN.read_bytes()[:3000])
    html = tmp_path / "page.osm"
    html.write_text("<html><body>hello</body></html>")
    foot = tmp_path / "foot.osm.gz"
    foot.write_bytes(
        gzip.compress(
            b'<osm version="0.6"><node id="1" lat="0" lon="0"/><node id="2" lat="0" lon="0.001"/>'
            b'<way id="1"><nd ref="1"/><nd ref="2"/><tag k="highway" v="footway"/></way></osm>'
        )
    )
    dtd = tmp_path / "dtd.osm"
    dtd.write_text('<?xml version="1.0"?><!DOCTYPE osm SYSTEM "x.dtd"><osm version="0.6"></osm>')
    no_uv = tmp_path / "no_uv.geojson"
    no_uv.write_text(
        json.dumps(
            {
                "type": "FeatureCollection",
                "features": [
                    {
                        "type": "Feature",
                        "properties": {"u": 1},
                        "geometry": {"type": "LineString", "coordinates": [[8, 47], [8.001, 47]]},
                    }
                ],
            }
        )
    )
    notjson = tmp_path / "edges.geojson"
    notjson.write_text("{ not json")
    return {
        "missing file": (["--osm", str(tmp_path / "nope.osm.pbf")], "no such file"),
        "truncated pbf": (["--osm", str(trunc)], "truncated"),
        "truncated xml": (["--osm", str(trunc_xml)], "truncated"),
        "not osm": (["--osm", str(html)], "not OSM"),
        "no drivable road": (["--osm", str(foot)], "no drivable road"),
        "doctype": (["--osm", str(dtd)], "DOCTYPE"),
        "edges without v": (["--edges", str(no_uv)], "missing required column 'v'"),
        "edges not json": (["--edges", str(notjson)], "not GeoJSON"),
        "edges missing": (["--edges", str(tmp_path / "nope.parquet")], "no such file"),
    }


@pytest.mark.parametrize(
    "case",
    [
        "missing file",
        "truncated pbf",
        "truncated xml",
        "not osm",
        "no drivable road",
        "doctype",
        "edges without v",
        "edges not json",
        "edges missing",
    ],
)
def test_cli_bad_input(tmp_path, capsys, case):
    args, needle = bad_inputs(tmp_path)[case]
    out = tmp_path / "out" / "graph"
    before = set(tmp_path.rglob("*"))
    rc, stdout, stderr = run_cli([*args, "--out", str(out)], capsys)
    assert rc == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("mapfeat graph: error: ") and needle in lines[0]
    assert not out.exists()
    assert set(tmp_path.rglob("*")) == before  # nothing written, no temp folders left
    assert not any(p.name.startswith(".graph.") for p in tmp_path.rglob("*"))


def test_cli_refuses_to_overwrite_other_folder(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("precious")
    rc, _, stderr = run_cli(["--osm", str(TINY_TOWN), "--out", str(out)], capsys)
    assert rc == 2 and "refusing to overwrite" in stderr
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]
