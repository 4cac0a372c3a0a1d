"""Accuracy of match + extract against the simulator's truth features, with the accuracy targets.

    .venv/bin/python benchmarks/extract_accuracy.py [--seeds 2 5] [--drives 4] [--minutes 10]

For each seed: ``simulate`` (noisy 1 Hz GPS with bias, outages and outliers; CAN),
``build_graph`` on the town, ``match_trace`` per drive (with its CAN, as the store job), ``extract_drive`` with CAN, and
``compare_features`` with ``truth/<drive>/features.parquet``. Run for the default
``ExtractConfig`` and for variants (``--variant key=value,...``); a variant that changes a
feature definition (e.g. ``node_pass_m``) re-simulates so that the truth uses the same
definition. Writes ``benchmarks/results/extract_accuracy.md`` and ``.json``. The fixes
come from ``match_trace`` for ``mode=offline`` and from the online matcher at lag 0 for
``mode=causal`` (the default).

    .venv/bin/python benchmarks/extract_accuracy.py --point-in-time [--seeds 2 5] ...

compares the causal (point-in-time) and offline extraction, CAN odometry on and off
(position error against the simulator's true position, feature accuracy): writes
``benchmarks/results/point_in_time.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import functools
import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# Extraction-only parameters: the truth does not depend on them.
_EXTRACT_ONLY = {
    "mode",
    "odometry",
    "gps_sigma_m",
    "odometry_drift",
    "accel_sigma_mps2",
    "gate_m",
    "dead_reckon_max_s",
    "can_smoothing_s",
    "can_max_gap_s",
    "grid_step_s",
    "free_flow",
    "fleet_min_samples",
    "stop_snap_m",
    "stop_gap_m",
}


def _parse(spec: str) -> dict:
    out = {}
    for part in filter(None, spec.split(",")):
        k, v = part.split("=", 1)
        try:
            out[k] = float(v)
        except ValueError:  # mode=offline, odometry=False
            out[k] = {"True": True, "False": False}.get(v, v)
    return out


def _truth_consistent(features: pd.DataFrame, positions: pd.DataFrame) -> pd.Series:
    """Rows whose truth graph distance advances like the true position (±10 % over 1 s).

    The simulator maps its own along-route distance onto the graph edge by edge; where
    that mapping is off, the truth features are computed at the wrong place, and such rows
    say nothing about extraction. (Found: a 1.6x advance on some long rural edges.)
    """
    ts = pd.to_datetime(features["ts"], utc=True)
    pos = positions.assign(ts=pd.to_datetime(positions["ts"], utc=True)).set_index("ts")["s_m"]
    s_true = pos.reindex(ts).to_numpy()
    s_graph = features["s_graph_m"].to_numpy()
    dg = pd.Series(s_graph).diff(10).abs().to_numpy()
    dt = pd.Series(s_true).diff(10).abs().to_numpy()
    bad = np.abs(dg - dt) > 0.1 * dt + 0.3
    # a bad second spoils the rows around it
    bad = pd.Series(bad).rolling(21, center=True, min_periods=1).max().to_numpy() > 0
    return pd.Series(~bad, index=features.index)


def run_seed(
    seed: int, drives: int, minutes: float, cfg, workdir: Path
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Simulated drives of one seed: extracted and truth features (with ``drive_id``)."""
    import mapfeat.extract as E
    from mapfeat.extract import ExtractConfig, extract_drive
    from mapfeat.graph import build_graph
    from mapfeat.io import read_can, read_gps
    from mapfeat.match import match_trace
    from mapfeat.simulate import SimConfig, simulate

    out = workdir / f"sim-{seed}"
    shutil.rmtree(out, ignore_errors=True)
    orig = E.features_along_route
    truth_cfg = ExtractConfig(**{k: v for k, v in cfg.to_dict().items() if k not in _EXTRACT_ONLY})
    # the simulator computes its truth with mapfeat.extract.features_along_route: give it
    # the same feature definition as the extraction being scored
    E.features_along_route = functools.partial(orig, config=truth_cfg)
    try:
        simulate(
            out, SimConfig(seed=seed, minutes=minutes, drives=drives, frames=False, progress=False)
        )
    finally:
        E.features_along_route = orig
    g = build_graph(out / "town.osm")
    preds, truths = [], []
    for d in sorted((out / "drives").iterdir()):
        gps = read_gps(d / "gps.csv").df
        can = read_can(d / "can.csv").df
        res = match_trace(g, gps, can=can)  # as the store job: dead reckoning from CAN
        if cfg.mode == "causal":  # as the store job: the fixes matched again at lag 0
            from mapfeat.extract.causal import causal_matched

            m = causal_matched(g, gps)
        else:
            m = res.matched
        f = extract_drive(g, m, res.route, can, cfg)
        f["drive_id"] = f"{seed}-{d.name}"
        t = pd.read_parquet(out / "truth" / d.name / "features.parquet")
        t["drive_id"] = f"{seed}-{d.name}"
        t["truth_ok"] = _truth_consistent(
            t, pd.read_parquet(out / "truth" / d.name / "positions.parquet")
        )
        preds.append(f)
        truths.append(t)
    return pd.concat(preds, ignore_index=True), pd.concat(truths, ignore_index=True)


