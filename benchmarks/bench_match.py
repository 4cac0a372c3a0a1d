"""Benchmark of the map matcher: accuracy and speed on the shared Kubička tracks, the
same tracks thinned to one fix every 5/10/30 s, memory on a 20,000+ fix trace, the
reliability of `prob` on simulated drives, and leuvenmapmatching on a few tracks for a
like-for-like speed ratio.

Run from the repository root::

    .venv/bin/python benchmarks/bench_match.py            # everything (~2-4 min)
    .venv/bin/python benchmarks/bench_match.py --quick    # 8 tracks, no thinning/sim
    .venv/bin/python benchmarks/bench_match.py --snapshot /tmp/new --compare /tmp/old
        # the matched outputs of simulated drives and Kubička tracks, saved to a folder
        # and compared with an earlier snapshot (identical to 1e-9): a refactor's check

Writes ``benchmarks/results/match.md`` and ``benchmarks/results/match.json``. Timings
are wall-clock seconds of ``Matcher.match`` only (graph building excluded), one process,
one thread; on a shared machine they are noisy, so the figures say so.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data"
KUB = DATA / "kubicka2015-dev"
OUT = ROOT / "benchmarks" / "results"

from mapfeat.graph.kubicka import kubicka_to_graph  # noqa: E402
from mapfeat.match import MatchConfig, Matcher  # noqa: E402
from mapfeat.match.kubicka import read_kubicka, route_correct  # noqa: E402


def _load(name):
    tr = read_kubicka(KUB / name)
    g = kubicka_to_graph(KUB / name)  # the graph package's reader: edge_id = arc id
    return tr, g


def _thin(trace: pd.DataFrame, period_s: float) -> pd.DataFrame:
    t = trace["ts"].astype("int64").to_numpy() / 1e6
    keep = np.zeros(len(t), dtype=bool)
    last = -np.inf
    for i, ti in enumerate(t):
        if ti - last >= period_s - 1e-6:
            keep[i] = True
            last = ti
    keep[-1] = True
    return trace[keep].reset_index(drop=True)


def bench_kubicka(names, config, periods):
    rows = []
    phases = {"candidates_s": 0.0, "routing_s": 0.0, "viterbi_s": 0.0, "output_s": 0.0}
    for name in names:
        tr, g = _load(name)
        matcher = Matcher(g, config)
        row = {"track": name, "fixes": len(tr.trace)}
        try:
            t0 = time.perf_counter()
            c0 = time.process_time()
            res = matcher.match(tr.trace)
            row["cpu_seconds"] = time.process_time() - c0
            row["seconds"] = time.perf_counter() - t0
            row["correct"] = route_correct(tr, res.route["edge_id"].to_numpy())
            row["segments"] = res.stats["segments"]
            row["unmatched"] = res.stats["unmatched"]
            for k in phases:
                phases[k] += res.stats[k]
        except Exception as exc:  # a failure is a result too
            row["error"] = f"{type(exc).__name__}: {exc}"
            row["correct"] = 0.0
        for p in periods:
            thin = _thin(tr.trace, p)
            try:
                r = matcher.match(thin)
                row[f"correct_{p}s"] = route_correct(tr, r.route["edge_id"].to_numpy())
            except Exception as exc:
                row[f"correct_{p}s"] = 0.0
                row[f"error_{p}s"] = f"{type(exc).__name__}: {exc}"
        rows.append(row)
        print(
            f"  {name}: {row['fixes']:6d} fixes  correct {row['correct']:.4f}  "
            + "  ".join(f"{p}s {row[f'correct_{p}s']:.3f}" for p in periods)
            + (f"  {row['fixes'] / row['seconds']:,.0f} pts/s" if "seconds" in row else ""),
            flush=True,
        )
    return pd.DataFrame(rows), phases


def bench_memory(config):
    """Peak traced memory of matching a 20,000+ fix trace (track 00000054, 19,313 fixes,
    followed by the start of 00000084's trace shifted in time is not on the same map, so
    use 54 repeated: the second copy one day later)."""
    tr, g = _load("00000054")
    t2 = tr.trace.copy()
    t2["ts"] = t2["ts"] + pd.Timedelta(days=1)
    big = pd.concat([tr.trace, t2.iloc[:1000]], ignore_index=True)
    matcher = Matcher(g, config)
    tracemalloc.start()
    t0 = time.perf_counter()
    res = matcher.match(big)
    sec = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {
        "fixes": len(big),
        "peak_traced_mb": peak / 2**20,
        "seconds_traced": sec,
        "segments": res.stats["segments"],
    }


#: Simulator seeds of the simulated-drive accuracy (3 drives x 8 min each). One seed is
#: too few: a single stop matched onto the cross road moved one seed's figure by 2 points.
SIM_SEEDS = (7, 11, 13, 17, 19)


def bench_simulated(
    hz_list=(1.0, 10.0), minutes=8.0, config=None, seeds=SIM_SEEDS, can=False, can_lag_s=0.0
):
    """Score the matcher on simulated drives; ``can``: give it each drive's CAN log,
    its clock ``can_lag_s`` late against the GPS's."""
    import tempfile

    from mapfeat.graph import build_graph
    from mapfeat.io import read_can, read_gps
    from mapfeat.match.simeval import (
        NODE_TOL_M,
        projection_floor,
        reliability,
        score_simulated_drive,
    )
    from mapfeat.simulate import SimConfig, simulate

    out = {}
    for hz in hz_list:
        scores = []
        per_seed = {}
        cpu = 0.0  # matching only (no simulating, no scoring)
        for seed in seeds:
            with tempfile.TemporaryDirectory() as tmp:
                cfg = SimConfig(minutes=minutes, drives=3, frames=False, seed=seed, gps_hz=hz)
                simulate(tmp, cfg)
                g = build_graph(Path(tmp) / "town.osm")
                m = Matcher(g, config or MatchConfig())
                seed_scores = []
                for d in sorted(os.listdir(Path(tmp) / "drives")):
                    df, _ = read_gps(Path(tmp) / "drives" / d / "gps.csv")
                    c = read_can(Path(tmp) / "drives" / d / "can.csv")[0] if can else None
                    if c is not None and can_lag_s:
                        lag = pd.Timedelta(seconds=can_lag_s)
                        c = c.assign(ts=pd.to_datetime(c["ts"], utc=True) + lag)
                    c0 = time.process_time()
                    res = m.match(df, c)
                    cpu += time.process_time() - c0
                    sc_d = score_simulated_drive(g, res, tmp, d)
                    sc_d["floor"] = projection_floor(g, tmp, d)
                    seed_scores.append(sc_d)
                ss = pd.concat(seed_scores, ignore_index=True)
                per_seed[seed] = float(ss.loc[ss["true_edge"] >= 0, "correct"].mean())
                scores.append(ss)
        sc = pd.concat(scores, ignore_index=True)
        known = sc[sc["true_edge"] >= 0]
        mk = known[known["matched"]]
        bins = [0, 1, 2, 3, 5, 10, 20, np.inf]
        cut = pd.cut(known["node_dist_m"], bins, include_lowest=True)
        miss = ~known["correct"]
        out[f"{hz:g}Hz"] = {
            "fixes": len(sc),
            "fixes_per_cpu_s": len(sc) / cpu if cpu > 0 else float("nan"),
            "seeds": list(seeds),
            "on_true_edge_per_seed": per_seed,
            "on_true_edge": float(known["correct"].mean()),
            "on_true_edge_tol": float(known["correct_tol"].mean()),
            "along_route_error_m": float(known["s_err_m"].abs().mean()),
            "node_tol_m": NODE_TOL_M,
            "projection_floor": float(known["floor"].mean()),
            "by_node_dist": [
                {
                    "bin": str(b),
                    "fixes": int((cut == b).sum()),
                    "misses": int((miss & (cut == b)).sum()),
                }
                for b in cut.cat.categories
            ],
            "matched": float(sc["matched"].mean()),
            "prob_ge_0.9_share": float((mk["prob"] >= 0.9).mean()),
            "prob_ge_0.9_correct": float(mk["correct"][mk["prob"] >= 0.9].mean()),
            "reliability": reliability(mk["prob"], mk["correct"]).to_dict("records"),
            # the Brier score of prob, and of the constant forecast (the hit rate)
            "brier": float(((mk["prob"] - mk["correct"]) ** 2).mean()),
            "brier_constant": float(mk["correct"].mean() * (1 - mk["correct"].mean())),
        }
        print(
            f"  simulated {hz:g} Hz{' with CAN' if can else ''}: on true edge {out[f'{hz:g}Hz']['on_true_edge']:.4f}"
            f" (within {NODE_TOL_M:g} m {out[f'{hz:g}Hz']['on_true_edge_tol']:.4f})",
            flush=True,
        )
    return out


