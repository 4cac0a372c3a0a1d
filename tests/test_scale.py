"""Scale-out (issue 9): the same bytes from every engine, the graph loaded once per worker,
killed Ray workers retried, and a clear message where Ray is not installed.

One small simulated store is built once for the module and copied per run; one local Ray
(2 CPUs) is started once for the tests that need it.
"""

from __future__ import annotations

import functools
import os
import shutil
import struct
import subprocess
import sys
import uuid
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from mapfeat.cli import main
from mapfeat.engine import run_drives
from mapfeat.errors import EngineError
from mapfeat.extract.store_job import extract_store
from mapfeat.match.config import MatchConfig
from mapfeat.match.store_job import _make_state as match_state
from mapfeat.match.store_job import _match_task, graph_digest, match_store

HERE = Path(__file__).resolve().parent
N_DRIVES = 6
# table -> (folder under the store root, sort keys)
TABLES = {
    "matched": ("matched", ["drive_id", "ts"]),
    "route": ("route", ["drive_id", "segment", "seq"]),
    "features": ("features/v2", ["drive_id", "ts"]),
}


# ---------------------------------------------------------------- fixtures and helpers


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> dict:
    """A simulated town, its graph and an ingested store (gps + can) of N_DRIVES drives."""
    root = tmp_path_factory.mktemp("scale")
    sim, graph, store = root / "sim", root / "graph", root / "store"
    argv = ["simulate", "--out", str(sim), "--minutes", "2", "--drives", str(N_DRIVES)]
    assert main([*argv, "--no-frames", "--seed", "3"]) == 0
    assert main(["graph", "--osm", str(sim / "town.osm"), "--out", str(graph)]) == 0
    assert main(["ingest", "--src", str(sim), "--store", str(store)]) == 0
    return {"root": root, "graph": graph, "store": store}


@pytest.fixture(scope="module")
def ray_cluster():
    """One local Ray with 2 CPUs; its workers can import this module (the test tasks)."""
    ray = pytest.importorskip("ray", reason="Ray is the optional extra mapfeat[ray]")
    path = os.pathsep.join(p for p in (str(HERE), os.environ.get("PYTHONPATH")) if p)
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": {"PYTHONPATH": path}},
    )
    try:
        yield ray
    finally:
        ray.shutdown()


def _copy_store(base: dict, name: str) -> Path:
    dst = base["root"] / name
    shutil.copytree(base["store"], dst)
    return dst


def _canon(v):
    """A value as comparable bytes: floats by their IEEE bits (NaN == NaN, -0.0 != 0.0)."""
    if isinstance(v, float):
        return struct.pack("<d", v)
    if isinstance(v, list):
        return tuple(_canon(x) for x in v)
    return v


def _table(store: Path, table: str) -> pa.Table:
    """Every partition of ``table``, data columns only (no file or schema metadata), sorted
    by its keys."""
    folder, keys = TABLES[table]
    files = sorted((store / folder).glob("drive_id=*/*.parquet"))
    assert files, f"{store}: no {table} partitions"
    parts = [pq.read_table(f, partitioning=None).replace_schema_metadata(None) for f in files]
    t = pa.concat_tables(parts)
    return t.sort_by([(k, "ascending") for k in keys])


def _data(store: Path, table: str) -> tuple[pa.Schema, dict]:
    t = _table(store, table)
    return t.schema, {c: [_canon(v) for v in t.column(c).to_pylist()] for c in t.column_names}


def _assert_same(a: Path, b: Path) -> None:
    for table in TABLES:
        sa, da = _data(a, table)
        sb, db = _data(b, table)
        assert sa == sb, f"{table}: schemas differ"
        for c in da:
            assert da[c] == db[c], f"{table}.{c}: values differ between {a.name} and {b.name}"


def _partition_files(store: Path) -> dict[str, list[str]]:
    """Every file under each table folder of the outputs (parts, manifests, leftovers)."""
    return {
        t: sorted(str(p.relative_to(store)) for p in (store / folder).rglob("*") if p.is_file())
        for t, (folder, _) in TABLES.items()
    }


# ---------------------------------------------------------------- test tasks (module level:
# Ray workers import them by module name)


