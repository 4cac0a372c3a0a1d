"""Cross-validated accuracy of the map matcher's tuned parameters on the Kubička tracks.

Every tuned field of :class:`mapfeat.match.MatchConfig` (the ones without a physical or
published value) gets a small grid: a few values one at a time around the default, and
a few joint combinations. Each candidate configuration is scored ONCE on every
development track (1 Hz, and the same traces thinned to one fix every 5 s and 10 s).
Then, for k = 5 folds fixed by ``--seed``, the candidate with the best mean on the four
held-in folds is picked and scored on the held-out fold: the mean of the held-out track
scores is the cross-validated correct fraction, an estimate of what the tuning procedure
gives on tracks it has not seen.

Run from the repository root::

    .venv/bin/python benchmarks/cv_match.py             # the grid (~10-20 min CPU)
    .venv/bin/python benchmarks/cv_match.py --reuse     # reuse the scores already cached
    .venv/bin/python benchmarks/cv_match.py --reuse --vary-seeds 0 1 2 --vary-minutes 4

``--vary-seeds`` also scores simulated drives whose sensors differ from the matcher's
priors (``benchmarks/match_vary.py``: ``SimConfig(vary_sensors=0.5)``) beside the same
drives at the priors, for the out-of-distribution figure.

Writes ``benchmarks/results/cv_match.md`` and ``benchmarks/results/cv_match.json``; the
per-track scores of each candidate are cached in ``benchmarks/results/cv_match.json``
and reused by ``--reuse`` (a candidate whose settings changed is scored again).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
KUB = ROOT.parent / "shared" / "data" / "kubicka2015-dev"
OUT = ROOT / "benchmarks" / "results"

from mapfeat.graph.kubicka import kubicka_to_graph  # noqa: E402
from mapfeat.match import MatchConfig, Matcher  # noqa: E402
from mapfeat.match.kubicka import read_kubicka, route_correct  # noqa: E402

#: Sampling periods scored (s): 1 is the tracks as recorded.
PERIODS = (1, 5, 10)

#: One-at-a-time values of each tuned field (flat names), around its default.
ONE_AT_A_TIME: dict[str, tuple] = {
    "k": (8, 32),
    "sigma_min": (1.0, 3.0),
    "floor_sigma": (0.0, 2.5, 3.5, 4.0),
    "floor_max_dt_s": (6.0, 12.0),
    "beta": (None, 2.0, 5.0, 10.0),
    "route_slack_m": (30.0, 100.0),
    "uturn_penalty_m": (20.0, 40.0, 150.0, 300.0),
    "max_gap_s": (60.0, 120.0, 300.0, 600.0),
    "gap_still_factor": (0.0, 6.0),
    "outlier_skip": (False,),
    "outlier_fix_max_dt_s": (0.0, 6.0),
    "excursion_min_s": (0.0, 30.0, 120.0),
    "excursion_radius_m": (25.0, 100.0),
    "excursion_speed_mps": (1.5, 4.0),
    "stop_radius_factor": (0.0, 1.0, 2.0, 3.0),
    "stop_window_s": (2.0, 5.0),
    "stop_min_fixes": (3, 10),
}

#: Published values, scored for comparison (they are candidates of the CV too).
LITERATURE: dict[str, tuple] = {
    "sigma_z": (4.07,),  # Newson & Krumm; Valhalla's default
    "search_radius_m": (30.0, 100.0),  # Valhalla 50 (its cap 100)
    "route_factor": (3.0, 8.0),  # Valhalla 5
    "thin_factor": (0.0, 1.0, 3.0),  # Newson & Krumm 2 sigma_z
}

#: Joint combinations: pairs of fields that act on the same decision.
JOINT: tuple[dict, ...] = (
    {"floor_sigma": 3.5, "uturn_penalty_m": 150.0},
    {"beta": 5.0, "route_slack_m": 100.0},
    {"floor_sigma": 4.0, "floor_max_dt_s": 12.0},
    {"max_gap_s": 300.0, "gap_still_factor": 6.0},
)

#: Where each field's value comes from (the config docstrings say the same).
SOURCES = """## Where each value comes from

- **Cross-validated here** (tuned on the tracks, now checked out of sample):
  `candidates.k`; `emission.sigma_min`, `floor_sigma`, `floor_max_dt_s`;
  `transition.route_slack_m`, `uturn_penalty_m`; `segments.max_gap_s`,
  `gap_still_factor`; `outliers.outlier_skip`, `outlier_fix_max_dt_s`, `excursion_*`.
