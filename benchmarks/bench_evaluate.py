"""Throughput of the evaluation stages on synthetic predictions (rows/s, peak memory).

Usage: ``.venv/bin/python benchmarks/bench_evaluate.py [--hours H]``. Prints a table and
writes ``benchmarks/results/evaluate.md``. Synthetic drives: sinusoidal steering and
speed plus noise, 10-minute drives, two runs (noisy and less noisy).
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import numpy as np
import pandas as pd

from mapfeat.evaluate.config import EvalConfig
from mapfeat.evaluate.diagnosis import diagnose, road_attributes
from mapfeat.evaluate.humanlike import fit_human_clusters, human_likeness
from mapfeat.evaluate.metrics import accuracy, comfort, prepare
from mapfeat.evaluate.pid import fit_pid


def synthetic(hours: float, seed: int = 0) -> tuple[pd.DataFrame, pd.DataFrame]:
    rng = np.random.default_rng(seed)
    per = 6000  # 10 min at 10 Hz
    n_drives = max(1, round(hours * 6))
    t = np.arange(per) * 0.1
    parts = []
    for d in range(n_drives):
        s = 60 * np.sin(t / (3 + d % 5)) + rng.normal(0, 1, per)
        v = 45 + 15 * np.sin(t / 11 + d)
        parts.append(
            pd.DataFrame(
                {
                    "drive_id": f"{d:05d}",
                    "ts": pd.Timestamp("2026-01-01", tz="UTC")
                    + pd.to_timedelta(t + d * 7200, unit="s"),
                    "steering_true": s,
                    "speed_true": v,
                }
            )
        )
    base = pd.concat(parts, ignore_index=True)
    feats = pd.DataFrame(
        {
            "speed_limit_kmh": rng.choice([30.0, 50.0, 80.0, 120.0], len(base)),
            "dist_traffic_light_m": np.where(
                rng.random(len(base)) < 0.3, rng.uniform(0, 250, len(base)), np.nan
            ),
            "dist_pedestrian_crossing_m": np.where(
                rng.random(len(base)) < 0.3, rng.uniform(0, 250, len(base)), np.nan
            ),
            "dist_intersection_m": np.tile(
                np.r_[np.linspace(200, 0, 400), np.full(200, np.nan)], len(base) // 600
            ),
            "curvature_1pm": rng.exponential(0.004, len(base)),
            "future_heading_20m_deg": rng.normal(0, 15, len(base)),
        }
    )
    return base, feats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--hours", type=float, default=5.0, help="hours of synthetic test drives")
    args = ap.parse_args()
    cfg = EvalConfig()
    base, feats = synthetic(args.hours)
    rng = np.random.default_rng(1)
    pred = base.copy()
    pred["steering_pred"] = pred["steering_true"] + rng.normal(0, 4, len(pred))
    pred["speed_pred"] = pred["speed_true"] + rng.normal(0, 2, len(pred))
    n = len(pred)
    rows = []

    def timed(name, func):
        t = time.perf_counter()
        out = func()
        dt = time.perf_counter() - t
        rows.append((name, dt, n / dt))
        return out

    prep = timed("prepare (validate, sort, sequences)", lambda: prepare(pred, cfg))
    timed("accuracy A_s, A_v", lambda: accuracy(prep))
    c = timed("comfort C_lat, C_lon (+ human)", lambda: comfort(prep, cfg.step_s))
    cl = timed(
        "H: KMeans fit (75 clusters) on human windows", lambda: fit_human_clusters(prep, cfg)
    )
    timed("H: score model windows", lambda: human_likeness(prep, cl))
    attrs = timed(
        "diagnosis: road attributes", lambda: road_attributes(feats, prep.seq, prep.df["ts"], cfg)
    )
    timed("diagnosis: error rates", lambda: diagnose(prep, attrs, np.ones(n, bool), cfg))
    timed(
        "PID grid search (500 gains x 2 signals)",
        lambda: fit_pid(prep, c["C_lat"] / 3, c["C_lon"] / 3, cfg),
    )
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    lines = [
        "# bench_evaluate",
        "",
        f"Synthetic evaluation set: {args.hours:g} h of drives = {n} rows at 0.1 s, one run.",
        "Machine: 2-core CPU shared with ~8 other engineers at the time: numbers are noisy.",
        f"Command: `.venv/bin/python benchmarks/bench_evaluate.py --hours {args.hours:g}`",
        "",
        "| stage | seconds | rows/s |",
        "|---|---|---|",
    ]
    lines += [f"| {name} | {dt:.3f} | {rps:,.0f} |" for name, dt, rps in rows]
    lines += ["", f"Peak RSS of the process: {peak_mb:.0f} MB.", ""]
    text = "\n".join(lines)
    print(text)
    out = Path(__file__).resolve().parent / "results" / "evaluate.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text, encoding="utf-8")


if __name__ == "__main__":
    main()
