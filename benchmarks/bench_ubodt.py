"""The FMM approach measured against ours: a precomputed upper-bounded OD table (UBODT).

    .venv/bin/python benchmarks/bench_ubodt.py [--tracks 00000000 00000018 ...] [--delta 1000]

Route distances can come from bounded shortest-path searches or from a precomputed
upper-bounded origin-destination table (Yang & Gidófalvi 2018, FMM); this measures both
(mapfeat keeps the bounded searches). Per Kubička track (each has its own graph) this prints:

- ``match_s`` / ``routing_s``: our matcher on the track (``Matcher.match``), and the part of
  it spent in the windowed, cropped, multi-source bounded Dijkstra searches;
- ``ubodt_build_s``: the UBODT of the track's turn graph (``LineGraph``, the graph the
  matcher searches): for every directed edge, every edge reachable within ``--delta``
  metres, built with the same ``scipy.sparse.csgraph.dijkstra`` in chunks of sources and
  kept as sorted int64 keys (``src * n + dst``) with float32 distances;
- ``entries`` and ``MB`` of the table;
- ``lookup_s``: looking up every (candidate edge, next fix's candidate edge) pair of the
  trace (the same ``nearest_edges`` query and ``k`` as the matcher) with
  ``numpy.searchsorted``, the UBODT's per-trace cost, and the share of pairs found.

The table pays off once it is reused by enough traces on one graph:
``break_even = ubodt_build_s / (routing_s - lookup_s)`` traces. Writes
``benchmarks/results/ubodt.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
KUB = ROOT.parent / "shared" / "data" / "kubicka2015-dev"
RESULTS = ROOT / "benchmarks" / "results"

from mapfeat.graph.kubicka import kubicka_to_graph  # noqa: E402
from mapfeat.match import MatchConfig, Matcher  # noqa: E402
from mapfeat.match.kubicka import read_kubicka  # noqa: E402


def build_ubodt(lines, delta: float, chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Sorted keys ``src * n + dst`` and float32 distances of all pairs within ``delta``."""
    from scipy.sparse.csgraph import dijkstra

    n = len(lines.edge_u)
    g = lines._local_csr(np.arange(n))
    lines._local[:] = -1
    keys, vals = [], []
    for a in range(0, n, chunk):
        src = np.arange(a, min(a + chunk, n))
        d = dijkstra(g, directed=True, indices=src, limit=delta)
        r, c = np.nonzero(np.isfinite(d))
        keys.append(src[r].astype(np.int64) * n + c)
        vals.append(d[r, c].astype(np.float32))
    k = np.concatenate(keys)
    order = np.argsort(k, kind="stable")
    return k[order], np.concatenate(vals)[order]


def candidate_pairs(graph, trace, config: MatchConfig) -> np.ndarray:
    """(src, dst) edge pairs between consecutive fixes' candidates, as the matcher forms."""
    x, y = graph.to_xy(trace["lon"].to_numpy(), trace["lat"].to_numpy())
    c = graph.nearest_edges(np.asarray(x), np.asarray(y), config.search_radius_m, k=config.k)
    pt, ed = np.asarray(c.point), np.asarray(c.edge)
    pairs = []
    starts = np.searchsorted(pt, np.arange(len(x) + 1))
    for i in range(len(x) - 1):
        a, b = ed[starts[i] : starts[i + 1]], ed[starts[i + 1] : starts[i + 2]]
        if len(a) and len(b):
            pairs.append(np.stack(np.meshgrid(a, b, indexing="ij"), -1).reshape(-1, 2))
    return np.concatenate(pairs) if pairs else np.zeros((0, 2), np.int64)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", nargs="+", default=["00000000", "00000018", "00000036", "00000072"])
    ap.add_argument("--delta", type=float, default=1000.0, help="UBODT bound, metres")
    args = ap.parse_args()
    if not KUB.is_dir():
        print(f"skipped: {KUB} not found (the shared Kubička data)", file=sys.stderr)
        return 0
    config = MatchConfig()
    rows = []
    for name in args.tracks:
        g = kubicka_to_graph(KUB / name)
        trace = read_kubicka(KUB / name).trace
        m = Matcher(g, config)
        t0 = time.perf_counter()
        res = m.match(trace)
        match_s = time.perf_counter() - t0
        routing_s = float(res.stats.get("routing_s", np.nan))
        t0 = time.perf_counter()
        keys, vals = build_ubodt(m.lines, args.delta)
        build_s = time.perf_counter() - t0
        pairs = candidate_pairs(g, trace, config)
        n = len(g.edge_u)
        t0 = time.perf_counter()
        q = pairs[:, 0].astype(np.int64) * n + pairs[:, 1]
        pos = np.clip(np.searchsorted(keys, q), 0, max(len(keys) - 1, 0))
        found = keys[pos] == q if len(keys) else np.zeros(len(q), bool)
        _ = np.where(found, vals[pos] if len(vals) else 0.0, np.inf)
        lookup_s = time.perf_counter() - t0
        gain = routing_s - lookup_s
        row = {
            "track": name,
            "edges": n,
            "fixes": len(trace),
            "match_s": match_s,
            "routing_s": routing_s,
            "ubodt_build_s": build_s,
            "entries": int(len(keys)),
            "mb": (keys.nbytes + vals.nbytes) / 2**20,
            "lookup_s": lookup_s,
            "pairs": int(len(q)),
            "found_share": float(found.mean()) if len(q) else 0.0,
            "break_even_traces": build_s / gain if gain > 0 else None,
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = {
        "command": "benchmarks/bench_ubodt.py " + " ".join(sys.argv[1:]),
        "machine": f"{platform.machine()}, Python {platform.python_version()}",
        "delta_m": args.delta,
        "rows": rows,
    }
    (RESULTS / "ubodt.json").write_text(json.dumps(out, indent=1) + "\n")
    md = [
        "# UBODT (FMM's precomputed table) against our bounded searches",
        "",
        f"`.venv/bin/python {out['command']}` on {out['machine']}; delta {args.delta:g} m.",
        "",
        "| track | edges | fixes | match s | routing s | UBODT build s | entries | MB "
        "| lookup s | pairs found | break-even traces |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        be = f"{r['break_even_traces']:.0f}" if r["break_even_traces"] else "never"
        md.append(
            f"| {r['track']} | {r['edges']:,} | {r['fixes']:,} | {r['match_s']:.3f} "
            f"| {r['routing_s']:.3f} | {r['ubodt_build_s']:.2f} | {r['entries']:,} "
            f"| {r['mb']:.1f} | {r['lookup_s']:.4f} | {r['found_share']:.1%} | {be} |"
        )
    md += [
        "",
        "Routing s: the matcher's own time in its bounded searches for the whole trace. "
        "Lookup s: the UBODT's time for every candidate pair of the trace. Break-even: how "
        "many traces on the same graph repay the build.",
    ]
    (RESULTS / "ubodt.md").write_text("\n".join(md) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