- **Published** (also scored as candidates): `candidates.search_radius_m` 50 m and
  `transition.route_factor` 5 (Valhalla Meili), `transition.beta` 3 m (Valhalla; OSRM's
  10 m and the per-trace estimate scored too), `emission.sigma_z` estimated by Newson &
  Krumm's median rule (their fixed 4.07 m scored too), `stops.thin_factor` 2σ_z (Newson &
  Krumm), `candidates.accuracy_factor` 3 (OSRM), `max_radius_m` 200 m (Newson & Krumm,
  Barefoot), `emission.sigma_max` 30 m (the largest noise Newson & Krumm tested),
  `segments.breakage_distance_m` 2 km (Valhalla).
- **Physics**: `transition.max_speed_mps` 55 m/s (198 km/h; OSRM's car bound is
  180 km/h), the trace-speed checks, the CAN leap-second offsets (18 s).
- **Not tested by these 1 Hz tracks**: the stop model (`stops.stop_radius_factor`,
  `stop_window_s`, `stop_min_fixes`: dense traces only), and everything that places fixes
  along the route without changing it (`stops.stop_snap_m`, `stop_gap_m`, `placement.*`,
  `odometry.*`, `can.*`): set on simulated drives, whose truth measures them; the last
  section below shows them away from their priors.
- **Speed only**: `transition.window`. **Reporting only**: `candidates.min_matched_share`.
"""


#: The worst tracks by kind, looked at by hand (default configuration, 1 Hz): what
#: limits each, and whether any candidate of the grid moves it.
HARD_CASES = """## The worst tracks, by kind

Looked at by hand with the default configuration at 1 Hz (d− = true arcs the match
leaves out, d+ = matched arcs not in the truth). No candidate of the grid lifts any of
these tracks by more than 0.022 at 1 Hz; the changes that help one hurt another.

- **The reference route and the fixes disagree** (`00000066`, `00000054`, `00000084`,
  `00000075`). 66: the fixes drive a 734 m dead-end road out and back three times (378
  fixes within 30 m of it, median 8.6 m, no gap), the reference once: d+ 2,903 m, 4.0 %
  of the track. 54: d+ 661 m on arcs 2 m from the fixes, d− 0. 84: the reference drives
  a 224 m dead end out and back (448 m) whose middle no fix comes within 68 m of, while
  the fixes stand 13–14 m off the road before it. 75: the reference ends
  with a 185 m return leg after the last fix, and the map is disconnected where the
  truth crosses (a dead end 10 m from the next arc), which becomes a break. The matcher
  follows the fixes; no setting recovers these.
- **Far-off fixes** (`00000093`, `00000057`, the start of `00000084`). Fixes 25–70 m off
  the road for 10–60 s: in 93 (t 845–869 s) 23–58 m from the true road, beyond the 50 m
  search radius at the worst, so the true road is not a candidate; the match takes a side
  road and then keeps a parallel road 6–8 m from the fixes (the true one: 1–2 m) until
  the two merge, as leaving it costs a detour. In 57 the first
  24 s after a cold start lie 27–68 m off and the match drives a 505 m side loop. A
  100 m radius helps 54 and 84 at 1 Hz (+0.005, +0.007) and costs 57, 75 and 81 when
  thinned (−0.008 to −0.023): a wider net catches wrong roads where no neighbouring fix
  overrules them. A trace with many fixes beyond 50 m of its road is of this kind.
- **Parallel roads under a stay** (`00000015`, `00000033`). 15 stands most of its
  6,600 s between two parallel arcs 12 m apart with the fixes a median 12–13 m from
  each (d− 77 m, d+ 73 m); 33 has a 16-min stay matched onto a spur (d+ 256 m) and ends
  with a 65-min stay between parallel arcs 10 m apart. The fixes do not decide these.
- **Dual carriageways and ramps at speed** (`00000093`). Six `speed` breaks at
  22–31 m/s where no candidate of one step reaches one of the next within the bound: a
  segment ends on the wrong ramp and the arcs between segments are lost. Thinned, `k`
  = 8 and `k` = 32 both lift 93 by 0.09–0.11 where 16 does not: chaotic, not a value
  that generalises.
- **Gaps and U-turns** are not limits here: the tracks with hour-long gaps (`00000078`,
  `00000090`) score 1.000 and 0.995 as several segments; the U-turn tracks other than
  75 and 84 score 0.993–1.000.
