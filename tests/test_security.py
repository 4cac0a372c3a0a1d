"""Security properties (issue 10): ids and names stay inside the store and the source
folder, user SQL is read-only, mapfeat's own SQL takes values as parameters, and
checkpoints load without unpickling code. See ``docs/security.md``."""

from __future__ import annotations

import ast
import re
import shutil
from pathlib import Path

import pandas as pd
import pytest

from mapfeat.cli import main
from mapfeat.errors import InputError, MapfeatError
from mapfeat.store import Store

PKG = Path(__file__).resolve().parents[1] / "mapfeat"
BAD_IDS = ["../x", "../../etc", "/etc/passwd", "a/b", "a\x00b", "..", ".hidden", "x" * 129, ""]


def cli(capsys, *argv) -> tuple[int, list[str], str]:
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    lines = [ln.strip() for ln in cap.err.replace("\r", "\n").splitlines()]
    return rc, [ln for ln in lines if ln.startswith("mapfeat ")], cap.out


def tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict:
    """A sandbox: ``box/src`` (one drive), ``box/store`` (ingested) and ``box/graph``."""
    box = tmp_path_factory.mktemp("box")
    sim = box / "sim"
    assert main(["simulate", "--out", str(sim), "--minutes", "1", "--no-frames", "--drives",
                 "1", "--seed", "5", "--quiet", "--no-truth-features"]) == 0  # fmt: skip
    assert main(["graph", "--osm", str(sim / "town.osm"), "--out", str(box / "graph")]) == 0
    src = box / "src"
    shutil.copytree(sim / "drives" / "drive_000", src / "drives" / "d1")
    store = box / "store"
    assert main(["ingest", "--src", str(src), "--store", str(store), "--workers", "1"]) == 0
    return {"box": box, "src": src, "store": store, "graph": box / "graph"}


# ----------------------------------------------------------------------- paths and ids
@pytest.mark.parametrize("bad", BAD_IDS)
def test_store_api_refuses_unsafe_drive_ids(world, tmp_path, bad):
    store = Store(tmp_path / "s")
    df = pd.DataFrame({"ts": pd.to_datetime([0], unit="s", utc=True), "lat": [1.0], "lon": [2.0]})
    with pytest.raises(InputError, match="invalid drive id"):
        store.write("gps", bad, df, {"fingerprint": "x"})
    with pytest.raises(MapfeatError):
        store.read("gps", bad)
    with pytest.raises(InputError, match="invalid drive id"):
        store.record_error("match", bad, "boom")
    assert not (tmp_path / "s").exists() or tree(tmp_path / "s") == set()
    assert not (tmp_path / "x").exists() and not (tmp_path / "b").exists()


def test_ingest_drives_option_refuses_unsafe_ids(capsys, world):
    before_box = tree(world["box"])
    ids = ["../x", "/etc", "a\x00b", "..", "d1"]
    rc, lines, _ = cli(capsys, "ingest", "--src", world["src"], "--store", world["store"],
                       "--drives", ",".join(ids), "--workers", "1", "--force")  # fmt: skip
    assert rc == 1  # d1 re-ingested, the four others refused
    assert len(lines) == 4
    for bad, line in zip(ids[:4], lines, strict=True):
        assert line.startswith(f"mapfeat ingest: drive {bad!r}: invalid drive id {bad!r}")
    assert tree(world["box"]) == before_box  # nothing created anywhere, inside or outside
    assert Store(world["store"]).drive_ids("gps") == ["d1"]


@pytest.mark.parametrize("bad", ["../x", "/etc/passwd", "a\x00b"])
def test_match_drives_option_refuses_unsafe_ids(capsys, world, bad):
    before = tree(world["box"])
    rc, lines, _ = cli(capsys, "match", "--graph", world["graph"], "--store", world["store"],
                       "--drives", bad, "--workers", "1")  # fmt: skip
    assert rc == 2
    assert lines == [f"mapfeat match: error: {world['store']}: no gps partition for drive(s) {bad}"]
    assert tree(world["box"]) == before


def test_query_out_cannot_be_inside_the_store(capsys, world):
    out = world["store"] / "gps" / "evil.parquet"
    rc, lines, _ = cli(capsys, "query", "--store", world["store"], "SELECT 1 AS x", "--out", out)
    assert rc == 2
    assert lines == [f"mapfeat query: error: {out}: --out must not be inside the store"]
    assert not out.exists()


def test_store_path_with_quotes_is_not_sql(capsys, world, tmp_path):
    """The store path goes into DuckDB as an escaped literal, not as SQL text."""
    odd = tmp_path / "it's\"; DROP VIEW gps; --"
    shutil.copytree(world["store"], odd)
    rc, lines, out = cli(capsys, "query", "--store", odd, "SELECT count(*) AS n FROM gps")
    assert rc == 0 and lines == []
    n = len(Store(world["store"]).read("gps", "d1"))
    assert re.search(rf"^\s*{n}\s*$", out, flags=re.M)


