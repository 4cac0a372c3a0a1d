"""Kill safety (issue 10): ``mapfeat match`` and ``mapfeat extract`` SIGKILLed at seeded
random moments, then re-run to completion, leave the same store as a clean run.

The jobs run as subprocesses in their own process group, so the kill takes the pool's
workers down too (as an OOM killer or a pre-empted node would). Figures go to
``docs/reliability.md``; run with ``-s`` to see them.
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from mapfeat.cli import main
from mapfeat.store import Store

pytestmark = pytest.mark.skipif(not hasattr(os, "killpg"), reason="needs POSIX process groups")

SEED = int(os.environ.get("MAPFEAT_KILL_SEED", "20191"))
N_DRIVES = 8
KILLS_PER_VERB = 4
#: Output tables of each verb and the columns that identify a row.
TABLES = {
    "match": {"matched": ["ts"], "route": ["segment", "seq"]},
    "extract": {"features": ["ts"]},
}


def job(verb: str, graph: Path, store: Path, force: bool = False) -> list[str]:
    return [sys.executable, "-m", "mapfeat.cli", verb, "--graph", str(graph),
            "--store", str(store), "--workers", "2"] + (["--force"] if force else [])  # fmt: skip


def run_to_end(argv: list[str]) -> float:
    t0 = time.monotonic()
    p = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    lines = [ln.strip() for ln in p.stderr.replace("\r", "\n").splitlines() if ln.strip()]
    assert p.returncode == 0, "\n".join(lines[-20:])
    return time.monotonic() - t0


def written_since(store: Path, tables, t0: float) -> int:
    """Partitions of ``tables`` whose data file was (re)written at or after ``t0``."""
    st = Store(store)
    n = 0
    for t in tables:
        for d in st.drive_ids(t):
            try:
                n += st.path(t, d).stat().st_mtime >= t0
            except FileNotFoundError:  # replaced between listing and stat
                pass
    return n


def start_and_kill(argv: list[str], store: Path, tables, target: int, jitter: float):
    """Start a job and SIGKILL its whole process group once ``target`` partitions are
    written (plus ``jitter`` s), so the kill lands mid-batch whatever the machine's speed.

    Returns the exit code (None when killed) and the partitions written before the kill.
    """
    t0 = time.time()
    p = subprocess.Popen(
        argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    deadline = time.monotonic() + 120
    try:
        while written_since(store, tables, t0) < target:
            if p.poll() is not None:
                return p.returncode, written_since(store, tables, t0)
            assert time.monotonic() < deadline, "job made no progress"
            time.sleep(0.01)
        time.sleep(jitter)
        if p.poll() is not None:
            return p.returncode, written_since(store, tables, t0)
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(timeout=60)
        return None, written_since(store, tables, t0)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=60)


def snapshot(store: Path, tables: dict[str, list[str]]) -> dict[str, dict[str, pd.DataFrame]]:
    st = Store(store)
    out = {}
    for table in tables:
        out[table] = {d: st.read(table, d) for d in st.drive_ids(table)}
    return out


def temp_files(store: Path) -> list[str]:
    return sorted(str(p.relative_to(store)) for p in store.rglob("*") if p.name.startswith("."))


@pytest.fixture(scope="module")
def stores(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("kill")
    sim = root / "sim"
    assert main(["simulate", "--out", str(sim), "--minutes", "1", "--no-frames", "--drives",
                 str(N_DRIVES), "--seed", "11", "--quiet", "--no-truth-features"]) == 0  # fmt: skip
    graph = root / "graph"
    assert main(["graph", "--osm", str(sim / "town.osm"), "--out", str(graph)]) == 0
    base = root / "base"
    assert main(["ingest", "--src", str(sim), "--store", str(base), "--workers", "1"]) == 0
    clean = root / "clean"
    shutil.copytree(base, clean)
    durations = {verb: run_to_end(job(verb, graph, clean)) for verb in TABLES}
    return {"root": root, "graph": graph, "base": base, "clean": clean, "durations": durations}


@pytest.mark.slow
def test_killed_jobs_rerun_to_the_clean_store(stores):
    rng = random.Random(SEED)
    store = stores["root"] / "killed"
    shutil.copytree(stores["base"], store)
    graph = stores["graph"]
    figures = []
    for verb, tables in TABLES.items():
        for k in range(KILLS_PER_VERB):
            # the first try starts on a store without outputs; later ones rewrite (--force)
            # partitions that exist, so a kill can also land in the middle of a replace
            target = rng.randint(1, len(tables) * N_DRIVES - 1)
            jitter = rng.uniform(0.0, 0.1)
            argv = job(verb, graph, store, force=k > 0)
            rc, written = start_and_kill(argv, store, tables, target, jitter)
            figures.append((verb, k, target, round(jitter, 3), rc, written, len(temp_files(store))))
            # whatever the kill left, every visible partition is whole and readable
            for table, parts in snapshot(store, tables).items():
                for d, df in parts.items():
                    assert len(df) == Store(store).manifest(table, d)["rows"], (table, d)
        run_to_end(job(verb, graph, store))
    print(f"\nclean run durations (s): {stores['durations']}")
    print(
        "kills (verb, try, kill after N partitions, + jitter s, rc (None: killed), written, temps):"
    )
    for f in figures:
        print("  ", f)

    for tables in TABLES.values():
        want = snapshot(stores["clean"], tables)
        got = snapshot(store, tables)
        for table, keys in tables.items():
            assert sorted(got[table]) == sorted(want[table]), f"{table}: drives differ"
            assert len(want[table]) == N_DRIVES, f"{table}: clean run lost a drive"
            for d, w in want[table].items():
                g = got[table][d]
                assert not g.duplicated(keys).any(), f"{table}/{d}: duplicate rows"
                assert len(g) == len(w), f"{table}/{d}: rows differ"
                pd.testing.assert_frame_equal(
                    g.reset_index(drop=True), w.reset_index(drop=True), check_exact=False
                )
    leftovers = temp_files(store)
    # hidden temp files of a killed writer are never read (views glob part-0.parquet only)
    assert all(p.rsplit("/", 1)[-1].endswith(".tmp") for p in leftovers), leftovers
    assert Store(store).errors().empty
    assert sum(f[4] is None for f in figures) >= 2 * KILLS_PER_VERB - 1, figures


def _writer_temp_names() -> tuple[str, str]:
    """Temp names of ``part-0.parquet`` (the store's naming) written on this host by a
    process that is gone now (a finished child's pid) and by this live process."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    host = socket.gethostname().replace(".", "_")
    return (
        f".part-0.parquet.{host}.{child.pid}.0123456789abcdef0123456789abcdef.tmp",
        f".part-0.parquet.{host}.{os.getpid()}.fedcba9876543210fedcba9876543210.tmp",
    )


def test_rerun_sweeps_a_fresh_temp_file_of_a_killed_writer(stores, tmp_path):
    store = tmp_path / "s"
    shutil.copytree(stores["clean"], store)
    d = Store(store).drive_ids("matched")[0]
    dead, live = _writer_temp_names()
    pdir = store / "matched" / f"drive_id={d}"
    left = pdir / dead
    left.write_bytes(b"PAR1 killed mid-write")
    alive = pdir / live
    alive.write_bytes(b"PAR1 being written by a live process")
    rc = main(["match", "--graph", str(stores["graph"]), "--store", str(store), "--workers", "1",
               "--force", "--drives", d])  # fmt: skip
    assert rc == 0
    assert not left.exists()
    assert alive.exists()  # a live writer's temp file is never touched


def test_a_finished_job_sweeps_dead_writers_temp_files_of_current_drives(stores, tmp_path):
    # the drive is current (not written again); the job still removes the temp file a
    # killed worker left in its partition once all of the job's workers are gone
    store = tmp_path / "s"
    shutil.copytree(stores["clean"], store)
    d = Store(store).drive_ids("features")[0]
    dead, live = _writer_temp_names()
    left = {t: store / t / f"drive_id={d}" / dead for t in ("matched", "route", "features/v2")}
    for p in left.values():
        p.write_bytes(b"PAR1 killed mid-write")
    alive = left["route"].with_name(live)
    alive.write_bytes(b"PAR1 being written by a live process")
    g = str(stores["graph"])
    assert main(["match", "--graph", g, "--store", str(store), "--workers", "1"]) == 0
    assert main(["extract", "--graph", g, "--store", str(store), "--workers", "1"]) == 0
    assert not any(p.exists() for p in left.values())
    assert alive.exists()
