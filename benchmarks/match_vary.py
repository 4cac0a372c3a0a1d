"""The matcher away from its priors: simulated drives with ``vary_sensors``.

The matcher's priors (GPS white noise 2.5 m, bias 2 m with τ 60 s, steering ratio 15,
wheelbase 2.7 m) are the simulator's defaults, so the simulated accuracy is measured in
distribution. ``SimConfig(vary_sensors=V)`` draws each drive's values within ±V of
them; this script scores the matcher (with each drive's CAN, as ``mapfeat match
--store`` does) on the same seeds with V = 0 and V = ``--vary``.

    .venv/bin/python benchmarks/match_vary.py [--seeds 0 1 2 3 4] [--minutes 8] [--vary 0.5]

Writes ``benchmarks/results/match_vary.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

RESULTS = Path(__file__).resolve().parent / "results"


def score(seeds, minutes: float, vary: float, hz: float) -> pd.DataFrame:
    from mapfeat.graph import build_graph
    from mapfeat.io import read_can, read_gps
    from mapfeat.match import MatchConfig, Matcher
    from mapfeat.match.simeval import score_simulated_drive
    from mapfeat.simulate import SimConfig, simulate

    rows = []
    for seed in seeds:
        with tempfile.TemporaryDirectory() as tmp:
            cfg = SimConfig(
                minutes=minutes,
                drives=3,
                frames=False,
                truth_features=False,
                seed=seed,
                gps_hz=hz,
                vary_sensors=vary,
                progress=False,
            )
            simulate(tmp, cfg)
            g = build_graph(Path(tmp) / "town.osm")
            m = Matcher(g, MatchConfig())
            for d in sorted(os.listdir(Path(tmp) / "drives")):
                gps, _ = read_gps(Path(tmp) / "drives" / d / "gps.csv")
                can = read_can(Path(tmp) / "drives" / d / "can.csv")[0]
                sc = score_simulated_drive(g, m.match(gps, can), tmp, d)
                known = sc[sc["true_edge"] >= 0]
                info = json.loads((Path(tmp) / "truth" / d / "driver.json").read_text())
                rows.append(
                    {
                        "seed": seed,
                        "drive": d,
                        "vary": vary,
                        "fixes": len(known),
                        "on_true_edge": float(known["correct"].mean()),
                        "along_route_error_m": float(known["s_err_m"].abs().mean()),
                        **info.get("sensors", {}),
                    }
                )
    return pd.DataFrame(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--minutes", type=float, default=8.0)
    ap.add_argument("--vary", type=float, default=0.5)
    ap.add_argument("--hz", type=float, default=1.0)
    a = ap.parse_args()
    base = score(a.seeds, a.minutes, 0.0, a.hz)
    var = score(a.seeds, a.minutes, a.vary, a.hz)

    def pooled(df: pd.DataFrame) -> tuple[float, float]:
        w = df["fixes"].to_numpy()
        return (
            float(np.average(df["on_true_edge"], weights=w)),
            float(np.average(df["along_route_error_m"], weights=w)),
        )

    b, v = pooled(base), pooled(var)
    cmd = (
        f".venv/bin/python benchmarks/match_vary.py --seeds {' '.join(map(str, a.seeds))} "
        f"--minutes {a.minutes:g} --vary {a.vary:g} --hz {a.hz:g}"
    )
    lines = [
        "# The matcher away from its priors (simulated drives, with CAN)",
        "",
        f"`{cmd}`",
        "",
        f"{len(a.seeds)} seeds × 3 drives × {a.minutes:g} min at {a.hz:g} Hz. *vary 0*: the "
        f"simulator's defaults, which are the matcher's priors; *vary {a.vary:g}*: each drive "
        f"draws its GPS noise σ, bias σ and τ, steering ratio and wheelbase within ±"
        f"{100 * a.vary:g} % (same routes and drivers).",
        "",
        "| | fixes | on the true edge | mean along-route error (m) |",
        "|---|---|---|---|",
        f"| vary 0 | {int(base['fixes'].sum())} | {b[0]:.4f} | {b[1]:.2f} |",
        f"| vary {a.vary:g} | {int(var['fixes'].sum())} | {v[0]:.4f} | {v[1]:.2f} |",
        "",
        f"Per drive with vary {a.vary:g}:",
        "",
        "| seed | drive | gps σ (m) | bias σ (m) | τ (s) | ratio | wheelbase (m) | on true edge "
        "| vary 0 |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for (_, r), (_, r0) in zip(var.iterrows(), base.iterrows(), strict=True):
        lines.append(
            f"| {r['seed']} | {r['drive']} | {r['gps_sigma_m']:.2f} | {r['gps_bias_sigma_m']:.2f} "
            f"| {r['gps_bias_tau_s']:.0f} | {r['steering_ratio']:.1f} | {r['wheelbase_m']:.2f} "
            f"| {r['on_true_edge']:.4f} | {r0['on_true_edge']:.4f} |"
        )
    text = "\n".join(lines) + "\n"
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "match_vary.md").write_text(text, encoding="utf-8")
    print(text)


if __name__ == "__main__":
    main()
