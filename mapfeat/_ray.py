"""The Ray engine of :func:`mapfeat.engine.run_drives` (optional: ``pip install 'mapfeat[ray]'``).

One actor per CPU (or ``workers`` actors) builds the per-worker state once (the road
graph), then runs the same pure task function as the local pool, so results are
identical across engines. Each actor runs one drive at a time, and the driver keeps the
map from a pending result to its drive, so a failure is always charged to the right drive:

- an exception inside the task is an ``"error"`` row (as on the local engine);
- a worker process that dies (killed, out of memory, ``os._exit``) is restarted by Ray
  (``max_restarts``) and the drive it was running is retried on the restarted actor
  (``max_task_retries``); a drive that still kills its worker after :data:`MAX_RETRIES`
  retries becomes an ``"error"`` row, the actor is replaced, and the other drives go on;
- a state that cannot be built (a graph that does not load) makes every drive of that
  worker an ``"error"`` row with the cause, rather than a crash loop.

The cluster is ``address`` (or ``$RAY_ADDRESS``); with neither, a local Ray is started
for the job and shut down after it. When the caller has already called ``ray.init``,
that connection is used as it is.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

import ray

from mapfeat.engine import MAX_RETRIES, _safe
from mapfeat.errors import EngineError

__all__ = ["run_on_ray", "MAX_RETRIES"]
# Restarts of one actor before Ray gives it up (then the driver replaces it, a bounded
# number of times): enough for MAX_RETRIES on a few drives in a row.
_MAX_RESTARTS = 2 * MAX_RETRIES + 2


@ray.remote(max_restarts=_MAX_RESTARTS, max_task_retries=MAX_RETRIES)
class _Worker:
    def __init__(self, make_state: Callable[[], Any]) -> None:
        self.state = None
        self.state_error: str | None = None
        try:
            self.state = make_state()
        except Exception as exc:  # reported per drive, never a restart loop
            reason = " ".join(str(exc).split()) or type(exc).__name__
            self.state_error = f"worker state failed: {type(exc).__name__}: {reason}"

    def run(self, task: Callable[[Any, str], dict], drive_id: str) -> dict:
        if self.state_error is not None:
            return {"drive_id": drive_id, "status": "error", "reason": self.state_error}
        return _safe(task, self.state, drive_id)

    def pid(self) -> int:
        return os.getpid()


def _reason(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    # Ray's messages are long; the first sentence names the cause.
    return f"{type(exc).__name__}: {text[:300]}" if text else type(exc).__name__


def run_on_ray(
    task: Callable[[Any, str], dict],
    drive_ids: Sequence[str],
    make_state: Callable[[], Any],
    *,
    desc: str = "drives",
    address: str | None = None,
    workers: int | None = None,
    num_cpus: int | None = None,
) -> list[dict]:
    """Run ``task`` for every drive on a Ray cluster; rows come back in ``drive_ids`` order.

    Parameters
    ----------
    task
        Module-level function ``task(state, drive_id) -> dict``; the cluster's workers
        import it by module name, so its module must be importable there.
    drive_ids
        The drives.
    make_state
        Picklable zero-argument callable building the per-worker state (once per actor).
    desc
        Label of the progress bar (stderr).
    address
        Ray cluster address (``ray://host:10001``, ``host:6379`` or ``auto``); default
        ``$RAY_ADDRESS``, else a local Ray is started for this call.
    workers
        Number of actors; default the cluster's CPU count.
    num_cpus
        CPUs of a local Ray started here (default all cores).
    """
    from tqdm import tqdm

    drive_ids = list(drive_ids)
    address = address or os.environ.get("RAY_ADDRESS") or None
    started_here = not ray.is_initialized()
    if started_here:
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address is None and num_cpus is not None:
            kwargs["num_cpus"] = num_cpus
        try:
            ray.init(address=address, **kwargs)
        except Exception as exc:  # no cluster there, wrong version, auth: one line
            where = f"the Ray cluster at {address}" if address else "a local Ray"
            raise EngineError(f"cannot start or join {where}: {_reason(exc)}") from None
    try:
        cpus = int(ray.cluster_resources().get("CPU", 1))
        n_actors = max(1, min(cpus if workers is None else int(workers), len(drive_ids)))
        free = [_Worker.remote(make_state) for _ in range(n_actors)]
        replacements = 2 * n_actors  # new actors for ones Ray gave up on, at most
        todo = list(reversed(drive_ids))
        pending: dict[Any, tuple[str, Any]] = {}
        rows: dict[str, dict] = {}
        with tqdm(
            total=len(drive_ids), desc=desc, unit="drive", file=sys.stderr, leave=False
        ) as bar:
            while todo or pending:
                while todo and free:
                    actor = free.pop()
                    d = todo.pop()
                    pending[actor.run.remote(task, d)] = (d, actor)
                if not pending:  # every actor is gone: what is left cannot run
                    for d in todo:
                        rows[d] = {
                            "drive_id": d,
                            "status": "error",
                            "reason": "ray: no live worker left (the graph state kills its process?)",
                        }
                    bar.update(len(todo))
                    todo = []
                    break
                done, _ = ray.wait(list(pending), num_returns=1)
                ref = done[0]
                d, actor = pending.pop(ref)
                try:
                    rows[d] = ray.get(ref)
                    free.append(actor)
                except ray.exceptions.RayError as exc:  # the worker died MAX_RETRIES+1 times
                    rows[d] = {
                        "drive_id": d,
                        "status": "error",
                        "reason": f"ray worker died {MAX_RETRIES + 1} times on this drive: "
                        + _reason(exc),
                    }
                    # The actor may be restarting or gone for good: replace it.
                    try:
                        ray.kill(actor, no_restart=True)
                    except Exception:  # already dead
                        pass
                    if replacements > 0:
                        replacements -= 1
                        free.append(_Worker.remote(make_state))
                bar.update()
        return [rows[d] for d in drive_ids]
    finally:
        if started_here:
            ray.shutdown()