def bench_leuven(names, max_fixes=200):
    try:
        from leuvenmapmatching.map.inmem import InMemMap
        from leuvenmapmatching.matcher.distance import DistanceMatcher
    except ImportError:
        return {"skipped": "leuvenmapmatching not installed (pip install 'mapfeat[bench]')"}
    import logging

    logging.getLogger("be.kuleuven.cs.dtai.mapmatching").setLevel(logging.ERROR)
    rows = []
    for name in names:
        tr, g = _load(name)
        trace = tr.trace.iloc[:max_fixes]
        lat, lon = trace["lat"].to_numpy(), trace["lon"].to_numpy()
        # crop the map to the trace's box + ~500 m (leuven's in-memory map is brute force)
        pad = 0.005
        nodes = tr.nodes
        inbox = (
            (nodes[:, 0] > lon.min() - pad)
            & (nodes[:, 0] < lon.max() + pad)
            & (nodes[:, 1] > lat.min() - pad)
            & (nodes[:, 1] < lat.max() + pad)
        )
        mp = InMemMap(name, use_latlon=True, use_rtree=False, index_edges=True)
        for i in np.flatnonzero(inbox):
            mp.add_node(int(i), (float(nodes[i, 1]), float(nodes[i, 0])))
        arcs = tr.arcs
        ok = inbox[arcs[:, 0]] & inbox[arcs[:, 1]]
        for a, b in arcs[ok]:
            mp.add_edge(int(a), int(b))
        lm = DistanceMatcher(
            mp,
            max_dist=200,
            max_dist_init=100,
            obs_noise=10,
            obs_noise_ne=20,
            dist_noise=10,
            min_prob_norm=1e-6,
            max_lattice_width=8,
            non_emitting_states=True,
        )
        path = list(zip(lat.tolist(), lon.tolist(), strict=True))
        t0 = time.perf_counter()
        states, last = lm.match(path)
        sec_l = time.perf_counter() - t0
        done = int(last) + 1  # leuven stops where its lattice dies
        ours = Matcher(g, MatchConfig())
        t0 = time.perf_counter()
        ours.match(trace)
        sec_o = time.perf_counter() - t0
        rows.append(
            {
                "track": name,
                "fixes": len(trace),
                "leuven_matched": done,
                "leuven_pts_s": done / sec_l,
                "ours_pts_s": len(trace) / sec_o,
            }
        )
        print(
            f"  leuven {name}: {done}/{len(trace)} fixes, {done / sec_l:,.0f} pts/s "
            f"vs ours {len(trace) / sec_o:,.0f}",
            flush=True,
        )
    df = pd.DataFrame(rows)
    return {"tracks": rows, "ratio_median": float((df["ours_pts_s"] / df["leuven_pts_s"]).median())}


