"""The human comfort reference on simulated drives: logged CAN vs the noise-free commands.

``C`` (docs/evaluate.md) is the mean |second difference| / step² over 0.1 s steps. On the
logged CAN values the sensor noise (0.2 deg steering, 0.1 km/h speed, plus rounding)
dominates it; ``truth/<drive>/controls.parquet`` holds the commands without noise. This
script simulates drives (default: the demo's seed 0, 8 drives x 5 min, no frames) and
prints both, the noise alone (CAN − truth), and the values per step².

    .venv/bin/python benchmarks/comfort_reference.py [--seed 0] [--drives 8] [--minutes 5]

Writes ``benchmarks/results/comfort_reference.md``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from mapfeat.simulate import SimConfig, simulate

STEP_S = 0.1


def _c(x: np.ndarray) -> float:
    return float(np.mean(np.abs(x[:-2] - 2 * x[1:-1] + x[2:])) / STEP_S**2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--drives", type=int, default=8)
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument(
        "--out", default=str(Path(__file__).parent / "results" / "comfort_reference.md")
    )
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        sim = Path(tmp) / "sim"
        cfg = SimConfig(
            seed=args.seed,
            minutes=args.minutes,
            drives=args.drives,
            frames=False,
            truth_features=False,
            progress=False,
        )
        simulate(sim, cfg)
        rows = []
        for d in sorted(p.name for p in (sim / "drives").iterdir()):
            can = pd.read_csv(sim / "drives" / d / "can.csv")
            tru = pd.read_parquet(sim / "truth" / d / "controls.parquet")
            s, v = can["steering_deg"].to_numpy(), can["speed_kmh"].to_numpy()
            ts, tv = tru["steering_deg"].to_numpy(), tru["speed_kmh"].to_numpy()
            rows.append(
                {
                    "drive": d,
                    "C_lat logged": _c(s),
                    "C_lat noise-free": _c(ts),
                    "C_lat noise only": _c(s - ts),
                    "C_lon logged": _c(v),
                    "C_lon noise-free": _c(tv),
                    "C_lon noise only": _c(v - tv),
                    "n": len(s),
                }
            )
    df = pd.DataFrame(rows)
    w = df["n"].to_numpy()
    mean = {c: float(np.average(df[c], weights=w)) for c in df.columns if c.startswith("C_")}
    cols = [c for c in df.columns if c.startswith("C_")]
    lines = [
        "# Human comfort reference on simulated drives",
        "",
        f"`{' '.join(['.venv/bin/python', 'benchmarks/comfort_reference.py', '--seed', str(args.seed), '--drives', str(args.drives), '--minutes', f'{args.minutes:g}'])}`",
        "",
        "C = mean |x[i-1] - 2 x[i] + x[i+1]| / (0.1 s)² over every 10 Hz CAN row of a drive: "
        "C_lat in deg/s² (steering-wheel angle), C_lon in (km/h)/s². *logged*: `can.csv`; "
        "*noise-free*: `truth/<drive>/controls.parquet`; *noise only*: their difference. "
        "Per step² = C × 0.01 s².",
        "",
        "| drive | " + " | ".join(cols) + " |",
        "|---" * (len(cols) + 1) + "|",
    ]
    for _, r in df.iterrows():
        lines.append(f"| {r['drive']} | " + " | ".join(f"{r[c]:.2f}" for c in cols) + " |")
    lines.append(
        "| **all (row-weighted)** | " + " | ".join(f"**{mean[c]:.2f}**" for c in cols) + " |"
    )
    lines.append(
        "| per step², all | " + " | ".join(f"{mean[c] * STEP_S**2:.4f}" for c in cols) + " |"
    )
    lines.append("")
    text = "\n".join(lines)
    Path(args.out).write_text(text, encoding="utf-8")
    print(text)


if __name__ == "__main__":
    main()