"""


def _label(over: dict) -> str:
    if not over:
        return "default"
    return ", ".join(f"{k}={v}" for k, v in over.items())


def candidates() -> list[tuple[str, dict]]:
    """All candidate configurations: (label, flat overrides); the default first."""
    out = [("default", {})]
    for table in (ONE_AT_A_TIME, LITERATURE):
        for name, values in table.items():
            out += [(_label({name: v}), {name: v}) for v in values]
    out += [(_label(j), dict(j)) for j in JOINT]
    return out


def thin(trace: pd.DataFrame, period_s: float) -> pd.DataFrame:
    """Keep a fix at least every ``period_s`` seconds after the last kept one (and the
    last fix)."""
    if period_s <= 1:
        return trace
    t = trace["ts"].astype("int64").to_numpy() / 1e6
    keep = np.zeros(len(t), dtype=bool)
    last = -np.inf
    for i, ti in enumerate(t):
        if ti - last >= period_s - 1e-6:
            keep[i] = True
            last = ti
    keep[-1] = True
    return trace[keep].reset_index(drop=True)


def load_tracks(names):
    """Read every track and build its graph once."""
    out = {}
    for name in names:
        tr = read_kubicka(KUB / name)
        out[name] = (tr, kubicka_to_graph(KUB / name), {p: thin(tr.trace, p) for p in PERIODS})
    return out


def score_candidate(tracks, over: dict) -> dict:
    """Per-track correct fraction of one configuration at every period.

    Returns ``{str(period): {track: score}}`` plus ``errors``; a track that fails scores 0.
    """
    config = MatchConfig(**over)
    scores = {str(p): {} for p in PERIODS}
    errors = {}
    for name, (tr, g, traces) in tracks.items():
        matcher = Matcher(g, config)
        for p in PERIODS:
            try:
                res = matcher.match(traces[p])
                s = route_correct(tr, res.route["edge_id"].to_numpy())
            except Exception as exc:  # a failure is a result too: scored 0
                errors[f"{name}@{p}s"] = f"{type(exc).__name__}: {exc}"
                s = 0.0
            scores[str(p)][name] = float(s)
    return {"scores": scores, "errors": errors}


def folds(names, k: int, seed: int) -> list[list[str]]:
    """``k`` folds of the track names, by a seeded permutation."""
    perm = np.random.default_rng(seed).permutation(len(names))
    return [sorted(names[i] for i in perm[j::k]) for j in range(k)]


#: Selection rules: ``best``, the candidate with the best held-in mean; ``2se``, the same
#: among candidates whose paired held-in gain over the default exceeds twice its standard
#: error (a change must win on more than one or two tracks), else the default.
RULES = ("best", "2se")


def select(matrix: pd.DataFrame, held_in: list[str], rule: str = "best") -> str:
    """The candidate (column) picked on the held-in tracks by ``rule``; ties go to the
    default, then to the earlier column."""
    sub = matrix.loc[held_in]
    m = sub.mean(axis=0)
    cols = list(matrix.columns)
    if rule == "2se":
        gain = sub.sub(sub["default"], axis=0)
        se = gain.std(axis=0, ddof=1) / np.sqrt(len(held_in))
        cols = ["default"] + [c for c in cols if c != "default" and m[c] - m["default"] > 2 * se[c]]
    best = max(m[c] for c in cols)
    tied = [c for c in cols if m[c] >= best - 1e-12]
    return "default" if "default" in tied else tied[0]


def cross_validate(matrix: pd.DataFrame, fold_list, rule: str = "best") -> dict:
    """Per fold: the selected candidate, its held-in and held-out means; overall: the
    mean of the held-out track scores."""
    per_fold = []
    held_out_scores = {}
    for j, out in enumerate(fold_list):
        held_in = [n for f in fold_list if f is not out for n in f]
        pick = select(matrix, held_in, rule)
        per_fold.append(
            {
                "fold": j,
                "held_out_tracks": out,
                "selected": pick,
                "held_in_mean": float(matrix.loc[held_in, pick].mean()),
                "held_out_mean": float(matrix.loc[out, pick].mean()),
                "default_held_in_mean": float(matrix.loc[held_in, "default"].mean()),
                "default_held_out_mean": float(matrix.loc[out, "default"].mean()),
            }
        )
        for n in out:
            held_out_scores[n] = float(matrix.loc[n, pick])
    v = np.array(list(held_out_scores.values()))
    return {
        "folds": per_fold,
        "cv_mean": float(v.mean()),
        # the spread of the tracks: what the mean of another 34 such tracks may differ by
        "cv_se": float(v.std(ddof=1) / np.sqrt(len(v))),
        "held_out_scores": held_out_scores,
    }


def per_field_cv(matrix: pd.DataFrame, labels: dict, fold_list) -> dict:
    """For each field on its own (default + its values): the value each fold picks."""
    out = {}
    for name in (*ONE_AT_A_TIME, *LITERATURE):
        cols = ["default"] + [lab for lab, over in labels.items() if list(over) == [name]]
        res = cross_validate(matrix[cols], fold_list)
        out[name] = {
            "picks": [f["selected"] for f in res["folds"]],
            "cv_mean": res["cv_mean"],
            "best_full_mean": max(cols, key=lambda c: matrix[c].mean()),
        }
    return out


def tags() -> dict:
    with open(KUB / "tracks.csv", newline="") as fh:
        return {r["track"]: r for r in csv.DictReader(fh)}


def _period(p: int) -> str:
    return "1 Hz (as recorded)" if p == 1 else f"thinned to one fix every {p} s"


def report(results: dict, args) -> str:
    lines = [
        "# Cross-validated accuracy of the matcher (Kubička development tracks)",
        "",
        f"Command: `.venv/bin/python benchmarks/cv_match.py --seed {args.seed}` (scores "
        "every candidate once and caches the scores in `cv_match.json`; `--reuse` "
        f"rebuilds this report from them{' and was used for this one' if args.reuse else ''}"
        "). "
        f"{results['n_tracks']} tracks, {len(results['candidates'])} candidate configurations "
        f"(the default, each tuned field one at a time, the published values of the "
        f"literature fields, {len(JOINT)} joint combinations), each scored once per track; "
        f"k = {args.k} folds by seed {args.seed}. Per fold a candidate is picked on the "
        "four held-in folds and scored on the held-out one, by two rules: *best*, the "
        "best held-in mean (ties: the default); *2se*, the same among the candidates "
        "whose paired held-in gain over the default exceeds twice its standard error, "
        "else the default (a change must win on more than one or two tracks). The "
        "cross-validated figure is the mean of the held-out track scores. Score: "
        "Newson–Krumm route correct fraction per track, averaged over tracks.",
        "",
        "The defaults were set by looking at these same tracks, so a fold where the "
        "default is kept is not fully held out: the *2se* figure is an upper estimate, "
        "the *best* figure is what choosing a value on 27 tracks gives on the other 7.",
        "",
        "Folds:",
        "",
    ]
    for j, f in enumerate(results["fold_tracks"]):
        lines.append(f"- fold {j}: {', '.join(f)}")
    lines.append("")
    lines += [
        "| sampling | CV, rule best | CV, rule 2se | default, all tracks | best candidate, "
        "all tracks |",
        "|---|---|---|---|---|",
    ]
    for p in PERIODS:
        cv = results["cv"][str(p)]
        bf = results["best_full"][str(p)]
        lines.append(
            f"| {_period(p)} | **{cv['best']['cv_mean']:.4f}** ± {cv['best']['cv_se']:.4f} | "
            f"**{cv['2se']['cv_mean']:.4f}** ± {cv['2se']['cv_se']:.4f} | "
            f"{results['default_mean'][str(p)]:.4f} | {bf[1]:.4f} ({bf[0]}) |"
        )
    lines += [
        "",
        "± one standard error of the mean over tracks (the tracks differ far more than the "
        "configurations do: another 34 such tracks may well score 0.006 apart).",
        "",
    ]
    for p in PERIODS:
        lines += [f"## {_period(p)}", ""]
        for rule in RULES:
            cv = results["cv"][str(p)][rule]
            lines += [
                f"Rule {rule}: cross-validated mean correct **{cv['cv_mean']:.4f}**.",
                "",
                "| fold | selected | held-in | held-out | default held-in | default held-out |",
                "|---|---|---|---|---|---|",
            ]
            for f in cv["folds"]:
                lines.append(
                    f"| {f['fold']} | {f['selected']} | {f['held_in_mean']:.4f} | "
                    f"{f['held_out_mean']:.4f} | {f['default_held_in_mean']:.4f} | "
                    f"{f['default_held_out_mean']:.4f} |"
                )
            lines.append("")
    lines += [
        SOURCES,
        "## Each field on its own",
        "",
        "Rule *best* over the default and that field's values only: the value each fold "
        "picks (1 Hz; 5 s; 10 s) and the cross-validated mean. A field whose picks are "
        "all *d* has no better value in its grid; one whose values tie everywhere does "
        "not act on these tracks.",
        "",
        "| field | picks 1 Hz | picks 5 s | picks 10 s | CV 1 Hz | CV 5 s | CV 10 s |",
        "|---|---|---|---|---|---|---|",
    ]
    pf = results["per_field"]
    for name in pf["1"]:

        def short(picks, name=name):
            return " ".join("d" if x == "default" else x.split("=", 1)[1] for x in picks)

        lines.append(
            f"| {name} | "
            + " | ".join(short(pf[str(p)][name]["picks"]) for p in PERIODS)
            + " | "
            + " | ".join(f"{pf[str(p)][name]['cv_mean']:.4f}" for p in PERIODS)
            + " |"
        )
    lines += [
        "",
        "(d: the default.)",
        "",
        "## Every candidate (mean over all tracks)",
        "",
        "| candidate | 1 Hz | 5 s | 10 s | errors |",
        "|---|---|---|---|---|",
    ]
    for lab, c in results["candidates"].items():
        means = [np.mean(list(c["scores"][str(p)].values())) for p in PERIODS]
        lines.append(
            f"| {lab} | " + " | ".join(f"{m:.4f}" for m in means) + f" | {len(c['errors'])} |"
        )
    lines += ["", *_vary_lines(results.get("vary")), HARD_CASES]
    t = tags()
    d = results["candidates"]["default"]["scores"]
    lines += [
        "",
        "## Per track (default)",
        "",
        "| track | tags | trace–route median / max (m) | 1 Hz | 5 s | 10 s |",
        "|---|---|---|---|---|---|",
    ]
    for n in sorted(d["1"], key=lambda n: d["1"][n]):
        r = t.get(n, {})
        lines.append(
            f"| {n} | {r.get('tags', '')} | {float(r.get('spatial_mismatch_mad_m', 'nan')):.1f}"
            f" / {float(r.get('spatial_mismatch_max_m', 'nan')):.0f} | "
            + " | ".join(f"{d[str(p)][n]:.4f}" for p in PERIODS)
            + " |"
        )
    return "\n".join(lines) + "\n"


def vary_figures(seeds, minutes: float, vary: float = 0.5) -> dict:
    """On-the-true-edge share (fix-weighted) of simulated drives at the matcher's priors
    and with each drive's sensors drawn within ±``vary`` of them (with CAN)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from match_vary import score

    out = {"seeds": list(seeds), "minutes": minutes, "vary": vary}
    for key, v in (("in_distribution", 0.0), ("out_of_distribution", vary)):
        df = score(seeds, minutes, v, 1.0)
        out[key] = {
            "fixes": int(df["fixes"].sum()),
            "on_true_edge": float(np.average(df["on_true_edge"], weights=df["fixes"])),
            "along_route_error_m": float(
                np.average(df["along_route_error_m"], weights=df["fixes"])
            ),
            "worst_drive": float(df["on_true_edge"].min()),
        }
    return out