def snapshot(out: Path) -> dict:
    """Match the simulator's seed-7 town (3 drives x 8 min at 1 and 10 Hz; GPS only,
    with the CAN, with the CAN 0.5 s late, without odometry) and the Kubička tracks (1 Hz,
    and the first 8 thinned to every 10th fix); save every result to ``out/res.pkl``."""
    import pickle
    import tempfile

    from mapfeat.graph import build_graph
    from mapfeat.io import read_can, read_gps
    from mapfeat.simulate import SimConfig, simulate

    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        for hz in (1.0, 10.0):
            d = Path(tmp) / f"{hz:g}"
            simulate(str(d), SimConfig(minutes=8.0, drives=3, frames=False, seed=7, gps_hz=hz))
            g = build_graph(d / "town.osm")
            for cname, cfg in (("default", MatchConfig()), ("noodo", MatchConfig(odometry=False))):
                m = Matcher(g, cfg)
                for drv in sorted(os.listdir(d / "drives")):
                    df, _ = read_gps(d / "drives" / drv / "gps.csv")
                    can = read_can(d / "drives" / drv / "can.csv")[0]
                    late = can.assign(
                        ts=pd.to_datetime(can["ts"], utc=True) + pd.Timedelta(seconds=0.5)
                    )
                    for cn, c in (("gps", None), ("can", can), ("canlag", late)):
                        if cname == "noodo" and cn != "gps":
                            continue
                        r = m.match(df, c)
                        stats = {k: v for k, v in r.stats.items() if not k.endswith("_s")}
                        res[f"sim{hz:g}/{drv}/{cname}/{cn}"] = (r.matched, r.route, stats)
    names = sorted(p.name for p in KUB.iterdir() if p.is_dir()) if KUB.is_dir() else []
    for name in names:
        tr, g = _load(name)
        m = Matcher(g, MatchConfig())
        for key, trace in ((f"kub/{name}", tr.trace), (f"kub10/{name}", tr.trace.iloc[::10])):
            if key.startswith("kub10") and name not in names[:8]:
                continue
            r = m.match(trace.reset_index(drop=True))
            stats = {k: v for k, v in r.stats.items() if not k.endswith("_s")}
            res[key] = (r.matched, r.route, stats)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "res.pkl", "wb") as fh:
        pickle.dump(res, fh)
    return res