#: The four pipelines of ``--point-in-time``: (mode, odometry). CAN off also matches
#: without CAN (the offline matcher's dead reckoning); the online matcher never uses it.
PIT_VARIANTS: tuple[tuple[str, bool], ...] = (
    ("causal", True),
    ("causal", False),
    ("offline", True),
    ("offline", False),
)


def _position_error(g, f: pd.DataFrame, route: pd.DataFrame, pos: pd.DataFrame) -> np.ndarray:
    """Distance (m) from each row's estimated position on the route to the true one."""
    from mapfeat.extract.route import build_route

    err = np.full(len(f), np.nan)
    truth = pos.assign(ts=pd.to_datetime(pos["ts"], utc=True)).set_index("ts")
    tx, ty = g.to_xy(truth["lon"].to_numpy(), truth["lat"].to_numpy())
    xy = pd.DataFrame({"x": tx, "y": ty}, index=truth.index)
    for seg in f["segment"].unique():
        r = route[route["segment"] == seg].sort_values("seq")
        R = build_route(g, g.edge_index(r["edge_id"].to_numpy(np.int64)))
        on = (f["segment"] == seg).to_numpy()
        px, py = R.point_at(f["s_m"].to_numpy()[on])
        t = xy.reindex(pd.DatetimeIndex(f["ts"][on]))
        err[on] = np.hypot(px - t["x"].to_numpy(), py - t["y"].to_numpy())
    return err


