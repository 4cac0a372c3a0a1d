"""Benchmark of the feature store: ingest rows/s and scenario-query latency.

1. Ingest: generated drives in the ingest layout (gps.csv at 10 Hz + can.csv at 100 Hz)
   through ``mapfeat.store.ingest``; rows/s over all rows read, validated and written.
2. Query: a generated store of ``--drives`` drives x ``--rows-per-drive`` feature rows
   (default 500 x 20,000 = 10 M rows) plus CAN at the same rate, written with pyarrow
   directly in a temp dir (deleted afterwards); latency of ``SELECT count(*) FROM
   scenario_a`` (target < 1 s on 2 cores), of a scenario pull into pandas, and of the
   view setup (``open_store``).

Run::

    .venv/bin/python benchmarks/bench_store.py            # full size
    .venv/bin/python benchmarks/bench_store.py --quick    # 50 drives x 20,000 rows

Writes ``benchmarks/results/store.json`` and ``benchmarks/results/store.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from mapfeat.store import ingest, load_schema, open_store
from mapfeat.store.layout import DATA_FILE, partition_dir

RESULTS = Path(__file__).resolve().parent / "results"
T0_US = 1_700_000_000 * 1_000_000


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _gen_ingest_src(root: Path, drives: int, gps_rows: int) -> int:
    rng = np.random.default_rng(1)
    total = 0
    for i in range(drives):
        d = root / "drives" / f"{i:08d}"
        d.mkdir(parents=True)
        t = 1_700_000_000 + np.arange(gps_rows) * 0.1
        lat = 47.0 + np.cumsum(rng.normal(0, 1e-5, gps_rows))
        lon = 8.0 + np.cumsum(rng.normal(0, 1e-5, gps_rows))
        pd.DataFrame({"ts": t, "lat": lat, "lon": lon, "accuracy_m": 3.0}).to_csv(
            d / "gps.csv", index=False, float_format="%.7f"
        )
        n_can = gps_rows * 10
        tc = 1_700_000_000 + np.arange(n_can) * 0.01
        pd.DataFrame(
            {
                "ts": tc,
                "steering_deg": rng.normal(0, 30, n_can).round(2),
                "speed_kmh": rng.uniform(0, 120, n_can).round(2),
            }
        ).to_csv(d / "can.csv", index=False, float_format="%.3f")
        total += gps_rows + n_can
    return total


def bench_ingest(drives: int, gps_rows: int, workers: int) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="mapfeat-bench-ingest-"))
    try:
        rows = _gen_ingest_src(tmp / "src", drives, gps_rows)
        t = time.perf_counter()
        out = ingest(tmp / "src", tmp / "store", workers=workers)
        first = time.perf_counter() - t
        assert all(r["status"] == "ok" for r in out), out
        t = time.perf_counter()
        again = ingest(tmp / "src", tmp / "store", workers=workers)
        rerun = time.perf_counter() - t
        assert all(r["status"] == "skipped" for r in again)
        return {
            "drives": drives,
            "rows": rows,
            "workers": workers,
            "seconds": round(first, 3),
            "rows_per_s": round(rows / first),
            "rerun_unchanged_s": round(rerun, 3),
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _feature_table(drive_id: str, n: int, rng: np.random.Generator) -> pa.Table:
    schema = load_schema("features")

    def maybe_null(values: np.ndarray, frac: float) -> pa.Array:
        mask = rng.random(n) < frac
        return pa.array(values.astype("float32"), mask=mask, type=pa.float32())

    ts = pa.array(T0_US + np.arange(n, dtype="int64") * 100_000, pa.timestamp("us", tz="UTC"))
    limits = rng.choice(np.array([30, 50, 80, 120], dtype="float32"), n, p=[0.2, 0.4, 0.3, 0.1])
    cols = {
        "drive_id": pa.array([drive_id] * n, pa.string()),
        "ts": ts,
        "segment": pa.array(np.zeros(n, dtype="int32")),
        "s_m": pa.array(np.arange(n) * 1.2),
        "edge_id": pa.array(rng.integers(0, 50_000, n)),
        "dist_intersection_m": maybe_null(rng.uniform(0, 250, n), 0.3),
        "dist_traffic_light_m": maybe_null(rng.uniform(0, 250, n), 0.7),
        "dist_pedestrian_crossing_m": maybe_null(rng.uniform(0, 250, n), 0.6),
        "dist_yield_sign_m": maybe_null(rng.uniform(0, 250, n), 0.8),
        "speed_limit_kmh": pa.array(limits),
        "free_flow_speed_kmh": pa.array((limits * 0.9).astype("float32")),
        "curvature_1pm": pa.array(rng.exponential(0.005, n).astype("float32")),
        "turn_number": pa.array(rng.integers(0, 5, n).astype("int16")),
        "our_road_heading_deg": maybe_null(rng.uniform(-180, 180, n), 0.3),
        "other_roads_heading_deg": pa.ListArray.from_arrays(
            pa.array(np.arange(0, 2 * n + 1, 2, dtype="int32")),
            pa.array(rng.uniform(-180, 180, 2 * n).astype("float32")),
        ),
    }
    for m in (1, 5, 10, 20, 50):
        cols[f"future_heading_{m}m_deg"] = pa.array(rng.normal(0, 10 * m**0.5, n).astype("float32"))
    return pa.Table.from_arrays([cols[f.name] for f in schema], schema=schema)


def _can_table(drive_id: str, n: int, rng: np.random.Generator) -> pa.Table:
    schema = load_schema("can")
    ts = T0_US + np.arange(n, dtype="int64") * 100_000 + rng.integers(-40_000, 40_000, n)
    ts.sort()
    return pa.Table.from_arrays(
        [
            pa.array([drive_id] * n, pa.string()),
            pa.array(ts, pa.timestamp("us", tz="UTC")),
            pa.array(rng.normal(0, 30, n)),
            pa.array(rng.uniform(0, 120, n)),
        ],
        schema=schema,
    )


def generate_store(root: Path, drives: int, rows: int) -> float:
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    for i in range(drives):
        drive = f"{i:08d}"
        for table, tbl in (
            ("features", _feature_table(drive, rows, rng)),
            ("can", _can_table(drive, rows, rng)),
        ):
            path = partition_dir(root, table, drive) / DATA_FILE
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(tbl, path, compression="zstd")
        if (i + 1) % 50 == 0:
            print(f"  generated {i + 1}/{drives} drives", file=sys.stderr)
    return time.perf_counter() - t


_CPU: dict[str, list[float]] = {}


def _timed(fn, repeat: int, key: str | None = None) -> tuple[list[float], object]:
    """Wall times of ``repeat`` calls (CPU seconds of this process, all threads, in _CPU)."""
    times, cpus, out = [], [], None
    for _ in range(repeat):
        c = time.process_time()
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    if key:
        _CPU[key] = cpus
    return times, out


def bench_query(drives: int, rows: int, repeat: int) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="mapfeat-bench-store-"))
    try:
        gen_s = generate_store(tmp, drives, rows)
        size_mb = sum(f.stat().st_size for f in tmp.rglob("*.parquet")) / 2**20
        open_times, con = _timed(lambda: open_store(tmp), 3)
        res = {
            "drives": drives,
            "feature_rows": drives * rows,
            "can_rows": drives * rows,
            "store_mb": round(size_mb, 1),
            "generate_s": round(gen_s, 2),
            "open_store_s": round(min(open_times), 3),
        }
        queries = {
            "count_scenario_a": "SELECT count(*) FROM scenario_a",
            "count_scenario_b": "SELECT count(*) FROM scenario_b",
            "count_features": "SELECT count(*) FROM features",
            "count_samples_with_can": "SELECT count(*) FROM samples WHERE steering_deg IS NOT NULL",
        }
        for name, sql in queries.items():
            n = 1 if name == "count_samples_with_can" else repeat
            times, out = _timed(lambda sql=sql: con.execute(sql).fetchone()[0], n, name)
            res[name] = {
                "rows": int(out),
                "median_s": round(statistics.median(times), 3),
                "min_s": round(min(times), 3),
                "cpu_s": round(statistics.median(_CPU[name]), 3),
            }
            print(f"  {name}: {out} rows, median {statistics.median(times):.3f} s", file=sys.stderr)
        pull_sql = (
            "SELECT drive_id, ts, steering_deg, speed_kmh, dist_traffic_light_m, "
            "dist_pedestrian_crossing_m, speed_limit_kmh FROM scenario_a"
        )
        times, df = _timed(lambda: con.execute(pull_sql).df(), max(1, repeat - 1), "pull_a")
        res["pull_scenario_a_pandas"] = {
            "rows": len(df),
            "median_s": round(statistics.median(times), 3),
            "cpu_s": round(statistics.median(_CPU["pull_a"]), 3),
            "rows_per_s": round(len(df) / statistics.median(times)),
        }
        times, df = _timed(
            lambda: con.sql(pull_sql).to_arrow_table().to_pandas(),
            max(1, repeat - 1),
            "pull_a_arrow",
        )
        res["pull_scenario_a_arrow_pandas"] = {
            "rows": len(df),
            "median_s": round(statistics.median(times), 3),
            "cpu_s": round(statistics.median(_CPU["pull_a_arrow"]), 3),
            "rows_per_s": round(len(df) / statistics.median(times)),
        }
        times, df = _timed(lambda: con.execute("SELECT * FROM scenario_b").df(), 1, "pull_b")
        res["pull_scenario_b_all_columns_pandas"] = {
            "rows": len(df),
            "seconds": round(times[0], 3),
            "cpu_s": round(_CPU["pull_b"][0], 3),
        }
        one = "SELECT * FROM samples WHERE drive_id = '00000007' ORDER BY ts"
        times, df = _timed(lambda: con.execute(one).df(), repeat, "one_drive")
        res["pull_one_drive_samples_pandas"] = {
            "rows": len(df),
            "median_s": round(statistics.median(times), 3),
            "cpu_s": round(statistics.median(_CPU["one_drive"]), 3),
        }
        con.close()
        return res
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drives", type=int, default=500)
    ap.add_argument("--rows-per-drive", type=int, default=20_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--ingest-drives", type=int, default=8)
    ap.add_argument("--ingest-gps-rows", type=int, default=20_000)
    ap.add_argument("--quick", action="store_true", help="50 drives x 20,000 rows")
    ap.add_argument("--no-write", action="store_true", help="do not write results files")
    args = ap.parse_args(argv)
    if args.quick:
        args.drives, args.ingest_drives, args.ingest_gps_rows = 50, 4, 5_000
    print("ingest ...", file=sys.stderr)
    ing = [bench_ingest(args.ingest_drives, args.ingest_gps_rows, w) for w in (1, 2)]
    for r in ing:
        print(f"  workers={r['workers']}: {r['rows_per_s']:,} rows/s", file=sys.stderr)
    print(f"query store {args.drives} x {args.rows_per_drive} ...", file=sys.stderr)
    q = bench_query(args.drives, args.rows_per_drive, args.repeat)
    result = {
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {
            "cpus": len(os.sched_getaffinity(0)),
            "python": platform.python_version(),
            "platform": platform.platform(),
            "note": "shared 2-core dev machine with other jobs running: figures are noisy",
            "load_avg": [round(x, 2) for x in os.getloadavg()],
        },
        "ingest": ing,
        "query": q,
        "peak_rss_mb": round(_peak_rss_mb(), 1),
    }
    print(json.dumps(result, indent=2))
    if not args.no_write:
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / "store.json").write_text(json.dumps(result, indent=2) + "\n")
        (RESULTS / "store.md").write_text(_markdown(result))
    return 0


def _markdown(r: dict) -> str:
    q = r["query"]
    lines = [
        "# Store benchmark",
        "",
        f"Run {r['when']} on {r['machine']['cpus']} CPUs ({r['machine']['platform']}). "
        f"{r['machine']['note']} (load average {r['machine']['load_avg']}).",
        "Reproduce: `.venv/bin/python benchmarks/bench_store.py`.",
        "",
        "## Ingest (gps.csv 10 Hz + can.csv 100 Hz, validated, written)",
        "",
        "| workers | drives | rows | seconds | rows/s | unchanged re-run s |",
        "|---|---|---|---|---|---|",
    ]
    for i in r["ingest"]:
        lines.append(
            f"| {i['workers']} | {i['drives']} | {i['rows']:,} | {i['seconds']} | "
            f"{i['rows_per_s']:,} | {i['rerun_unchanged_s']} |"
        )
    lines += [
        "",
        f"## Query ({q['feature_rows']:,} feature rows + {q['can_rows']:,} CAN rows in "
        f"{q['drives']} drives, {q['store_mb']} MiB)",
        "",
        f"`open_store` (views over all partitions): {q['open_store_s']} s",
        "",
        "| query | rows | median wall s | CPU s (all threads) |",
        "|---|---|---|---|",
    ]
    for k in ("count_scenario_a", "count_scenario_b", "count_features", "count_samples_with_can"):
        lines.append(f"| `{k}` | {q[k]['rows']:,} | {q[k]['median_s']} | {q[k]['cpu_s']} |")
    for key, label in (
        ("pull_scenario_a_pandas", "pull scenario_a (7 cols) to pandas, `.df()`"),
        ("pull_scenario_a_arrow_pandas", "same, `con.sql(q).to_arrow_table().to_pandas()`"),
        ("pull_scenario_b_all_columns_pandas", "pull scenario_b (all cols) to pandas"),
        ("pull_one_drive_samples_pandas", "one drive of samples (all cols) to pandas"),
    ):
        p = q[key]
        wall = p.get("median_s", p.get("seconds"))
        lines.append(f"| {label} | {p['rows']:,} | {wall} | {p['cpu_s']} |")
    lines += ["", f"Peak RSS: {r['peak_rss_mb']} MiB", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
