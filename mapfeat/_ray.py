"""The Ray engine of :func:`mapfeat.engine.run_drives` (optional: ``pip install 'mapfeat[ray]'``).

One actor per CPU builds the per-worker state once (the road graph), then runs the same
pure task function as the local pool, so results are identical across engines. An actor
that dies (a killed worker) is restarted and its task retried; a drive that still fails
becomes an ``"error"`` row.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import Any

import ray
from ray.util import ActorPool

from mapfeat.engine import _safe

__all__ = ["run_on_ray"]

MAX_RETRIES = 2


@ray.remote(max_restarts=MAX_RETRIES, max_task_retries=MAX_RETRIES)
class _Worker:
    def __init__(self, make_state: Callable[[], Any]) -> None:
        self.state = make_state()

    def run(self, task: Callable[[Any, str], dict], drive_id: str) -> dict:
        return _safe(task, self.state, drive_id)


def run_on_ray(
    task: Callable[[Any, str], dict],
    drive_ids: Sequence[str],
    make_state: Callable[[], Any],
    *,
    desc: str = "drives",
    address: str | None = None,
    num_cpus: int | None = None,
) -> list[dict]:
    """Run ``task`` for every drive on a Ray cluster; rows come back in ``drive_ids`` order."""
    from tqdm import tqdm

    started_here = not ray.is_initialized()
    if started_here:
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address is None:
            kwargs["num_cpus"] = num_cpus
        ray.init(address=address, **kwargs)
    try:
        n_actors = max(1, min(int(ray.cluster_resources().get("CPU", 1)), len(drive_ids)))
        actors = [_Worker.remote(make_state) for _ in range(n_actors)]
        pool = ActorPool(actors)
        rows: dict[str, dict] = {}
        pending = list(drive_ids)
        with tqdm(total=len(pending), desc=desc, unit="drive", file=sys.stderr, leave=False) as bar:
            for d in pending:
                pool.submit(lambda a, d: a.run.remote(task, d), d)
            while pool.has_next():
                try:
                    row = pool.get_next_unordered()
                except ray.exceptions.RayError as exc:  # retries exhausted: the actor is gone
                    # ActorPool does not say which drive failed; find it after the loop.
                    rows.setdefault("__failed__", []).append(" ".join(str(exc).split())[:200])
                    bar.update()
                    continue
                rows[row["drive_id"]] = row
                bar.update()
        failed = rows.pop("__failed__", [])
        out = []
        for d in drive_ids:
            if d in rows:
                out.append(rows[d])
            else:
                reason = failed.pop(0) if failed else "lost on the Ray cluster"
                out.append(
                    {"drive_id": d, "status": "error", "reason": f"ray worker failed: {reason}"}
                )
        return out
    finally:
        if started_here:
            ray.shutdown()
