"""Benchmark of `mapfeat train`: drivelets/s of Table-1 model 5 at its default size.

Builds (or reuses) a simulated store of ``--minutes`` per drive × 2 drives through the
real pipeline (simulate → graph → ingest → match → extract), then measures:

- loading: rows/s of ``DriveletDataset`` (samples + frame decode + route-map rendering);
- training: drivelets/s of full optimisation steps (G + D) of model 5, and the epoch
  time this implies for all drivelets of the store (18,000 steps for 30 minutes);
- peak memory (``resource.getrusage`` max RSS).

Usage::

    .venv/bin/python benchmarks/bench_train.py [--minutes 15] [--steps 200] [--device cpu]

Writes ``benchmarks/results/train.json`` and ``train.md``. The machine is shared: the
figures are noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def build_store(work: Path, minutes: int, seed: int) -> tuple[Path, Path]:
    """Simulate and process a store in ``work`` (reused when already there)."""
    from mapfeat.cli import main

    sim, graph, store = work / "sim", work / "graph", work / "store"
    done = work / ".done"
    if done.is_file() and done.read_text() == f"{minutes}:{seed}":
        return store, graph
    import shutil

    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    steps = [
        ["simulate", "--out", str(sim), "--seed", str(seed), "--minutes", str(minutes)],
        ["graph", "--osm", str(sim / "town.osm"), "--out", str(graph)],
        ["ingest", "--src", str(sim), "--store", str(store)],
        ["match", "--graph", str(graph), "--store", str(store)],
        ["extract", "--graph", str(graph), "--store", str(store)],
    ]
    for argv in steps:
        if main(argv) != 0:
            sys.exit(f"bench_train: `mapfeat {' '.join(argv)}` failed")
    done.write_text(f"{minutes}:{seed}")
    return store, graph


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=int, default=15, help="minutes per drive (2 drives)")
    ap.add_argument("--steps", type=int, default=200, help="optimisation steps to time")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--config", default=str(ROOT / "pipelines" / "model5_human_like.toml"))
    ap.add_argument("--work", default="/tmp/mapfeat_bench_train")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: trainer's auto)")
    ap.add_argument(
        "--full-epoch",
        action="store_true",
        help="also run `train` for one whole epoch over every drive and time it",
    )
    ap.add_argument("--tag", default="", help="name of the results entry (default device-threads)")
    args = ap.parse_args()

    import torch

    from mapfeat.train.trainer import set_threads

    set_threads(args.threads)
    args.tag = args.tag or f"{args.device}-{torch.get_num_threads()}threads"

    from mapfeat.train.config import load_config
    from mapfeat.train.data import DriveletDataset, check_store, connect
    from mapfeat.train.model import build_model
    from mapfeat.train.objective import Objective
    from mapfeat.train.trainer import _collate, _renderer, _to, train_step

    t0 = time.perf_counter()
    store, graph = build_store(Path(args.work), args.minutes, args.seed)
    t_pipeline = time.perf_counter() - t0

    cfg = load_config(args.config, {"data.graph": str(graph), "trainer.device": args.device})
    con = connect(store)
    ids = check_store(con, cfg)
    renderer, _ = _renderer(cfg, graph)
    t0 = time.perf_counter()
    ds = DriveletDataset(con, ids, cfg, renderer=renderer)
    t_load = time.perf_counter() - t0
    rows = len(ds.ts)

    dev = torch.device(args.device)
    model, disc = build_model(cfg)
    model.to(dev)
    disc.to(dev)
    opt_g = torch.optim.Adam(model.parameters(), lr=cfg.trainer.lr)
    opt_d = torch.optim.Adam(disc.parameters(), lr=cfg.objective.d_lr)
    obj = Objective(cfg, ds.norm)
    loader = torch.utils.data.DataLoader(
        ds,
        batch_size=cfg.trainer.batch_size,
        shuffle=True,
        generator=torch.Generator().manual_seed(0),
        collate_fn=_collate,
        drop_last=True,
    )
    it = iter(loader)
    for _ in range(5):  # warm-up
        train_step(model, disc, opt_g, opt_d, obj, _to(next(it), dev))
    if dev.type == "cuda":
        torch.cuda.synchronize()
    n = 0
    t0 = time.perf_counter()
    for i, batch in enumerate(it):
        if i >= args.steps:
            break
        train_step(model, disc, opt_g, opt_d, obj, _to(batch, dev))
        n += len(batch["target"])
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t_train = time.perf_counter() - t0
    dps = n / t_train
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    n_params = sum(p.numel() for p in model.parameters())
    res = {
        "tag": args.tag,
        "config": Path(args.config).name,
        "device": str(dev),
        "torch_threads": torch.get_num_threads(),
        "cpu": platform.processor() or platform.machine(),
        "store_minutes": 2 * args.minutes,
        "store_rows": rows,
        "drivelets": len(ds),
        "pipeline_s": round(t_pipeline, 1),
        "load_s": round(t_load, 2),
        "load_rows_per_s": round(rows / t_load, 1),
        "timed_drivelets": n,
        "train_drivelets_per_s": round(dps, 1),
        "epoch_estimate_s": round(len(ds) / dps, 1),
        "epoch_estimate_incl_load_s": round(len(ds) / dps + t_load, 1),
        "generator_params": n_params,
        "peak_rss_mb": round(peak_mb, 1),
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    if args.full_epoch:
        import shutil
        import tempfile

        from mapfeat.train.trainer import train

        run = Path(tempfile.mkdtemp(prefix="bench_train_run_")) / "run"
        over = {"split.val_fraction": 0.0, "split.test_fraction": 0.0, "trainer.epochs": 1}
        t0 = time.perf_counter()
        train(store, cfg.replace(over), run, graph=graph)
        res["full_epoch_wall_s"] = round(time.perf_counter() - t0, 1)
        ep = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
        ep = [x for x in ep if x["event"] == "epoch"][-1]
        res["full_epoch_train_s"] = round(ep["seconds"], 1)
        res["full_epoch_drivelets_per_s"] = round(ep["drivelets_per_s"], 1)
        shutil.rmtree(run.parent, ignore_errors=True)
    res["load_avg_1min"] = round(os.getloadavg()[0], 2)
    print(json.dumps(res, indent=2))
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / "train.json"
    allres = json.loads(path.read_text()) if path.is_file() else {}
    allres[args.tag] = res
    path.write_text(json.dumps(allres, indent=2, sort_keys=True) + "\n")
    lines = [
        "# Training benchmark (model 5, default size)",
        "",
        "`.venv/bin/python benchmarks/bench_train.py` — 2 simulated drives through the whole",
        "pipeline, then full G + D optimisation steps (batch 16, O = 5, k = 3, 64×32 RGB",
        "frames, 32×32 route maps). 2-core machine, possibly shared: figures are noisy;",
        "`load avg` is the 1-minute load when the run ended. With 2 torch threads on an",
        "oversubscribed machine OpenMP spin-waiting can make steps several times slower",
        "(back to back at 01:20 UTC, load ≈ 5.5: 17.5 drivelets/s with 2 threads, 228 with 1);",
        "the trainer's `threads = 0` therefore uses one thread on a busy machine.",
        "",
        "| tag | device | threads | store min | drivelets | load rows/s | train drivelets/s "
        "| epoch est. (s) | full epoch, wall (s) | peak RSS (MB) | load avg |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in allres.values():
        lines.append(
            f"| {r['tag']} | {r['device']} | {r['torch_threads']} | {r['store_minutes']} "
            f"| {r['drivelets']} | {r['load_rows_per_s']} | {r['train_drivelets_per_s']} "
            f"| {r['epoch_estimate_s']} | {r.get('full_epoch_wall_s', '')} "
            f"| {r['peak_rss_mb']} | {r.get('load_avg_1min', '')} |"
        )
    (RESULTS / "train.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