def _vary_lines(v: dict | None) -> list[str]:
    if not v:
        return []
    seeds = " ".join(map(str, v["seeds"]))
    lines = [
        "## Simulated drives away from the matcher's priors",
        "",
        f"`.venv/bin/python benchmarks/cv_match.py --reuse --vary-seeds {seeds} "
        f"--vary-minutes {v['minutes']:g}` (the drives of `benchmarks/match_vary.py`): "
        f"{len(v['seeds'])} seeds × 3 drives × {v['minutes']:g} min at 1 Hz, matched with "
        "each drive's CAN. In distribution: the simulator's sensor model is the matcher's "
        f"prior; out of distribution: each drive draws its GPS noise σ, bias σ and τ, "
        f"steering ratio and wheelbase within ±{100 * v['vary']:g} % of it (same routes "
        "and drivers). Score: share of fixes on the true edge.",
        "",
        "| | fixes | on the true edge | worst drive | mean along-route error (m) |",
        "|---|---|---|---|---|",
    ]
    for key, name in (("in_distribution", "in distribution"), ("out_of_distribution", "±50 %")):
        r = v[key]
        lines.append(
            f"| {name} | {r['fixes']} | {r['on_true_edge']:.4f} | {r['worst_drive']:.4f} | "
            f"{r['along_route_error_m']:.2f} |"
        )
    a, b = v["in_distribution"], v["out_of_distribution"]
    lost = (a["on_true_edge"] - b["on_true_edge"]) * b["fixes"]
    lines += [
        "",
        f"The difference is {lost:.0f} fixes of {b['fixes']:,}; a longer run of the same "
        "comparison (more seeds, 8-min drives) is in `match_vary.md`.",
    ]
    return [*lines, ""]