# ----------------------------------------------------------------------- user SQL
RO = "read-only store: {} statements are not allowed; use SELECT, WITH, DESCRIBE, SHOW or EXPLAIN"


@pytest.mark.parametrize(
    ("sql", "message"),
    [
        ("CREATE TABLE t AS SELECT 1", RO.format("CREATE")),
        ("DROP VIEW gps", RO.format("DROP")),
        ("COPY (SELECT * FROM gps) TO '{box}/leak.csv'", RO.format("COPY")),
        ("INSTALL httpfs", RO.format("LOAD")),  # DuckDB's statement type for INSTALL
        ("LOAD httpfs", RO.format("LOAD")),
        ("ATTACH '{box}/evil.duckdb' AS evil", RO.format("ATTACH")),
        ("SET enable_external_access = true", RO.format("SET")),
        ("SELECT 1; CREATE TABLE t AS SELECT 1", "expected exactly one SQL statement, got 2"),
        ("EXPLAIN CREATE TABLE t AS SELECT 1", RO.format("CREATE")),
        (
            "PRAGMA enable_profiling",
            "only PRAGMAs that show things are allowed (e.g. PRAGMA table_info)",
        ),
    ],
)
def test_query_statements_that_write_are_refused(capsys, world, sql, message):
    box = world["box"]
    before = tree(box)
    rc, lines, out = cli(capsys, "query", "--store", world["store"], sql.format(box=box))
    assert rc == 2
    assert lines == [f"mapfeat query: error: {message}"]
    assert out == ""
    assert tree(box) == before


@pytest.mark.parametrize(
    "sql",
    [
        "SELECT * FROM read_csv('/etc/passwd')",
        "SELECT * FROM read_text('/etc/hostname')",
        "SELECT * FROM read_parquet('{box}/graph/edges.parquet')",
        "SELECT * FROM read_parquet('{box}/store/../graph/edges.parquet')",
        "SELECT * FROM glob('/etc/*')",
        "SELECT current_setting('enable_external_access') AS x, * FROM read_csv('{box}/x.csv')",
    ],
)
def test_query_cannot_read_outside_the_store(capsys, world, sql):
    (world["box"] / "x.csv").write_text("a\n1\n")  # a readable file outside the store
    rc, lines, out = cli(capsys, "query", "--store", world["store"], sql.format(box=world["box"]))
    assert rc == 2, out
    assert len(lines) == 1
    assert lines[0].startswith("mapfeat query: error: Permission Error: Cannot access file ")
    assert lines[0].endswith("file system operations are disabled by configuration")


def test_query_reads_the_views(capsys, world):
    rc, lines, out = cli(
        capsys,
        "query",
        "--store",
        world["store"],
        "SELECT drive_id, count(*) AS n FROM gps GROUP BY 1",
    )
    assert rc == 0 and lines == []
    assert "d1" in out


# -------------------------------------------------------------- mapfeat's own SQL
_SQL_CALLS = {"execute", "sql", "query", "_arrow", "executemany"}


def _fstring_sql_calls() -> list[tuple[str, int, set[str]]]:
    """``con.execute(f"...")`` and friends whose f-string interpolates something."""
    hits = []
    for path in sorted(PKG.rglob("*.py")):
        tree_ = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree_):
            if not isinstance(node, ast.Call):
                continue
            func = node.func
            fname = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if fname not in _SQL_CALLS:
                continue
            for arg in node.args[:2]:
                if not (
                    isinstance(arg, ast.JoinedStr)
                    and any(isinstance(v, ast.FormattedValue) for v in arg.values)
                ):
                    continue
                names = {
                    ast.unparse(v.value) for v in arg.values if isinstance(v, ast.FormattedValue)
                }
                hits.append((str(path.relative_to(PKG.parent)), node.lineno, names))
    return hits


#: Interpolations reviewed in issue 10: each is a code-fixed identifier (view or table
#: name, schema column), an int(), a quoted literal (_lit/_q), or SQL mapfeat generated.
#: Drive ids, timestamps and other values always travel as ``?`` parameters.
REVIEWED = {
    "mapfeat/evaluate/scenarios.py": {"view", "name", "', ' + sel if sel else ''"},
    "mapfeat/train/data.py": {"view", "sql"},  # sql: quoted column names from code
    "mapfeat/store/views.py": {
        "glob",
        "src",
        "table",
        "_table_sql(con, root, table)",
        "sqls[table]",  # SQL built by _table_sql / _errors_sql (values through _lit)
        "_file_list(root, files)",  # a list of _lit-quoted file paths
        "_file_list(root, [p])",
        "samples_sql(None, can_us, frame_us, **have)",
        "name",
        "sql",
        "int(threads)",
        "_lit(spill)",
        "', '.join(dirs)",
        "extra",  # ", REGION " + _lit(region)
    },
}