def counting_state(marker_dir: str, inner, die: dict | None = None) -> dict:
    """``inner()`` plus a marker file per call, so tests count state builds (graph loads)."""
    Path(marker_dir, f"state-{os.getpid()}-{uuid.uuid4().hex}").touch()
    return {"inner": inner(), "marker_dir": marker_dir, "die": die or {}}


def _attempt(marker_dir: str, drive_id: str) -> int:
    """Number of this attempt at ``drive_id`` (1, 2, ...), counted in marker files."""
    n = 1
    while True:
        try:
            fd = os.open(Path(marker_dir, f"attempt-{drive_id}-{n}"), os.O_CREAT | os.O_EXCL)
        except FileExistsError:
            n += 1
            continue
        os.close(fd)
        return n


def killing_match_task(state: dict, drive_id: str) -> dict:
    """The real match task, but the worker process dies as ``state["die"]`` says:
    ``before`` (first attempt, before any work), ``after`` (first attempt, after the
    partitions were written but before the result got back) or ``always``."""
    mode = state["die"].get(drive_id)
    n = _attempt(state["marker_dir"], drive_id)
    if mode == "always" or (mode == "before" and n == 1):
        os._exit(17)
    row = _match_task(state["inner"], drive_id)
    if mode == "after" and n == 1:
        os._exit(17)
    return row


def bad_state() -> dict:
    raise FileNotFoundError("graph/edges.parquet: no such file")


def toy_task(state: dict, drive_id: str) -> dict:
    return {"drive_id": drive_id, "status": "ok", "value": state["k"] * len(drive_id)}


def _match_state(base: dict, store: Path):
    return functools.partial(
        match_state,
        str(store),
        str(base["graph"]),
        MatchConfig(),
        graph_digest(base["graph"]),
        False,
    )


def _markers(d: Path, prefix: str) -> list[str]:
    return sorted(p.name for p in d.iterdir() if p.name.startswith(prefix))


# ---------------------------------------------------------------- local engine


@pytest.fixture(scope="module")
def local1(base) -> Path:
    store = _copy_store(base, "local1")
    rows = match_store(store, base["graph"], workers=1)
    assert [r["status"] for r in rows] == ["ok"] * N_DRIVES
    rows = extract_store(store, base["graph"], workers=1)
    assert [r["status"] for r in rows] == ["ok"] * N_DRIVES
    return store


def test_local_two_workers_same_bytes_as_one(base, local1):
    store = _copy_store(base, "local2")
    assert (
        main(["match", "--graph", str(base["graph"]), "--store", str(store), "--workers", "2"]) == 0
    )
    assert (
        main(["extract", "--graph", str(base["graph"]), "--store", str(store), "--workers", "2"])
        == 0
    )
    _assert_same(local1, store)
    assert _partition_files(store) == _partition_files(local1)