def point_in_time(seeds: list[int], drives: int, minutes: float) -> int:
    """Causal vs offline, CAN on vs off: position error against the simulator's truth,
    feature accuracy, and rows changed by cutting the drive; writes point_in_time.md."""
    import time

    from mapfeat.extract import ExtractConfig, extract_drive
    from mapfeat.extract.causal import causal_matched
    from mapfeat.extract.compare import compare_features
    from mapfeat.graph import build_graph
    from mapfeat.io import read_can, read_gps
    from mapfeat.match import match_trace
    from mapfeat.simulate import SimConfig, simulate

    sys.path.insert(0, str(ROOT / "tests"))
    import test_point_in_time as _pit

    rng = np.random.default_rng(7)
    leak = {"causal": [0, 0, 0], "offline": [0, 0, 0]}  # rows compared, identical, missing
    acc = {v: {"err": [], "pred": [], "truth": [], "s": 0.0, "rows_truth": 0} for v in PIT_VARIANTS}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            out = Path(tmp) / f"sim-{seed}"
            simulate(
                out,
                SimConfig(seed=seed, minutes=minutes, drives=drives, frames=False, progress=False),
            )
            g = build_graph(out / "town.osm")
            for d in sorted((out / "drives").iterdir()):
                gps, can = read_gps(d / "gps.csv").df, read_can(d / "can.csv").df
                pos = pd.read_parquet(out / "truth" / d.name / "positions.parquet")
                truth = pd.read_parquet(out / "truth" / d.name / "features.parquet")
                truth["ts"] = pd.to_datetime(truth["ts"], utc=True)
                truth["drive_id"] = f"{seed}-{d.name}"
                t0 = time.process_time()
                online = causal_matched(g, gps)
                t_online = time.process_time() - t0
                offline = {on: match_trace(g, gps, can=can if on else None) for on in (True, False)}
                for mode in ("causal", "offline"):  # the check of tests/test_point_in_time.py
                    c = _pit._compare(g, (d.name, gps, can, offline[True].route), mode, rng)
                    leak[mode] = [x + y for x, y in zip(leak[mode], c, strict=True)]
                for mode, on in PIT_VARIANTS:
                    res = offline[on]
                    m = online if mode == "causal" else res.matched
                    t0 = time.process_time()
                    f = extract_drive(
                        g,
                        m,
                        res.route,
                        can,
                        ExtractConfig(mode=mode, odometry=on, free_flow="geometry"),
                    )
                    a = acc[(mode, on)]
                    a["s"] += time.process_time() - t0 + (t_online if mode == "causal" else 0.0)
                    a["err"].append(_position_error(g, f, res.route, pos))
                    a["pred"].append(f.assign(drive_id=f"{seed}-{d.name}"))
                    a["truth"].append(truth.drop(columns=["s_graph_m"], errors="ignore"))
                    a["rows_truth"] += len(truth)
    rows = {}
    for (mode, on), a in acc.items():
        err = np.concatenate(a["err"])
        err = err[np.isfinite(err)]
        c = compare_features(pd.concat(a["pred"]), pd.concat(a["truth"]))
        name = f"{mode}, CAN {'on' if on else 'off'}"
        rows[name] = {
            "rows": int(sum(len(p) for p in a["pred"])),
            "rows_share": sum(len(p) for p in a["pred"]) / max(a["rows_truth"], 1),
            "pos_median_m": float(np.median(err)),
            "pos_p95_m": float(np.percentile(err, 95)),
            "pos_max_m": float(err.max()),
            "cpu_s": a["s"],
            **{k: c[k] for k in c if k.endswith(("_mae_m", "_mae_deg", "_equal", "_1pm"))},
        }
        print(name, json.dumps(rows[name]), flush=True)
    out = ROOT / "benchmarks" / "results"
    hours = len(seeds) * drives * minutes / 60
    names = list(rows)
    md = [
        "# point-in-time (causal) vs offline extraction, CAN odometry on vs off",
        "",
        f"`.venv/bin/python benchmarks/extract_accuracy.py --point-in-time --seeds "
        f"{' '.join(map(str, seeds))} --drives {drives} --minutes {minutes:g}`",
        "",
        f"{len(seeds)} seeds × {drives} drives × {minutes:g} min = {hours:.1f} h of simulated "
        "driving (noisy 1 Hz GPS, 10 Hz CAN). Causal: the online matcher at lag 0, the forward "
        "filter along the route, dead reckoning after the last fix. Offline: `match_trace` "
        "(with CAN when CAN is on), interpolation between fixes, residual smoothing over ±20 s. "
        "The route (the driven route standing in for the planned route) is the offline "
        "matcher's in every column. Position error: distance from the estimated point on the "
        "route to the simulator's true position (it includes the lane offset from the road "
        "centre line and the matcher's wrong roads). CPU: extraction, plus the online "
        "matcher's for causal (not the offline matcher's).",
        "",
        "| metric | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for k in rows[names[0]]:
        fmt = "{:.0f}" if k == "rows" else "{:.4g}"
        md.append(f"| `{k}` | " + " | ".join(fmt.format(rows[n][k]) for n in names) + " |")
    md += [
        "",
        f"Cut drives ({_pit.CUTS} random cut times c per drive, GPS and CAN after c dropped, "
        "the route known up to the car's position at c; rows at t <= c whose 250 m "
        "look-ahead ends before that position; CAN on): the check of "
        "`tests/test_point_in_time.py`.",
        "",
        "| mode | rows compared | identical | missing in one of the two |",
        "|---|---|---|---|",
        *(
            f"| {m} | {n} | {same} ({same / max(n, 1):.1%}) | {miss} |"
            for m, (n, same, miss) in leak.items()
        ),
        "",
    ]
    doc = {"variants": rows, "cuts": leak}
    (out / "point_in_time.json").write_text(json.dumps(doc, indent=1) + "\n")
    (out / "point_in_time.md").write_text("\n".join(md))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[2, 5])
    ap.add_argument("--drives", type=int, default=4)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument(
        "--variant", action="append", default=[], help="ExtractConfig overrides, key=value,..."
    )
    ap.add_argument(
        "--point-in-time",
        action="store_true",
        help="causal vs offline, CAN on vs off (writes point_in_time.md) instead",
    )
    args = ap.parse_args()
    if args.point_in_time:
        return point_in_time(args.seeds, args.drives, args.minutes)

    from mapfeat.extract import ExtractConfig
    from mapfeat.extract.compare import TARGETS, compare_features

    variants = ["", *args.variant]
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for spec in variants:
            cfg = ExtractConfig(**_parse(spec))
            P, T = [], []
            for seed in args.seeds:
                p, t = run_seed(seed, args.drives, args.minutes, cfg, Path(tmp))
                P.append(p)
                T.append(t)
            pred, truth = pd.concat(P, ignore_index=True), pd.concat(T, ignore_index=True)
            share_ok = float(truth["truth_ok"].mean())
            truth["ts"] = pd.to_datetime(truth["ts"], utc=True)
            k = pred.merge(
                truth[["drive_id", "ts", "edge_id"]], on=["drive_id", "ts"], suffixes=("", "_t")
            )
            on_edge = k[k["edge_id"] == k["edge_id_t"]].drop(columns="edge_id_t")
            base = spec or "default"
            cases = (
                (base, pred, truth),
                (f"{base}, consistent truth", pred, truth[truth["truth_ok"]]),
                (
                    f"{base}, consistent truth, matched edge right",
                    on_edge,
                    truth[truth["truth_ok"]],
                ),
            )
            for name, pp, tt in cases:
                res = compare_features(pp, tt.drop(columns=["truth_ok", "s_graph_m"]))
                res["truth_consistent_share"] = share_ok
                res["matched_edge_right_share"] = float(len(on_edge) / max(len(k), 1))
                results[name] = res
                print(
                    name, json.dumps({k2: v for k2, v in res.items() if k2 != "pass"}), flush=True
                )

    out = ROOT / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "extract_accuracy.json").write_text(json.dumps(results, indent=1) + "\n")
    names = list(results)
    hours = len(args.seeds) * args.drives * args.minutes / 60
    md = [
        "# extract accuracy against the simulator's truth",
        "",
        f"`.venv/bin/python benchmarks/extract_accuracy.py --seeds {' '.join(map(str, args.seeds))} "
        f"--drives {args.drives} --minutes {args.minutes:g}"
        + "".join(f" --variant {v}" for v in args.variant)
        + "`",
        "",
        f"{len(args.seeds)} seeds × {args.drives} drives × {args.minutes:g} min = {hours:.1f} h of "
        "simulated driving; noisy 1 Hz GPS (white 2.5 m + Gauss-Markov bias 2 m / 60 s, outages, "
        "outliers), CAN speed and steering; simulate → build_graph → match_trace (with CAN) → extract_drive (with CAN) → "
        f"compare with `truth/*/features.parquet` ({results[names[0]]['rows']} grid rows).",
        "",
        "| metric | target | " + " | ".join(names) + " |",
        "|---|---|" + "---|" * len(names),
    ]
    for k, (op, bound) in TARGETS.items():
        cells = []
        for n in names:
            v = results[n].get(k, float("nan"))
            cells.append(f"{v:.4g} {'✓' if results[n]['pass'][k] else '✗'}")
        md.append(f"| `{k}` | {op} {bound:g} | " + " | ".join(cells) + " |")
    for k in sorted(results[names[0]]):
        if k.endswith(("_median_m", "_gross")) or k == "our_road_heading_mae_deg":
            md.append(f"| `{k}` | | " + " | ".join(f"{results[n][k]:.4g}" for n in names) + " |")
    md += [
        "",
        f"Consistent truth: the rows where the truth's graph distance advances like the true "
        f"position (±10 % over 1 s; {results[names[0]]['truth_consistent_share']:.1%} of rows). "
        "Elsewhere the simulator's mapping of its distance onto the graph is off (seen: 1.6x on "
        "some long rural edges), so the truth features there are computed at the wrong place.",
        "",
        f"Matched edge right: only the rows whose estimated position is on the truth's edge "
        f"({results[names[0]]['matched_edge_right_share']:.1%} of rows). The rest are map-matching "
        "errors (a wrong turn, a parallel road) and position errors that cross a node (the "
        "estimate on the next edge), so this column is an optimistic bound, not the target.",
        "",
        "`*_gross`: share of rows (truth ≤ 100 m) off by more than 20 m or NULL: the estimated "
        "position is on the other side of a node than the true one (mostly GPS bias while "
        "waiting at a light), so the distance jumps to the next node. These rows dominate the "
        "distance MAE; `node_pass_m` (a node stays current, at distance 0, until the car is "
        "that far past it) removes most of them.",
        "",
    ]
    (out / "extract_accuracy.md").write_text("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