def test_mapfeat_sql_interpolates_only_reviewed_names():
    unknown = []
    hits = _fstring_sql_calls()
    assert hits, "the scan should see the views' f-string SQL"
    for path, line, names in hits:
        if not names <= REVIEWED.get(path, set()):
            unknown.append(f"{path}:{line}: {sorted(names - REVIEWED.get(path, set()))}")
    assert unknown == [], "new f-string SQL: parameterise values or review and list it"


def test_drive_ids_reach_sql_as_parameters():
    """Every SQL text that mentions drive_id = ... uses a ? placeholder."""
    bad = []
    for path in sorted(PKG.rglob("*.py")):
        text = path.read_text()
        for m in re.finditer(r"drive_id\s+(?:=|IN)\s+([^\s,)]+)", text):
            tok = m.group(1)
            if tok.startswith(("{", "'{", '"{')):
                bad.append(f"{path.relative_to(PKG.parent)}: {m.group(0)}")
    assert bad == []


# ---------------------------------------------------------------------- checkpoints
def test_torch_load_always_weights_only():
    calls = []
    for path in sorted(PKG.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and node.func.attr == "load"
                and ast.unparse(node.func.value) == "torch"
            ):
                kw = {k.arg: ast.unparse(k.value) for k in node.keywords}
                calls.append(
                    (f"{path.relative_to(PKG.parent)}:{node.lineno}", kw.get("weights_only"))
                )
    assert calls, "expected the trainer to load checkpoints with torch.load"
    assert [c for c in calls if c[1] != "True"] == []


def test_store_path_with_glob_characters_reads_only_itself(world, tmp_path):
    from mapfeat.store import open_store

    odd = tmp_path / "st*re"
    shutil.copytree(world["store"], odd)
    shutil.copytree(world["store"], tmp_path / "stXre")  # a sibling the glob would match
    n = len(Store(world["store"]).read("gps", "d1"))
    con = open_store(odd)
    try:
        assert con.sql("SELECT count(*) FROM gps").fetchall() == [(n,)]
    finally:
        con.close()


# --------------------------------------------------------------- XML entity declarations
PAD = "<!--" + "x" * 70_000 + "-->\n"  # pushes a DOCTYPE past a 64 KiB head check
ENTITY_GPX = (
    '<?xml version="1.0"?>\n{pad}<!DOCTYPE gpx [<!ENTITY lat "47.37">]>\n'
    '<gpx><trk><trkseg><trkpt lat="&lat;" lon="8.5"><time>2020-01-01T00:00:00Z</time>'
    "</trkpt></trkseg></trk></gpx>\n"
)


def test_gpx_entity_declaration_refused(tmp_path):
    from mapfeat.errors import TraceFileError
    from mapfeat.io import read_gps

    f = tmp_path / "t.gpx"
    f.write_text(ENTITY_GPX.format(pad=""))
    with pytest.raises(TraceFileError, match="DOCTYPE/entity declarations is not accepted"):
        read_gps(f)


def test_gpx_entity_declaration_after_long_comment_refused(tmp_path):
    from mapfeat.errors import TraceFileError
    from mapfeat.io import read_gps

    f = tmp_path / "t.gpx"
    f.write_text(ENTITY_GPX.format(pad=PAD))
    with pytest.raises(TraceFileError):
        read_gps(f)


def test_osm_entity_declaration_after_long_comment_refused(capsys, tmp_path):
    """The OSM check needs the root element in its 64 KiB head: a DTD cannot hide later."""
    osm = tmp_path / "pad.osm"
    osm.write_text(
        '<?xml version="1.0"?>\n'
        + PAD * 5
        + '<!DOCTYPE osm [<!ENTITY hw "residential">]>\n<osm version="0.6">'
        '<node id="1" lat="47.37" lon="8.54"/><node id="2" lat="47.371" lon="8.541"/>'
        '<way id="5"><nd ref="1"/><nd ref="2"/><tag k="highway" v="&hw;"/></way></osm>\n'
    )
    rc, lines, _ = cli(capsys, "graph", "--osm", osm, "--out", tmp_path / "g")
    cause = "no <osm> root element in the first 64 KiB (comment too long?)"
    assert rc == 2 and lines == [f"mapfeat graph: error: {osm}: {cause}"]
    assert not (tmp_path / "g").exists()
