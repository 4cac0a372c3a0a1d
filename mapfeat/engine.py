"""Run one pure per-drive function over many drives.

A *task* is a module-level function ``task(state, drive_id) -> dict`` that does the work
for one drive and returns its manifest row (at least ``drive_id`` and ``status``:
``"ok"``, ``"skipped"`` or ``"error"``). ``state`` is built once per worker process by
``make_state()`` (for example, loading the road graph), so heavy inputs are not reloaded
per drive. An exception inside a task becomes an ``"error"`` row with a one-line reason;
it never stops the other drives.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from mapfeat.errors import EngineError

__all__ = ["run_drives", "require_engine", "default_workers", "MAX_RETRIES"]

#: Times a drive whose worker process died is run again before it becomes an error row
#: (both engines).
MAX_RETRIES = 2

# Per-process state of a pool worker, set once by its initializer. This is the worker's
# own cache, not configuration: configuration travels inside make_state.
_STATE: dict[str, Any] = {}


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)


def _init_worker(make_state: Callable[[], Any]) -> None:
    _STATE["state"] = make_state()


def _call(task: Callable[[Any, str], dict], drive_id: str) -> dict:
    return _safe(task, _STATE["state"], drive_id)


def _safe(task: Callable[[Any, str], dict], state: Any, drive_id: str) -> dict:
    try:
        row = task(state, drive_id)
    except Exception as exc:  # one drive's failure must not stop the batch
        reason = " ".join(str(exc).split()) or type(exc).__name__
        return {
            "drive_id": drive_id,
            "status": "error",
            "reason": f"{type(exc).__name__}: {reason}",
        }
    row.setdefault("drive_id", drive_id)
    row.setdefault("status", "ok")
    return row


def run_drives(
    task: Callable[[Any, str], dict],
    drive_ids: Sequence[str],
    make_state: Callable[[], Any],
    *,
    workers: int | None = None,
    engine: str = "local",
    desc: str = "drives",
    ray_address: str | None = None,
) -> list[dict]:
    """Run ``task`` for every drive and return the rows in ``drive_ids`` order.

    Parameters
    ----------
    task
        Module-level function ``task(state, drive_id) -> dict`` (picklable).
    drive_ids
        The drives to process.
    make_state
        Picklable zero-argument callable building the per-worker state.
    workers
        Process count for ``engine="local"`` (default the core count; 1 runs
        in-process), or the number of Ray actors (default the cluster's CPUs).
    engine
        ``"local"`` (process pool) or ``"ray"``.
    desc
        Label of the progress bar (stderr).
    ray_address
        Ray cluster address; default ``$RAY_ADDRESS``, else a local Ray is started.
    """
    from tqdm import tqdm

    drive_ids = list(drive_ids)
    require_engine(engine)  # say how to install Ray even when there is nothing to do
    if workers is not None and int(workers) < 1:
        raise EngineError(f"--workers must be >= 1, got {workers}")
    if not drive_ids:
        return []
    if engine == "ray":
        from mapfeat._ray import run_on_ray

        return run_on_ray(
            task, drive_ids, make_state, desc=desc, address=ray_address, workers=workers
        )
    workers = default_workers() if workers is None else int(workers)
    bar = tqdm(total=len(drive_ids), desc=desc, unit="drive", file=sys.stderr, leave=False)
    rows: dict[str, dict] = {}
    try:
        if workers == 1 or len(drive_ids) == 1:
            state = make_state()
            for d in drive_ids:
                rows[d] = _safe(task, state, d)
                bar.update()
        else:
            # A worker that dies (killed, out of memory) breaks the whole pool, and every
            # drive still in it is lost, run or not, without saying which one killed it.
            # The lost drives run again in a fresh pool; those lost twice run each alone
            # in its own process, where a death is the drive's own: up to 1 + MAX_RETRIES
            # times, then the drive is an error row (like a Ray actor's task retries).
            lost = _pool_round(task, drive_ids, make_state, workers, rows, bar)
            if lost:
                lost = _pool_round(task, lost, make_state, workers, rows, bar)
            for d in lost:
                for _ in range(1 + MAX_RETRIES):
                    if not _pool_round(task, [d], make_state, 1, rows, bar):
                        break
                else:
                    rows[d] = {
                        "drive_id": d,
                        "status": "error",
                        "reason": f"worker process died {MAX_RETRIES + 1} times running this "
                        "drive alone (killed, out of memory, or its state could not be built)",
                    }
                    bar.update()
    finally:
        bar.close()
    return [rows[d] for d in drive_ids]


def _pool_round(task, drive_ids, make_state, workers, rows, bar) -> list[str]:
    """Run ``drive_ids`` in one process pool, filling ``rows``; return the drives lost to
    a worker process that died."""
    lost: list[str] = []
    with ProcessPoolExecutor(
        max_workers=min(workers, len(drive_ids)),
        initializer=_init_worker,
        initargs=(make_state,),
    ) as pool:
        futures = {pool.submit(_call, task, d): d for d in drive_ids}
        for fut in as_completed(futures):
            d = futures[fut]
            try:
                rows[d] = fut.result()
            except BrokenProcessPool:
                lost.append(d)
                continue
            except Exception as exc:  # e.g. a result that cannot be pickled back
                rows[d] = {"drive_id": d, "status": "error", "reason": f"worker failed: {exc}"}
            bar.update()
    return [d for d in drive_ids if d in set(lost)]


def require_engine(engine: str) -> None:
    """Check that ``engine`` is known and can run here, before any work starts.

    Parameters
    ----------
    engine
        ``"local"`` or ``"ray"``.

    Raises
    ------
    EngineError
        An unknown engine, or ``"ray"`` without Ray installed (the message says how).
    """
    if engine not in ("local", "ray"):
        raise EngineError(f"unknown engine {engine!r}; use 'local' or 'ray'")
    if engine == "ray":
        _require_ray()


def _require_ray() -> None:
    try:
        import ray  # noqa: F401
    except ImportError:
        raise EngineError(
            "--engine ray needs Ray, which is not installed: "
            "install it with `pip install 'mapfeat[ray]'`"
        ) from None
