"""Scale match + extract over 1, 2 (and 16) workers on simulated drives.

Simulates N drives (no frames), builds the graph, ingests them, then for each worker count
runs ``match`` and ``extract`` on a fresh copy of the store with the local engine (and,
with ``--ray``, the Ray engine) and prints drives/s and the parallel efficiency
``T(1) / (n * T(n))``. It also measures what ``docs/scaling.md`` needs: per-core rates of
every stage and the bytes per row of each table in the store the pipeline wrote (``du``
of each table folder divided by its rows), frames included from a short drive with frames.

    .venv/bin/python benchmarks/bench_scaling.py            # 8 drives x 5 min, 1 and 2 workers
    .venv/bin/python benchmarks/bench_scaling.py --drives 16 --minutes 15 --ray

Writes ``benchmarks/results/scaling.md`` and ``scaling.json``. The load average is
printed beside every timing: on a shared machine the efficiency is an underestimate.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + ch.ru_utime + ch.ru_stime


def _du_bytes(path: Path) -> int:
    """Disk usage (bytes) as ``du`` counts it (allocated blocks)."""
    out = subprocess.run(["du", "-s", "-B1", str(path)], capture_output=True, text=True)
    return int(out.stdout.split()[0]) if out.returncode == 0 else 0


def _file_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _rows(path: Path) -> int:
    import pyarrow.parquet as pq

    return sum(pq.ParquetFile(p).metadata.num_rows for p in path.rglob("part-*.parquet"))


def _table_sizes(store: Path) -> dict:
    out = {}
    for table, folder in (
        ("gps", "gps"),
        ("can", "can"),
        ("frames", "frames"),
        ("matched", "matched"),
        ("route", "route"),
        ("features", "features/v2"),
    ):
        p = store / folder
        if not p.is_dir():
            continue
        rows = _rows(p)
        du, size = _du_bytes(p), _file_bytes(p)
        out[table] = {
            "rows": rows,
            "du_bytes": du,
            "file_bytes": size,
            "du_bytes_per_row": du / rows if rows else None,
            "file_bytes_per_row": size / rows if rows else None,
        }
    return out


def _timed(fn):
    load = os.getloadavg()[0]
    c0, t0 = _cpu_s(), time.perf_counter()
    res = fn()
    return res, time.perf_counter() - t0, _cpu_s() - c0, load


def _check(rows, what):
    bad = [r for r in rows if r.get("status") != "ok"]
    if bad:
        raise SystemExit(f"{what}: {len(bad)} drives failed, e.g. {bad[0]}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drives", type=int, default=8)
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--workers", default=None, help="comma list (default 1,2 and 16 if cores>=16)")
    ap.add_argument("--repeat", type=int, default=2, help="best of R runs per worker count")
    ap.add_argument("--ray", action="store_true", help="also time the Ray engine (all CPUs)")
    ap.add_argument("--frames-minutes", type=float, default=1.0, help="0: skip frame bytes")
    ap.add_argument("--out", default=str(RESULTS / "scaling"), help="results prefix")
    ap.add_argument("--keep", metavar="DIR", help="work in DIR and keep it")
    ap.add_argument("--seed", type=int, default=1, help="simulator seed")
    args = ap.parse_args(argv)

    from mapfeat.cli import main as cli
    from mapfeat.extract.store_job import extract_store
    from mapfeat.match.store_job import match_store
    from mapfeat.simulate import SimConfig, simulate
    from mapfeat.store import ingest

    cores = len(os.sched_getaffinity(0))
    if args.workers:
        counts = [int(w) for w in args.workers.split(",")]
    else:
        counts = [1, 2] + ([16] if (os.cpu_count() or 1) >= 16 else [])
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-scaling-"))
    work.mkdir(parents=True, exist_ok=True)
    res: dict = {
        "command": "benchmarks/bench_scaling.py " + " ".join(argv or sys.argv[1:]),
        "machine": f"{platform.machine()}, {cores} cores, Python {platform.python_version()}",
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "drives": args.drives,
        "minutes": args.minutes,
        "stages": {},
        "scaling": [],
    }
    try:
        sim, graph, base = work / "sim", work / "graph", work / "store"
        cfg = SimConfig(
            drives=args.drives,
            minutes=args.minutes,
            frames=False,
            truth_features=False,
            seed=args.seed,
        )
        _, t, c, load = _timed(lambda: simulate(sim, cfg))
        hours = args.drives * args.minutes / 60
        res["stages"]["simulate"] = {"wall_s": t, "cpu_s": c, "load": load, "hours": hours}
        assert cli(["graph", "--osm", str(sim / "town.osm"), "--out", str(graph)]) == 0
        rows, t, c, load = _timed(lambda: ingest(sim, base, workers=1))
        _check(rows, "ingest")
        sizes = _table_sizes(base)
        n_in = sizes["gps"]["rows"] + sizes["can"]["rows"]
        res["stages"]["ingest"] = {"wall_s": t, "cpu_s": c, "load": load, "rows": n_in}
        res["stages"]["ingest"]["rows_per_cpu_s"] = n_in / c

        def one(engine: str, w: int, tag: str) -> dict:
            best = None
            for r in range(args.repeat):
                store = work / f"store-{tag}-{r}"
                shutil.rmtree(store, ignore_errors=True)
                shutil.copytree(base, store)
                kw = {"engine": engine, "workers": w}
                m, tm, cm, lm = _timed(lambda s=store, kw=kw: match_store(s, graph, **kw))
                _check(m, "match")
                e, te, ce, le = _timed(lambda s=store, kw=kw: extract_store(s, graph, **kw))
                _check(e, "extract")
                run = {
                    "engine": engine,
                    "workers": w,
                    "match_s": tm,
                    "extract_s": te,
                    "total_s": tm + te,
                    "match_cpu_s": cm,
                    "extract_cpu_s": ce,
                    "cpu_s": cm + ce,
                    "load": round((lm + le) / 2, 2),
                    "store": store,
                }
                if best is None or run["total_s"] < best["total_s"]:
                    if best is not None:
                        shutil.rmtree(best["store"], ignore_errors=True)
                    best = run
                else:
                    shutil.rmtree(store, ignore_errors=True)
            return best

        runs = [one("local", w, f"local{w}") for w in counts]
        if args.ray:  # one Ray for the timed jobs, as on a running cluster; its start apart
            import ray

            _, t, c, load = _timed(
                lambda: ray.init(num_cpus=cores, include_dashboard=False, log_to_driver=False)
            )
            res["stages"]["ray_start"] = {"wall_s": t, "load": load}
            try:
                runs.append(one("ray", None, "ray"))
            finally:
                ray.shutdown()
        t1 = runs[0]["total_s"] if runs[0]["workers"] == 1 else None
        first = runs[0]["store"]
        outs = _table_sizes(first)
        for run in runs:
            n = run["workers"] or cores
            run["drives_per_s"] = args.drives / run["total_s"]
            run["efficiency"] = t1 / (n * run["total_s"]) if t1 else None
            run["cpu_ratio"] = run["cpu_s"] / runs[0]["cpu_s"] if run["engine"] == "local" else None
            run["store"] = str(run["store"])
            res["scaling"].append(run)
        r1 = runs[0]
        res["stages"]["match"] = {
            "wall_s": r1["match_s"],
            "points": outs["matched"]["rows"],
            "points_per_s_1worker": outs["matched"]["rows"] / r1["match_s"],
            "points_per_cpu_s": outs["matched"]["rows"] / r1["match_cpu_s"],
        }
        res["stages"]["extract"] = {
            "wall_s": r1["extract_s"],
            "rows": outs["features"]["rows"],
            "rows_per_s_1worker": outs["features"]["rows"] / r1["extract_s"],
            "rows_per_cpu_s": outs["features"]["rows"] / r1["extract_cpu_s"],
        }
        sizes.update({k: v for k, v in outs.items() if k not in sizes})
        if args.frames_minutes > 0:  # bytes per frame: one short drive with frames
            fsim, fstore = work / "fsim", work / "fstore"
            fcfg = SimConfig(drives=1, minutes=args.frames_minutes, truth_features=False, seed=2)
            _, t, c, load = _timed(lambda: simulate(fsim, fcfg))
            res["stages"]["simulate_frames"] = {
                "wall_s": t,
                "cpu_s": c,
                "load": load,
                "hours": args.frames_minutes / 60,
                "image": f"{fcfg.image_width}x{fcfg.image_height}",
            }
            _check(ingest(fsim, fstore, workers=1), "ingest frames")
            fs = _table_sizes(fstore)
            if "frames" in fs:
                sizes["frames"] = fs["frames"]
                sizes["frames"]["hz"] = fs["frames"]["rows"] / (args.frames_minutes * 60)
        res["sizes"] = sizes
        res["load_end"] = os.getloadavg()
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    _write(res, Path(args.out))
    return 0


def _write(res: dict, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(res, indent=2) + "\n")
    lines = [
        "# Scaling benchmark: match + extract over workers",
        "",
        f"`.venv/bin/python {res['command'].strip()}` on {res['machine']}, {res['started']}.",
        f"{res['drives']} simulated drives x {res['minutes']:g} min (no frames); each row is the "
        "best of the repeats on a fresh copy of the ingested store. The machine may be shared "
        "with other jobs: the load average (1 min, at the start of each stage) is beside "
        "each timing, and with a load above the core count the efficiency is an underestimate.",
        "",
        "| engine | workers | match s | extract s | total s | drives/s | efficiency | CPU s (ratio to 1 worker) | load avg |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["scaling"]:
        eff = f"{100 * r['efficiency']:.0f}%" if r["efficiency"] is not None else "-"
        cpu = f"{r['cpu_s']:.1f} ({r['cpu_ratio']:.2f})" if r["cpu_ratio"] else "-"
        lines.append(
            f"| {r['engine']} | {r['workers'] or 'all CPUs'} | {r['match_s']:.2f} | "
            f"{r['extract_s']:.2f} | {r['total_s']:.2f} | {r['drives_per_s']:.2f} | {eff} | "
            f"{cpu} | {r['load']} |"
        )
    st = res["stages"]
    lines += [
        "",
        "Efficiency = T(1 worker) / (workers x T(workers)), on wall-clock time. CPU s counts "
        "this process and its worker processes (Ray's workers are not counted); a ratio near "
        "1 means the parallel run spent no extra CPU (graph loads, process starts) on the "
        "same work, so on an unloaded machine its efficiency would be about 1 / ratio.",
    ]
    if "ray_start" in st:
        lines.append(
            f"Ray started once before its row ({st['ray_start']['wall_s']:.1f} s, not in the "
            "row): a job on a running cluster pays only its actors' start and graph load."
        )
    lines += [
        "",
        "## Per-core rates (one worker)",
        "",
        "Wall-clock rates suffer from the machine's load; the CPU-second rates are what one "
        "dedicated core does.",
        "",
        "| stage | wall-clock rate | per CPU-second |",
        "|---|---|---|",
        f"| simulate (no frames) | {3600 * st['simulate']['hours'] / st['simulate']['wall_s']:,.0f}x "
        f"real time ({st['simulate']['wall_s'] / st['simulate']['hours']:.1f} s per driven hour) | "
        f"{st['simulate']['cpu_s'] / st['simulate']['hours']:.1f} CPU s per driven hour |",
        f"| ingest (gps + can, validated, written) | {st['ingest']['rows'] / st['ingest']['wall_s']:,.0f} rows/s | "
        f"{st['ingest']['rows_per_cpu_s']:,.0f} rows/s |",
        f"| match (store job: read, match, write) | {st['match']['points_per_s_1worker']:,.0f} GPS points/s | "
        f"{st['match']['points_per_cpu_s']:,.0f} points/s |",
        f"| extract (store job: read, extract, write) | {st['extract']['rows_per_s_1worker']:,.0f} feature rows/s | "
        f"{st['extract']['rows_per_cpu_s']:,.0f} rows/s |",
    ]
    if "simulate_frames" in st:
        sf = st["simulate_frames"]
        lines.append(
            f"| simulate with frames {sf['image']} | {sf['wall_s'] / sf['hours']:.0f} s per driven hour | "
            f"{sf['cpu_s'] / sf['hours']:.0f} CPU s per driven hour |"
        )
    lines += [
        "",
        "## Bytes per row in the store (zstd Parquet, one file per drive and table)",
        "",
        "| table | rows | du bytes | du bytes/row | file bytes/row |",
        "|---|---|---|---|---|",
    ]
    for t, s in res["sizes"].items():
        lines.append(
            f"| {t} | {s['rows']:,} | {s['du_bytes']:,} | {s['du_bytes_per_row']:.1f} | "
            f"{s['file_bytes_per_row']:.1f} |"
        )
    if "frames" in res["sizes"] and "hz" in res["sizes"]["frames"]:
        lines.append("")
        lines.append(f"Frames: {res['sizes']['frames']['hz']:.1f} per second of driving.")
    lines += ["", f"Load average at the end: {tuple(round(x, 2) for x in res['load_end'])}.", ""]
    out.with_suffix(".md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
