"""Benchmark of feature extraction: rows/s per core and the share of reading/writing.

    .venv/bin/python benchmarks/bench_extract.py [--hours H] [--repeat N]

A synthetic city (a grid of 100 m blocks with signals, crossings and give-way signs) and a
random-walk drive at 10 m/s with 1 Hz matched fixes and 10 Hz CAN; the drive is written
to a temporary store, then one ``extract_store`` task is timed split into reading
(matched, route, can), computing (``extract_drive``) and writing (``features``). Runs in
one process (one core). Writes ``benchmarks/results/extract.md`` and ``extract.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CRS = "+proj=tmerc +lat_0=47.37 +lon_0=8.54 +k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"


def grid_city(n: int = 25, block: float = 100.0, seed: int = 0):
    """An n×n grid of two-way streets with a few tagged nodes and wiggly geometry."""
    import shapely
    from pyproj import Transformer

    from mapfeat.graph import RoadGraph

    rng = np.random.default_rng(seed)
    inv = Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
    nid = lambda i, j: i * n + j  # noqa: E731
    rows = []
    for i in range(n):
        for j in range(n):
            for di, dj in ((1, 0), (0, 1)):
                a, b = i + di, j + dj
                if a >= n or b >= n:
                    continue
                t = np.linspace(0, 1, 6)
                x = block * (i + di * t)
                y = block * (j + dj * t)
                wob = rng.normal(0, 1.0, len(t))
                wob[[0, -1]] = 0
                x, y = x + wob * dj, y + wob * di  # sideways wobble
                lon, lat = inv.transform(x, y)
                rows.append(
                    {
                        "u": nid(i, j),
                        "v": nid(a, b),
                        "highway": "residential",
                        "speed_limit_kmh": float(rng.choice([30, 50, 50, 80])),
                        "geometry": shapely.LineString(np.c_[lon, lat]),
                    }
                )
    ids = np.arange(n * n)
    x, y = block * (ids // n), block * (ids % n)
    lon, lat = inv.transform(x.astype(float), y.astype(float))
    nodes = pd.DataFrame(
        {
            "node_id": ids,
            "lon": lon,
            "lat": lat,
            "traffic_signals": rng.random(n * n) < 0.2,
            "crossing": rng.random(n * n) < 0.3,
            "give_way": rng.random(n * n) < 0.2,
        }
    )
    return RoadGraph.from_tables(pd.DataFrame(rows), nodes, meta={"projection": {"proj": CRS}})


def random_walk(g, length_m: float, seed: int = 1) -> np.ndarray:
    """Edge indices of a random walk without U-turns, at least ``length_m`` long."""
    rng = np.random.default_rng(seed)
    e = int(rng.integers(g.n_edges))
    out = [e]
    total = g.edge_len_xy[e]
    while total < length_m:
        v = g.edge_v[e]
        nxt = g.out_edges[g.out_offsets[v] : g.out_offsets[v + 1]]
        nxt = nxt[nxt != g.edge_reverse[e]]
        e = int(rng.choice(nxt))
        out.append(e)
        total += g.edge_len_xy[e]
    return np.array(out)


def drive_tables(g, route: np.ndarray, hours: float, speed: float = 10.0, seed: int = 2):
    """Matched fixes (1 Hz), route and CAN (10 Hz) of a drive along ``route``."""
    rng = np.random.default_rng(seed)
    n = int(hours * 3600) + 1
    t = np.arange(n, dtype=float)
    v = speed * (1 + 0.3 * np.sin(t / 40.0))
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]))])
    start = np.concatenate([[0.0], np.cumsum(g.edge_len_xy[route])])
    s = np.minimum(s, start[-1] - 1e-6)
    k = np.searchsorted(start, s, side="right") - 1
    t0 = 1_700_000_000
    ts = pd.to_datetime((t0 + t) * 1e6, unit="us", utc=True).astype("datetime64[us, UTC]")
    matched = pd.DataFrame(
        {
            "ts": ts,
            "edge_id": pd.array(g.edge_id[route[k]], dtype="Int64"),
            "offset_m": s - start[k] + rng.normal(0, 0.5, n),
            "snap_lat": 47.37,
            "snap_lon": 8.54,
            "dist_m": 2.0,
            "segment": np.zeros(n, np.int32),
            "prob": 1.0,
        }
    )
    used = route[: int(k.max()) + 1]
    rt = pd.DataFrame(
        {
            "segment": np.zeros(len(used), np.int32),
            "seq": np.arange(len(used)),
            "edge_id": g.edge_id[used],
        }
    )
    ct = np.arange(0, (n - 1) * 10 + 1) / 10.0
    can = pd.DataFrame(
        {
            "ts": pd.to_datetime((t0 + ct) * 1e6, unit="us", utc=True).astype(
                "datetime64[us, UTC]"
            ),
            "steering_deg": 0.0,
            "speed_kmh": np.interp(ct, t, v) * 3.6 * 1.02,
        }
    )
    return matched, rt, can


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0, help="hours of driving per run")
    ap.add_argument("--repeat", type=int, default=3, help="timed repetitions (best is kept)")
    args = ap.parse_args()

    from mapfeat.extract import ExtractConfig, extract_drive, features_along_route
    from mapfeat.extract.store_job import _make_state, _task
    from mapfeat.graph.folder import graph_digest
    from mapfeat.store import Store

    g = grid_city()
    route = random_walk(g, args.hours * 3600 * 13.0)
    matched, rt, can = drive_tables(g, route, args.hours)
    cfg = ExtractConfig()

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        gdir = g.save(tmp / "graph")
        store = Store(tmp / "store")
        store.write("matched", "d1", matched, {"fingerprint": "m"})
        store.write("route", "d1", rt, {"fingerprint": "r"})
        store.write("can", "d1", can, {"fingerprint": "c"})
        state = _make_state(
            str(store.root),
            str(gdir),
            cfg,
            None,
            {"graph_info": graph_digest(gdir), "graph_dir": str(gdir), "force": True},
        )
        graph = state["graph"]

        best = {}
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            m = store.read("matched", "d1")
            r = store.read("route", "d1")
            c = store.read("can", "d1", columns=["ts", "speed_kmh"])
            t1 = time.perf_counter()
            df = extract_drive(graph, m, r, c, cfg)
            t2 = time.perf_counter()
            store.write("features", "d1", df, {"fingerprint": "f"})
            t3 = time.perf_counter()
            # the pure core on the same positions
            idx = graph.edge_index(r["edge_id"].to_numpy(np.int64))
            features_along_route(graph, idx, df["s_m"].to_numpy(), cfg)
            t4 = time.perf_counter()
            # the whole engine task (fingerprint + read + extract + write)
            _task(state, "d1")
            t5 = time.perf_counter()
            cur = {
                "read": t1 - t0,
                "extract": t2 - t1,
                "write": t3 - t2,
                "core": t4 - t3,
                "task": t5 - t4,
            }
            best = {k: min(v, best.get(k, v)) for k, v in cur.items()}  # best of each
        rows = len(df)
        # grid without CAN for comparison
        no_can = float("inf")
        for _ in range(args.repeat):
            t6 = time.perf_counter()
            extract_drive(graph, m, r, None, cfg)
            no_can = min(no_can, time.perf_counter() - t6)

    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    io = best["read"] + best["write"]
    total = io + best["extract"]
    res = {
        "rows": rows,
        "route_km": round(float(g.edge_len_xy[route].sum()) / 1000, 1),
        "graph": f"{g.n_nodes} nodes, {g.n_edges} edges",
        "rows_per_s_extract_drive": round(rows / best["extract"]),
        "rows_per_s_extract_drive_no_can": round(rows / no_can),
        "rows_per_s_features_along_route": round(rows / best["core"]),
        "rows_per_s_task_incl_io": round(rows / best["task"]),
        "seconds": {k: round(v, 4) for k, v in best.items()},
        "share_read": round(best["read"] / total, 3),
        "share_write": round(best["write"] / total, 3),
        "peak_rss_mb": round(peak_mb, 1),
    }
    print(json.dumps(res, indent=1))
    out = ROOT / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "extract.json").write_text(json.dumps(res, indent=1) + "\n")
    md = [
        "# extract benchmark",
        "",
        f"`.venv/bin/python benchmarks/bench_extract.py --hours {args.hours:g} --repeat {args.repeat}` "
        "(one process, one core; the best time of the repetitions for each line).",
        "",
        f"Noisy: {os.cpu_count()} cores, possibly shared; load average at the end "
        f"{tuple(round(x, 2) for x in os.getloadavg())}.",
        "",
        f"Drive: {rows} grid rows ({args.hours:g} h at 0.1 s), 1 Hz fixes, 10 Hz CAN, "
        f"route {res['route_km']} km on a grid city ({res['graph']}).",
        "",
        "| what | rows/s |",
        "|---|---|",
        f"| `extract_drive` (positions with CAN + 15 features) | {res['rows_per_s_extract_drive']:,} |",
        f"| `extract_drive` without CAN | {res['rows_per_s_extract_drive_no_can']:,} |",
        f"| `features_along_route` (the core) | {res['rows_per_s_features_along_route']:,} |",
        f"| whole store task (fingerprint, read, extract, write) | {res['rows_per_s_task_incl_io']:,} |",
        "",
        f"Time split of read + extract + write: reading {res['share_read']:.0%}, "
        f"writing {res['share_write']:.0%}, extracting {1 - res['share_read'] - res['share_write']:.0%} "
        f"(seconds: {res['seconds']}).",
        "",
        f"Peak RSS of the process: {res['peak_rss_mb']} MB.",
        "",
    ]
    (out / "extract.md").write_text("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