def compare(res: dict, ref_dir: Path) -> int:
    """Differences between ``res`` and the snapshot in ``ref_dir`` (printed; counted)."""
    import pickle

    with open(ref_dir / "res.pkl", "rb") as fh:
        ref = pickle.load(fh)
    bad = 0
    for k, (m0, r0, s0) in ref.items():
        if k not in res:
            print("missing", k)
            bad += 1
            continue
        m1, r1, s1 = res[k]
        for col in m0.columns:
            a, b = m0[col], m1[col] if col in m1 else None
            if b is None:
                ok = False
            elif a.dtype.kind == "f":
                ok = np.allclose(a.to_numpy(), b.to_numpy(), rtol=0, atol=1e-9, equal_nan=True)
            else:
                ok = a.equals(b)
            if not ok:
                print("differs", k, "matched", col)
                bad += 1
        if not r0.equals(r1):
            print("differs", k, "route")
            bad += 1
        for sk, sv in s0.items():
            if sk in s1 and sv != s1[sk]:
                both_nan = isinstance(sv, float) and np.isnan(sv) and np.isnan(s1[sk])
                if not both_nan and not (isinstance(sv, float) and abs(sv - s1[sk]) < 1e-9):
                    print("differs", k, "stat", sk, sv, s1[sk])
                    bad += 1
    print(f"compared {len(ref)} cases: " + ("identical" if not bad else f"{bad} differences"))
    return bad


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="8 tracks, no thinning or simulator")
    ap.add_argument("--snapshot", metavar="DIR", help="save matched outputs to DIR, nothing else")
    ap.add_argument("--compare", metavar="REF", help="with --snapshot: compare with REF")
    args = ap.parse_args(argv)
    if args.snapshot:
        res = snapshot(Path(args.snapshot))
        return 1 if args.compare and compare(res, Path(args.compare)) else 0
    if not KUB.is_dir():
        print(f"shared data not found at {KUB}", file=sys.stderr)
        return 2
    names = sorted(p.name for p in KUB.iterdir() if p.is_dir())
    periods = () if args.quick else (5, 10, 30)
    if args.quick:
        names = names[:8]
    config = MatchConfig()
    # the compiled HMM loops load once per process (numba import, cached code): counted
    # here, not in the first long track's time (mapfeat.match._kernels)
    from mapfeat.match import _kernels

    c0 = time.process_time()
    kernels_ok = _kernels.load() is not None
    load_s = time.process_time() - c0
    print(f"compiled HMM loops: {'loaded' if kernels_ok else 'unavailable'} in {load_s:.2f} CPU-s")
    print(f"Kubička: {len(names)} tracks", flush=True)
    df, phases = bench_kubicka(names, config, periods)
    ok = df[df["seconds"].notna()] if "seconds" in df else df.iloc[:0]
    total_fixes = int(ok["fixes"].sum())
    total_s = float(ok["seconds"].sum())
    total_cpu = float(ok["cpu_seconds"].sum())
    summary = {
        "tracks": len(df),
        "failures": int(df.get("error", pd.Series(dtype=object)).notna().sum()),
        "mean_correct_1hz": float(df["correct"].mean()),
        "min_correct_1hz": float(df["correct"].min()),
        "tracks_below_0.985": df.loc[df["correct"] < 0.985, "track"].tolist(),
        "points_per_s": total_fixes / total_s if total_s else float("nan"),
        "points_per_cpu_s": total_fixes / total_cpu if total_cpu else float("nan"),
        "median_track_points_per_s": float((ok["fixes"] / ok["seconds"]).median()),
        "seconds": total_s,
        "phase_seconds": phases,
        "compiled_hmm_loops": kernels_ok,
        "compiled_load_cpu_s": load_s,
        "config": config.to_dict(),
    }
    for p in periods:
        summary[f"mean_correct_{p}s"] = float(df[f"correct_{p}s"].mean())
    summary["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    results = {"summary": summary, "tracks": df.to_dict("records")}
    if not args.quick:
        print("memory (20,000+ fixes)", flush=True)
        results["memory"] = bench_memory(config)
        print("simulated drives", flush=True)
        try:
            results["simulated"] = bench_simulated()
            with_can = bench_simulated(can=True)
            results["simulated"].update({f"{k} (with CAN)": v for k, v in with_can.items()})
            # a CAN clock 0.5 s late against the GPS's, with and without its estimate
            for est in (True, False):
                late = bench_simulated(
                    hz_list=(1.0,),
                    can=True,
                    can_lag_s=0.5,
                    config=None if est else MatchConfig(can_offset_max_s=0.0),
                )
                tag = "offset estimated" if est else "offset not estimated"
                results["simulated"].update(
                    {f"{k} (with CAN 0.5 s late, {tag})": v for k, v in late.items()}
                )
            old = bench_simulated(config=MatchConfig(stop_radius_factor=0.0))
            results["simulated"].update({f"{k} (no stop model)": v for k, v in old.items()})
        except Exception as exc:
            results["simulated"] = {"skipped": f"{type(exc).__name__}: {exc}"}
        print("leuvenmapmatching", flush=True)
        results["leuven"] = bench_leuven(["00000018", "00000039", "00000045"])
    results["machine"] = {
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "loadavg": os.getloadavg(),
        "note": "shared 2-core machine with other jobs running: timings are noisy",
    }
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "match.json").write_text(json.dumps(results, indent=1, default=float))
    if isinstance(results.get("simulated"), dict) and "1Hz" in results["simulated"]:
        _plot_reliability(results["simulated"], OUT / "match_reliability.png")
    (OUT / "match.md").write_text(_markdown(results, periods))
    print(_markdown(results, periods))
    return 0


