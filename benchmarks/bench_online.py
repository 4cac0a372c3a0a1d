"""Benchmark of the online (fixed-lag) matcher against the offline one: accuracy against
the lag on Kubička tracks and simulated drives, and the latency of one ``push``.

Run from the repository root::

    .venv/bin/python benchmarks/bench_online.py              # 10 tracks, 3 drives (~3 min)
    .venv/bin/python benchmarks/bench_online.py --tracks 3 --drives 1   # a quick look

Writes ``benchmarks/results/online.md`` and ``benchmarks/results/online.json``.

Scores, per matcher (the offline ``Matcher.match``, and ``OnlineMatcher`` at each lag):

* Kubička: Newson–Krumm route correctness (``route_correct``) of the sequence of
  distinct edges the fixes were matched to (the offline matcher also by its route
  table, which holds the edges driven between fixes too), and the share of fixes on the
  offline matcher's edge;
* simulated drives (``mapfeat.simulate``, 1 Hz): the share of fixes on the true edge
  (``score_simulated_drive``: fixes whose true position is on the known route), and on
  the offline matcher's edge;
* the wall-clock time of each ``push`` (µs; graph loading excluded; the shared machine
  makes them noisy).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
KUB = ROOT.parent / "shared" / "data" / "kubicka2015-dev"
OUT = ROOT / "benchmarks" / "results"

from mapfeat.match import MatchConfig, Matcher, OnlineMatcher  # noqa: E402
from mapfeat.match.observe import to_datetime  # noqa: E402
from mapfeat.match.online import LAGS_S, emitted_frame  # noqa: E402

MAX_FIXES = 3000  # Kubička tracks longer than this are left out (CPU time)
SIM_SEED = 7


def distinct(edges: np.ndarray) -> np.ndarray:
    """The distinct edges of a sequence of matched edges, in order (NULLs left out)."""
    e = edges[edges >= 0]
    return e[np.r_[True, e[1:] != e[:-1]]] if len(e) else e


def edges_of(frame: pd.DataFrame) -> np.ndarray:
    return frame["edge_id"].to_numpy(dtype=np.int64, na_value=-1)


def run_online(graph, trace: pd.DataFrame, lag: float, matcher: Matcher):
    """Push a trace fix by fix (time order); the matched frame and each push's µs
    (wall-clock, and the thread's CPU time)."""
    ts = to_datetime(trace["ts"])
    us = ts.dt.tz_localize(None).to_numpy(dtype="datetime64[us]").view(np.int64)
    order = np.argsort(us, kind="stable")
    sec = us / 1e6
    lat = trace["lat"].to_numpy(np.float64)
    lon = trace["lon"].to_numpy(np.float64)
    acc = trace["accuracy_m"].to_numpy(np.float64) if "accuracy_m" in trace else None
    om = OnlineMatcher(graph, matcher.config, lag_s=lag, matcher=matcher)
    recs, lat_us = [], np.empty((len(order), 2))
    clock, cpu = time.perf_counter_ns, time.thread_time_ns
    for k, i in enumerate(order.tolist()):
        a = None if acc is None else float(acc[i])
        t0, c0 = clock(), cpu()
        out = om.push(float(sec[i]), float(lat[i]), float(lon[i]), accuracy_m=a)
        lat_us[k] = ((clock() - t0) / 1e3, (cpu() - c0) / 1e3)
        recs.extend(out)
    recs.extend(om.flush())
    return emitted_frame(graph, recs, order, ts, len(trace)), lat_us


def bench_kubicka(names, lags):
    from mapfeat.graph.kubicka import kubicka_to_graph
    from mapfeat.match.kubicka import read_kubicka, route_correct

    rows, lat = [], {lag: [] for lag in lags}
    for name in names:
        tr = read_kubicka(KUB / name)
        g = kubicka_to_graph(KUB / name)
        m = Matcher(g, MatchConfig())
        off = m.match(tr.trace)
        e_off = edges_of(off.matched)
        row = {
            "track": name,
            "fixes": len(tr.trace),
            "offline_route": route_correct(tr, off.route["edge_id"].to_numpy()),
            "offline_fix_edges": route_correct(tr, distinct(e_off)),
        }
        for lag in lags:
            frame, us = run_online(g, tr.trace, lag, m)
            e = edges_of(frame)
            row[f"L{lag:g}_route"] = route_correct(tr, distinct(e))
            row[f"L{lag:g}_on_offline"] = float(np.mean(e == e_off))
            lat[lag].append(us)
        rows.append(row)
        print(
            f"  {name}: {row['fixes']:5d} fixes  offline {row['offline_fix_edges']:.4f}  "
            + "  ".join(f"L{lag:g} {row[f'L{lag:g}_route']:.4f}" for lag in lags),
            flush=True,
        )
    return pd.DataFrame(rows), lat


def bench_simulated(drives: int, minutes: float, lags):
    from mapfeat.graph import build_graph
    from mapfeat.io import read_gps
    from mapfeat.match.simeval import score_simulated_drive
    from mapfeat.simulate import SimConfig, simulate

    rows, lat = [], {lag: [] for lag in lags}
    with tempfile.TemporaryDirectory() as tmp:
        cfg = SimConfig(minutes=minutes, drives=drives, frames=False, seed=SIM_SEED, progress=False)
        simulate(tmp, cfg)
        g = build_graph(Path(tmp) / "town.osm")
        m = Matcher(g, MatchConfig())
        for d in sorted(os.listdir(Path(tmp) / "drives")):
            df, _ = read_gps(Path(tmp) / "drives" / d / "gps.csv")
            off = m.match(df)
            sc = score_simulated_drive(g, off, tmp, d)
            known = (sc["true_edge"] >= 0).to_numpy()
            e_off = edges_of(off.matched)
            row = {
                "drive": d,
                "fixes": len(df),
                "known": int(known.sum()),
                "offline_on_true": int(sc["correct"][known].sum()),
            }
            for lag in lags:
                frame, us = run_online(g, df, lag, m)
                s = score_simulated_drive(g, SimpleNamespace(matched=frame), tmp, d)
                row[f"L{lag:g}_on_true"] = int(s["correct"][known].sum())
                row[f"L{lag:g}_on_offline"] = int((edges_of(frame) == e_off).sum())
                lat[lag].append(us)
            rows.append(row)
            print(
                f"  drive {d}: {len(df)} fixes  offline {row['offline_on_true'] / row['known']:.4f}  "
                + "  ".join(
                    f"L{lag:g} {row[f'L{lag:g}_on_true'] / row['known']:.4f}" for lag in lags
                ),
                flush=True,
            )
    return pd.DataFrame(rows), lat


def summary(kub: pd.DataFrame, sim: pd.DataFrame, lat: dict, lags) -> list[dict]:
    out = [
        {
            "matcher": "offline",
            "kubicka_route_correct": float(kub["offline_fix_edges"].mean()),
            "kubicka_route_correct_route_table": float(kub["offline_route"].mean()),
            "kubicka_on_offline_edge": 1.0,
            "sim_on_true_edge": float(sim["offline_on_true"].sum() / sim["known"].sum()),
            "sim_on_offline_edge": 1.0,
        }
    ]
    for lag in lags:
        us = np.concatenate(lat[lag])
        out.append(
            {
                "matcher": f"online L={lag:g} s",
                "lag_s": lag,
                "kubicka_route_correct": float(kub[f"L{lag:g}_route"].mean()),
                "kubicka_on_offline_edge": float(
                    (kub[f"L{lag:g}_on_offline"] * kub["fixes"]).sum() / kub["fixes"].sum()
                ),
                "sim_on_true_edge": float(sim[f"L{lag:g}_on_true"].sum() / sim["known"].sum()),
                "sim_on_offline_edge": float(
                    sim[f"L{lag:g}_on_offline"].sum() / sim["fixes"].sum()
                ),
                "push_p50_us": float(np.percentile(us[:, 0], 50)),
                "push_p99_us": float(np.percentile(us[:, 0], 99)),
                "push_cpu_p50_us": float(np.percentile(us[:, 1], 50)),
                "push_cpu_p99_us": float(np.percentile(us[:, 1], 99)),
                "pushes": int(len(us)),
            }
        )
    return out


def table(rows: list[dict]) -> str:
    lines = [
        "| matcher | Kubička route correct | Kubička fixes on offline edge "
        "| sim fixes on true edge | sim fixes on offline edge | push CPU p50 / p99 (µs) "
        "| push wall p50 / p99 (µs) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        cpu, wall = "–", "–"
        if "push_p50_us" in r:
            cpu = f"{r['push_cpu_p50_us']:,.0f} / {r['push_cpu_p99_us']:,.0f}"
            wall = f"{r['push_p50_us']:,.0f} / {r['push_p99_us']:,.0f}"
        lines.append(
            f"| {r['matcher']} | {r['kubicka_route_correct']:.4f} "
            f"| {r['kubicka_on_offline_edge']:.4f} | {r['sim_on_true_edge']:.4f} "
            f"| {r['sim_on_offline_edge']:.4f} | {cpu} | {wall} |"
        )
    return "\n".join(lines)


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tracks", type=int, default=10, help="Kubička tracks (default 10)")
    ap.add_argument("--drives", type=int, default=3, help="simulated drives (default 3)")
    ap.add_argument("--minutes", type=float, default=5.0, help="minutes per simulated drive")
    args = ap.parse_args(argv)
    if not KUB.is_dir():
        print(f"Kubička data not found at {KUB}", file=sys.stderr)
        return 2
    lags = LAGS_S
    folders = sorted(p.name for p in KUB.iterdir() if (p / f"{p.name}.track").is_file())
    sizes = {n: sum(1 for _ in open(KUB / n / f"{n}.track")) for n in folders}
    names = [n for n, k in sizes.items() if k <= MAX_FIXES][: args.tracks]
    c0 = time.process_time()
    print(f"Kubička: {len(names)} tracks", flush=True)
    kub, lat_k = bench_kubicka(names, lags)
    print(f"simulated: {args.drives} drives x {args.minutes:g} min, 1 Hz", flush=True)
    sim, lat_s = bench_simulated(args.drives, args.minutes, lags)
    lat = {lag: lat_k[lag] + lat_s[lag] for lag in lags}
    rows = summary(kub, sim, lat, lags)
    tab = table(rows)
    print(tab)
    cpu = time.process_time() - c0
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    cmd = "`.venv/bin/python benchmarks/bench_online.py" + (
        " " + " ".join(argv if argv is not None else sys.argv[1:]) + "`"
        if (argv if argv is not None else sys.argv[1:])
        else "`"
    )
    md = [
        "# Online (fixed-lag) matcher benchmark",
        "",
        f"Command: {cmd}. Machine: {platform.machine()}, shared VM, load average "
        f"{tuple(round(v, 1) for v in load) if load else 'n/a'}; {cpu:.0f} CPU-s in all. "
        "Accuracy is exact; latencies are wall-clock and noisy on a shared machine.",
        "",
        f"- Kubička: {len(names)} dev tracks of at most {MAX_FIXES:,} fixes "
        f"({int(kub['fixes'].sum()):,} fixes, 1 Hz): {', '.join(names)}. Route correct: "
        "Newson–Krumm route correctness of the distinct edges the fixes were matched to "
        "(the offline matcher's route table, which adds the edges driven between fixes: "
        f"{rows[0]['kubicka_route_correct_route_table']:.4f}).",
        f"- Simulated: {len(sim)} drives of {args.minutes:g} min at 1 Hz (seed {SIM_SEED}, "
        f"{int(sim['fixes'].sum()):,} fixes, {int(sim['known'].sum()):,} with a known true "
        "edge); on the true edge: strict (the edge whose span holds the true position).",
        "- push latency: every push of both sets, the lag's fixes decided in it included; "
        "CPU: the thread's own CPU time (what the matcher costs); wall: including the "
        "time other processes of the shared machine took the core.",
        "",
        tab,
        "",
        "## Per Kubička track (route correct)",
        "",
        "| track | fixes | offline (route) | offline (fix edges) | "
        + " | ".join(f"L={lag:g}" for lag in lags)
        + " |",
        "|---|---|---|---|" + "---|" * len(lags),
    ]
    for _, r in kub.iterrows():
        md.append(
            f"| {r['track']} | {r['fixes']} | {r['offline_route']:.4f} | "
            f"{r['offline_fix_edges']:.4f} | "
            + " | ".join(f"{r[f'L{lag:g}_route']:.4f}" for lag in lags)
            + " |"
        )
    md += ["", "## Per simulated drive (fixes on the true edge)", ""]
    md.append("| drive | fixes | offline | " + " | ".join(f"L={lag:g}" for lag in lags) + " |")
    md.append("|---|---|---|" + "---|" * len(lags))
    for _, r in sim.iterrows():
        k = r["known"]
        md.append(
            f"| {r['drive']} | {r['fixes']} | {r['offline_on_true'] / k:.4f} | "
            + " | ".join(f"{r[f'L{lag:g}_on_true'] / k:.4f}" for lag in lags)
            + " |"
        )
    OUT.mkdir(parents=True, exist_ok=True)
    write_atomic(OUT / "online.md", "\n".join(md) + "\n")
    payload = {
        "summary": rows,
        "kubicka": kub.to_dict("records"),
        "simulated": sim.to_dict("records"),
        "cpu_seconds": cpu,
        "load_average": load,
    }
    write_atomic(OUT / "online.json", json.dumps(payload, indent=1, default=float) + "\n")
    print(f"wrote {OUT / 'online.md'} and {OUT / 'online.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
