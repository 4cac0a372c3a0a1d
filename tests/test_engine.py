"""The batch engine: per-drive tasks, one state per worker, failures as rows, same results
on every engine."""

from __future__ import annotations

import os

import pytest

from mapfeat.engine import run_drives
from mapfeat.errors import EngineError


def make_state() -> dict:
    return {"pid": os.getpid(), "scale": 3}


def task(state: dict, drive_id: str) -> dict:
    if drive_id.startswith("bad"):
        raise ValueError(f"drive {drive_id}: cannot be used")
    return {
        "drive_id": drive_id,
        "status": "ok",
        "value": state["scale"] * len(drive_id),
        "pid": state["pid"],
    }


DRIVES = ["a", "bb", "bad_1", "cccc", "ddddd"]


def _data(rows):
    return [(r["drive_id"], r["status"], r.get("value"), r.get("reason")) for r in rows]


def test_in_process_rows_in_order_and_failure_recorded():
    rows = run_drives(task, DRIVES, make_state, workers=1)
    assert [r["drive_id"] for r in rows] == DRIVES
    assert rows[2]["status"] == "error" and "cannot be used" in rows[2]["reason"]
    assert [r["value"] for r in rows if r["status"] == "ok"] == [3, 6, 12, 15]
    assert {r["pid"] for r in rows if r["status"] == "ok"} == {os.getpid()}


def test_pool_matches_in_process_and_state_built_per_worker():
    one = run_drives(task, DRIVES, make_state, workers=1)
    two = run_drives(task, DRIVES, make_state, workers=2)
    assert _data(one) == _data(two)
    pids = {r["pid"] for r in two if r["status"] == "ok"}
    assert os.getpid() not in pids and 1 <= len(pids) <= 2


def test_bad_engine_and_workers():
    with pytest.raises(EngineError, match="unknown engine"):
        run_drives(task, DRIVES, make_state, engine="spark")
    with pytest.raises(EngineError, match="--workers"):
        run_drives(task, DRIVES, make_state, workers=0)


@pytest.mark.slow
def test_ray_matches_local():
    ray = pytest.importorskip("ray", reason="Ray is the optional extra mapfeat[ray]")
    local = run_drives(task, DRIVES, make_state, workers=1)
    # Ray workers import the task by module name: put this test folder on their path.
    here = os.path.dirname(__file__)
    ray.init(num_cpus=2, include_dashboard=False, runtime_env={"env_vars": {"PYTHONPATH": here}})
    try:
        on_ray = run_drives(task, DRIVES, make_state, engine="ray")
    finally:
        ray.shutdown()
    assert _data(on_ray) == _data(local)