def test_graph_and_store_given_as_uris_same_bytes(base, local1, tmp_path, capsys):
    # workers on other machines read the graph like the store: from a URI (file:// here)
    store = _copy_store(base, "uris")
    g_uri, s_uri = Path(base["graph"]).as_uri(), store.as_uri()
    assert main(["match", "--graph", g_uri, "--store", s_uri, "--workers", "2"]) == 0
    assert main(["extract", "--graph", g_uri, "--store", s_uri, "--workers", "2"]) == 0
    _assert_same(local1, store)
    # the graph's fingerprint does not depend on how it is named: by path, all current
    assert {r["status"] for r in match_store(store, base["graph"], workers=1)} == {"skipped"}
    assert {r["status"] for r in extract_store(store, base["graph"], workers=1)} == {"skipped"}
    capsys.readouterr()
    nowhere = (tmp_path / "no graph").as_uri()
    assert main(["match", "--graph", nowhere, "--store", s_uri, "--workers", "1"]) == 2
    assert main(["extract", "--graph", nowhere, "--store", s_uri, "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("not a graph folder (edges.parquet missing)") == 2


def test_local_pool_loads_graph_once_per_worker(base, tmp_path):
    store = _copy_store(base, "local_count")
    make = functools.partial(counting_state, str(tmp_path), _match_state(base, store))
    rows = run_drives(
        killing_match_task, [f"drive_{i:03d}" for i in range(N_DRIVES)], make, workers=2
    )
    assert [r["status"] for r in rows] == ["ok"] * N_DRIVES
    loads = _markers(tmp_path, "state-")
    assert len(loads) == 2  # one per worker process, not one per drive (6)
    assert len({n.split("-")[1] for n in loads}) == 2


def test_local_pool_dead_worker_retried_then_error(base, local1, tmp_path):
    from mapfeat.engine import MAX_RETRIES

    store = _copy_store(base, "local_kill")
    die = {"drive_001": "before", "drive_004": "after", "drive_002": "always"}
    make = functools.partial(counting_state, str(tmp_path), _match_state(base, store), die)
    drives = [f"drive_{i:03d}" for i in range(N_DRIVES)]
    rows = run_drives(killing_match_task, drives, make, workers=2)
    by = {r["drive_id"]: r for r in rows}
    assert by["drive_002"]["status"] == "error"
    assert f"died {MAX_RETRIES + 1} times" in by["drive_002"]["reason"]
    assert {by[d]["status"] for d in drives if d != "drive_002"} <= {"ok", "skipped"}, rows
    tries = [a for a in _markers(tmp_path, "attempt-") if a.startswith("attempt-drive_002-")]
    assert len(tries) >= 1 + MAX_RETRIES  # the last ones alone in their process
    assert not (store / "matched" / "drive_id=drive_002").exists()
    # the next run does the failed drive; then the store is the undisturbed one, byte for byte
    again = match_store(store, base["graph"], workers=2)
    assert {r["drive_id"]: r["status"] for r in again}["drive_002"] == "ok"
    assert {r["status"] for r in again if r["drive_id"] != "drive_002"} == {"skipped"}
    assert [r["status"] for r in extract_store(store, base["graph"], workers=2)] == ["ok"] * 6
    _assert_same(local1, store)
    mine, ref = _partition_files(store), _partition_files(local1)
    extra = {t: sorted(set(mine[t]) ^ set(ref[t])) for t in ref}
    assert mine == ref, f"files differ from the undisturbed store: {extra}"


# ---------------------------------------------------------------- Ray engine


def _cli_on_cluster(verb: str, base: dict, store: Path, address: str) -> str:
    """``mapfeat VERB --engine ray --ray-address ADDRESS`` in another process; its stderr."""
    argv = [verb, "--graph", str(base["graph"]), "--store", str(store), "--engine", "ray"]
    proc = subprocess.run(
        [sys.executable, "-m", "mapfeat.cli", *argv, "--ray-address", address],
        capture_output=True,
        text=True,
        timeout=300,
        env={k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"},
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Started a local Ray instance" not in proc.stderr  # it joined ours
    return proc.stderr


@pytest.mark.slow
def test_ray_same_bytes_as_local_and_ray_address(base, local1, ray_cluster):
    store = _copy_store(base, "ray")
    # both verbs through the CLI in other processes, joining this cluster by --ray-address
    address = ray_cluster.get_runtime_context().gcs_address
    assert f"match: {N_DRIVES} drives done" in _cli_on_cluster("match", base, store, address)
    err = _cli_on_cluster("extract", base, store, address)
    assert f"extract: {N_DRIVES} drives done" in err
    _assert_same(local1, store)
    assert _partition_files(store) == _partition_files(local1)


@pytest.mark.slow
def test_ray_killed_worker_retried_complete_nothing_duplicated(base, local1, ray_cluster, tmp_path):
    store = _copy_store(base, "ray_kill")
    die = {"drive_001": "before", "drive_004": "after"}
    make = functools.partial(counting_state, str(tmp_path), _match_state(base, store), die)
    drives = [f"drive_{i:03d}" for i in range(N_DRIVES)]
    rows = run_drives(killing_match_task, drives, make, engine="ray")
    assert [r["drive_id"] for r in rows] == drives
    by = {r["drive_id"]: r for r in rows}
    assert all(r["status"] == "ok" for d, r in by.items() if d != "drive_004"), rows
    # drive_004's worker died after its partitions were written: the retry finds them current
    assert by["drive_004"]["status"] in ("ok", "skipped")
    # each killed drive ran exactly twice, the others once
    attempts = _markers(tmp_path, "attempt-")
    for d in drives:
        assert sum(a.startswith(f"attempt-{d}-") for a in attempts) == (2 if d in die else 1)
    # the graph is loaded once per actor, not per drive: 2 actors + 1 restart per death
    loads = _markers(tmp_path, "state-")
    assert len(loads) == 2 + len(die)
    assert len({n.split("-")[1] for n in loads}) == len(loads)  # one load per process
    # then extract: complete, and the same bytes as the undisturbed local run
    rows = extract_store(store, base["graph"], workers=1)
    assert [r["status"] for r in rows] == ["ok"] * N_DRIVES
    _assert_same(local1, store)
    assert _partition_files(store) == _partition_files(local1)
    # a re-run is a no-op
    again = match_store(store, base["graph"], workers=1)
    assert [r["status"] for r in again] == ["skipped"] * N_DRIVES


@pytest.mark.slow
def test_ray_drive_that_always_kills_its_worker_becomes_error(base, ray_cluster, tmp_path):
    from mapfeat._ray import MAX_RETRIES

    store = _copy_store(base, "ray_always")
    make = functools.partial(
        counting_state, str(tmp_path), _match_state(base, store), {"drive_002": "always"}
    )
    drives = ["drive_000", "drive_002", "drive_005"]
    rows = run_drives(killing_match_task, drives, make, engine="ray")
    by = {r["drive_id"]: r for r in rows}
    assert by["drive_002"]["status"] == "error"
    assert "died" in by["drive_002"]["reason"]
    assert all(by[d]["status"] == "ok" for d in drives if d != "drive_002")
    tries = [a for a in _markers(tmp_path, "attempt-") if a.startswith("attempt-drive_002-")]
    assert len(tries) == 1 + MAX_RETRIES
    assert not (store / "matched" / "drive_id=drive_002").exists()


def test_ray_state_failure_is_an_error_row_per_drive(ray_cluster):
    rows = run_drives(toy_task, ["a", "bb", "ccc"], bad_state, engine="ray", workers=1)
    assert [r["status"] for r in rows] == ["error"] * 3
    assert all("worker state failed: FileNotFoundError" in r["reason"] for r in rows)


def test_extract_errors_table_records_failed_ray_drive(base, ray_cluster):
    # a drive whose matched partition is unreadable fails inside the task: on Ray too it
    # becomes an `errors` row of stage extract, and the other drives are done
    store = _copy_store(base, "ray_errors")
    assert [r["status"] for r in match_store(store, base["graph"], workers=1)] == ["ok"] * N_DRIVES
    part = store / "matched" / "drive_id=drive_003" / "part-0.parquet"
    part.write_bytes(b"not parquet")
    rows = extract_store(store, base["graph"], engine="ray")
    by = {r["drive_id"]: r for r in rows}
    assert by.pop("drive_003")["status"] == "error"
    assert {r["status"] for r in by.values()} == {"ok"}
    shutil.rmtree(part.parent)  # so that the store's views open again
    import mapfeat.store as ms

    con = ms.open_store(store)
    errs = con.sql("SELECT stage, drive_id FROM errors").fetchall()
    assert ("extract", "drive_003") in errs


# ---------------------------------------------------------------- without Ray


def test_engine_ray_without_ray_says_how_to_install(base, local1, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    monkeypatch.delitem(sys.modules, "mapfeat._ray", raising=False)
    with pytest.raises(EngineError, match=r"pip install 'mapfeat\[ray\]'"):
        run_drives(toy_task, ["a"], bad_state, engine="ray")
    with pytest.raises(EngineError, match=r"pip install 'mapfeat\[ray\]'"):
        run_drives(toy_task, [], bad_state, engine="ray")
    before = _partition_files(local1)
    for verb in ("match", "extract"):
        capsys.readouterr()
        argv = [verb, "--graph", str(base["graph"]), "--store", str(local1), "--force"]
        rc = main([*argv, "--engine", "ray"])
        err = capsys.readouterr().err
        assert rc == 2, err
        assert f"mapfeat {verb}: error:" in err and "pip install 'mapfeat[ray]'" in err
        assert len(err.strip().splitlines()) == 1
    assert _partition_files(local1) == before  # the refused jobs wrote nothing


def test_ray_address_needs_engine_ray(base, capsys):
    rc = main(
        ["extract", "--graph", str(base["graph"]), "--store", str(base["store"])]
        + ["--ray-address", "auto"]
    )
    assert rc == 2
    assert "--ray-address goes with --engine ray" in capsys.readouterr().err