def _plot_reliability(sim: dict, path: Path) -> None:
    """The reliability curve of `prob` on the simulated drives (1 Hz and 10 Hz)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4.5), dpi=100)
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="calibrated")
    for key, colour, ls in (
        ("1Hz", "tab:blue", "-"),
        ("10Hz", "tab:orange", "-"),
        ("1Hz (with CAN)", "tab:blue", ":"),
        ("10Hz (with CAN)", "tab:orange", ":"),
    ):
        rows = [r for r in sim.get(key, {}).get("reliability", []) if r["n"] > 0]
        if not rows:
            continue
        x = [r["mean_prob"] for r in rows]
        y = [r["frac_correct"] for r in rows]
        n = np.array([r["n"] for r in rows], dtype=float)
        ax.plot(x, y, color=colour, lw=1, ls=ls)
        hollow = "CAN" in key  # with CAN: open markers on a dotted line
        ax.scatter(
            x,
            y,
            s=20 + 180 * np.sqrt(n / n.max()),
            facecolors="none" if hollow else colour,
            edgecolors=colour,
            alpha=0.7,
            label=key,
        )
    ax.axvline(0.9, color="0.8", lw=1)
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("prob that the fix is on its matched edge (bin mean)")
    ax.set_ylabel("fraction of fixes on the true edge")
    ax.set_title("Matcher reliability, simulated drives (5 seeds)\nmarker area ~ fixes per bin")
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _markdown(res, periods) -> str:
    s = res["summary"]
    lines = [
        "# Map matcher benchmark",
        "",
        "Command: `.venv/bin/python benchmarks/bench_match.py`. Machine: shared 2-core VM, "
        f"load average {tuple(round(x, 1) for x in res['machine']['loadavg'])} "
        "(possibly other jobs running): timings are noisy, accuracy is exact.",
        "",
        "## Kubička dev tracks (1 Hz)",
        "",
        f"- tracks: {s['tracks']}, failures: {s['failures']}",
        f"- mean correct (Newson–Krumm route mismatch): **{s['mean_correct_1hz']:.4f}**, "
        f"min {s['min_correct_1hz']:.4f}; below 0.985: {', '.join(s['tracks_below_0.985']) or 'none'}",
    ]
    for p in periods:
        lines.append(
            f"- thinned to one fix every {p} s: mean correct {s[f'mean_correct_{p}s']:.4f}"
        )
    ph = s["phase_seconds"]
    lines += [
        f"- speed: **{s['points_per_cpu_s']:,.0f} points per CPU-second** (one core; the "
        f"process's own CPU time), {s['points_per_s']:,.0f} points/s wall-clock on the "
        f"shared machine (median per track {s['median_track_points_per_s']:,.0f}), "
        f"{s['seconds']:.1f} s matching",
        f"- time split: candidates {ph['candidates_s']:.2f} s, routing {ph['routing_s']:.2f} s, "
        f"Viterbi + posteriors {ph['viterbi_s']:.2f} s, output {ph['output_s']:.2f} s",
        "- compiled HMM loops (numba): "
        + (
            f"loaded in {s['compiled_load_cpu_s']:.2f} CPU-s once per process, not counted above"
            if s.get("compiled_hmm_loops")
            else "unavailable: numpy loops"
        ),
        f"- peak RSS of the benchmark process: {s['peak_rss_mb']:.0f} MB",
        "",
        "| track | fixes | correct | " + " | ".join(f"{p} s" for p in periods) + " | points/s |",
        "|---|---|---|" + "---|" * len(periods) + "---|",
    ]
    for r in res["tracks"]:
        pps = r["fixes"] / r["seconds"] if r.get("seconds") else float("nan")
        lines.append(
            f"| {r['track']} | {r['fixes']} | {r['correct']:.4f} | "
            + " | ".join(f"{r[f'correct_{p}s']:.3f}" for p in periods)
            + f" | {pps:,.0f} |"
        )
    if "memory" in res:
        m = res["memory"]
        lines += [
            "",
            "## Memory",
            "",
            f"- {m['fixes']} fixes (track 54 plus 1,000 fixes a day later): peak traced "
            f"(tracemalloc) {m['peak_traced_mb']:.0f} MB, {m['segments']} segments",
        ]
    if "simulated" in res:
        lines += ["", "## Simulated drives (mapfeat.simulate, default noise)", ""]
        for hz, v in res["simulated"].items():
            if not isinstance(v, dict):
                lines.append(f"- {hz}: {v}")
                continue
            lines.append(
                f"- {hz}: {v['fixes']} fixes, on the true edge **{v['on_true_edge']:.4f}** "
                f"(strict), {v['on_true_edge_tol']:.4f} within {v['node_tol_m']:g} m along "
                f"the route; the fixes' own projection onto the true route: "
                f"{v['projection_floor']:.4f}; mean along-route error "
                f"{v.get('along_route_error_m', float('nan')):.2f} m; prob ≥ 0.9 on {v['prob_ge_0.9_share']:.1%} of "
                f"fixes, of which {v['prob_ge_0.9_correct']:.1%} on the true edge; Brier score "
                f"{v.get('brier', float('nan')):.4f} (the hit rate as a constant forecast: "
                f"{v.get('brier_constant', float('nan')):.4f}); "
                f"{v.get('fixes_per_cpu_s', float('nan')):,.0f} fixes matched per CPU-second"
            )
            if "on_true_edge_per_seed" in v:
                lines.append(
                    "  - strict per seed (3 drives x 8 min each): "
                    + ", ".join(f"{k}: {x:.4f}" for k, x in v["on_true_edge_per_seed"].items())
                )
            lines += [
                "",
                "  | true position to the nearest node (m, along the route) | fixes | misses |",
                "  |---|---|---|",
            ]
            for b in v["by_node_dist"]:
                lines.append(f"  | {b['bin']} | {b['fixes']} | {b['misses']} |")
            lines += [
                "",
                "  | prob bin | n | mean prob | fraction correct |",
                "  |---|---|---|---|",
            ]
            for b in v["reliability"]:
                lines.append(
                    f"  | [{b['lo']:.2f}, {b['hi']:.2f}) | {b['n']} | {b['mean_prob']:.3f} | "
                    f"{b['frac_correct']:.3f} |"
                )
            lines.append("")
        if "1Hz" in res["simulated"]:
            lines += [
                "Reliability curve (default, 1 Hz and 10 Hz, GPS only and with CAN): `match_reliability.png`.",
                "",
            ]
    if "leuven" in res:
        lv = res["leuven"]
        lines += [
            "",
            "## leuvenmapmatching, same tracks (first 200 fixes; its in-memory map without rtree: linear search)",
            "",
        ]
        if "skipped" in lv:
            lines.append(f"- skipped: {lv['skipped']}")
        else:
            for r in lv["tracks"]:
                lines.append(
                    f"- {r['track']}: leuven {r['leuven_pts_s']:,.0f} points/s "
                    f"({r['leuven_matched']}/{r['fixes']} fixes before its lattice stopped), "
                    f"mapfeat {r['ours_pts_s']:,.0f} points/s (all fixes)"
                )
            lines.append(f"- median speed ratio mapfeat / leuven: **{lv['ratio_median']:.0f}×**")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