def _write(path: Path, body: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(body, encoding="utf-8")
    os.replace(tmp, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=20150, help="seed of the folds")
    ap.add_argument("--k", type=int, default=5, help="number of folds")
    ap.add_argument("--reuse", action="store_true", help="reuse cached candidate scores")
    ap.add_argument("--vary-seeds", type=int, nargs="*", default=None, help="simulator seeds")
    ap.add_argument("--vary-minutes", type=float, default=4.0, help="minutes per drive")
    args = ap.parse_args(argv)
    if not KUB.is_dir():
        print(f"shared data not found at {KUB}", file=sys.stderr)
        return 2
    names = sorted(p.name for p in KUB.iterdir() if p.is_dir())
    cached, vary = {}, None
    jpath = OUT / "cv_match.json"
    if args.reuse and jpath.is_file():
        old = json.loads(jpath.read_text(encoding="utf-8"))
        cached, vary = old.get("candidates", {}), old.get("vary")
    if args.vary_seeds:
        print(f"simulated drives, seeds {args.vary_seeds}", flush=True)
        vary = vary_figures(args.vary_seeds, args.vary_minutes)
    fold_list = folds(names, args.k, args.seed)
    for j, f in enumerate(fold_list):
        print(f"fold {j}: {' '.join(f)}")
    cands = candidates()
    tracks = None
    results_c = {}
    for i, (lab, over) in enumerate(cands):
        c = cached.get(lab)
        if c is not None and c.get("overrides") == over and set(c["scores"]["1"]) == set(names):
            results_c[lab] = c
            continue
        if tracks is None:
            print(f"reading {len(names)} tracks", flush=True)
            tracks = load_tracks(names)
        t0 = time.process_time()
        c = score_candidate(tracks, over)
        c["overrides"] = over
        c["cpu_s"] = time.process_time() - t0
        results_c[lab] = c
        _write(jpath, json.dumps({"candidates": results_c}))  # a partial run is kept
        means = "  ".join(
            f"{p}s {np.mean(list(c['scores'][str(p)].values())):.4f}" for p in PERIODS
        )
        print(f"[{i + 1}/{len(cands)}] {lab}: {means}  ({c['cpu_s']:.0f} CPU-s)", flush=True)
    labels = {lab: over for lab, over in cands}
    results = {
        "n_tracks": len(names),
        "seed": args.seed,
        "k": args.k,
        "fold_tracks": fold_list,
        "candidates": results_c,
        "cv": {},
        "per_field": {},
        "default_mean": {},
        "best_full": {},
        "vary": vary,
    }
    for p in PERIODS:
        matrix = pd.DataFrame({lab: results_c[lab]["scores"][str(p)] for lab in labels})
        matrix = matrix.loc[names]
        results["cv"][str(p)] = {r: cross_validate(matrix, fold_list, r) for r in RULES}
        results["per_field"][str(p)] = per_field_cv(matrix, labels, fold_list)
        results["default_mean"][str(p)] = float(matrix["default"].mean())
        best = matrix.mean(axis=0).idxmax()
        results["best_full"][str(p)] = (best, float(matrix[best].mean()))
        for rule in RULES:
            cv = results["cv"][str(p)][rule]
            print(
                f"{p} s, rule {rule}: cross-validated mean correct {cv['cv_mean']:.4f} "
                f"(default on all tracks {results['default_mean'][str(p)]:.4f})"
            )
            for f in cv["folds"]:
                print(
                    f"  fold {f['fold']}: selected {f['selected']}; held-in "
                    f"{f['held_in_mean']:.4f}, held-out {f['held_out_mean']:.4f}"
                )
    _write(jpath, json.dumps(results, indent=1))
    _write(OUT / "cv_match.md", report(results, args))
    print(f"wrote {OUT / 'cv_match.md'} and {jpath}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
