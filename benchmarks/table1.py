"""The paper's Table 1 at a size where its differences can be resolved: several seeds.

Simulates a town and drives (``--drives`` × ``--minutes``), runs graph → ingest → match
→ extract, trains the five ``pipelines/model*.toml`` with each of ``--seeds`` training
seeds (the split is the same for all: it is seeded by the config's ``split.seed``), and
evaluates each seed's five runs in one report (baselines, block-bootstrap intervals,
the human's noise-free comfort from the simulator's truth). Then it pools the seeds:
per model the mean and the seed-to-seed spread of every headline metric, and per
stated difference how many seeds' intervals exclude zero on the same side.

    .venv/bin/python benchmarks/table1.py --out /tmp/table1 \\
        [--drives 40] [--minutes 10] [--seeds 0 1 2] [--steps 4000] [--lr 1e-3] \\
        [--device auto] [--smoke]

``--smoke`` is a tiny run (5 drives × 0.6 min, 4 steps) that checks the script end to end.
The full default size is hours of CPU (minutes on a GPU): run it on a machine for it.
Writes ``OUT/seed_<k>/report/`` per seed and ``OUT/table1.md`` (also copied to
``benchmarks/results/table1.md`` unless ``--smoke``).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
HEADLINE = (("S", "A_s"), ("S", "A_v"), ("S", "C_lat"), ("S", "C_lon"), ("S", "H"), ("C", "A_s"))


def _cli(argv: list[str]) -> None:
    from mapfeat.cli import main

    rc = main(argv)
    if rc != 0:
        raise SystemExit(f"table1: `mapfeat {' '.join(argv)}` failed (exit {rc})")


def _log(msg: str) -> None:
    print(f"table1: {msg}", file=sys.stderr, flush=True)


def build_store(out: Path, drives: int, minutes: float, seed: int) -> tuple[Path, Path, Path]:
    """Simulate and process the drives once (reused when ``out/.store-done`` matches)."""
    from mapfeat.simulate import SimConfig, simulate

    sim, graph, store = out / "sim", out / "graph", out / "store"
    key = f"{drives}:{minutes}:{seed}"
    done = out / ".store-done"
    if done.is_file() and done.read_text() == key:
        return sim, graph, store
    for p in (sim, graph, store):
        shutil.rmtree(p, ignore_errors=True)
    t = time.perf_counter()
    cfg = SimConfig(
        seed=seed,
        minutes=minutes,
        drives=drives,
        image_width=64,
        image_height=32,
        truth_features=False,
        progress=False,
    )
    simulate(sim, cfg)
    _cli(["graph", "--osm", str(sim / "town.osm"), "--out", str(graph)])
    _cli(["ingest", "--src", str(sim), "--store", str(store)])
    _cli(["match", "--graph", str(graph), "--store", str(store)])
    _cli(["extract", "--graph", str(graph), "--store", str(store)])
    done.write_text(key)
    _log(f"store of {drives} drives x {minutes:g} min built in {time.perf_counter() - t:.0f} s")
    return sim, graph, store


def train_and_evaluate(out: Path, sim, graph, store, seed: int, overrides: dict) -> Path:
    """The five runs of one training seed and their report."""
    from mapfeat.demo import pipeline_configs
    from mapfeat.evaluate import evaluate
    from mapfeat.train import load_config, train

    runs = []
    for path in pipeline_configs():
        d = out / f"seed_{seed}" / "runs" / path.stem
        cfg = load_config(path, {**overrides, "trainer.seed": seed})
        if not (d / "run.json").is_file():
            shutil.rmtree(d, ignore_errors=True)
            t = time.perf_counter()
            train(store, cfg, d, graph=graph, progress=False)
            _log(f"seed {seed}: trained {path.stem} in {time.perf_counter() - t:.0f} s")
        runs.append(d)
    report = out / f"seed_{seed}" / "report"
    evaluate(store, runs[0], report, compare=tuple(runs[1:]), pid_reference=runs[-1], truth=sim)
    return report


def pool(reports: dict[int, Path]) -> str:
    """Seed-pooled Table 1 (mean ± spread) and the agreement of the stated differences."""
    frames = []
    for seed, rep in reports.items():
        m = pd.read_csv(rep / "metrics.csv", keep_default_na=False)
        m = m[m["value"] != ""].assign(seed=seed)
        m["value"] = pd.to_numeric(m["value"], errors="coerce")
        frames.append(m)
    m = pd.concat(frames, ignore_index=True)
    runs = sorted(
        {r for r in m["run"] if r and " - " not in r and not r.endswith("+PID")},
        key=lambda r: (r.startswith("baseline_"), r),
    )
    lines = [
        "# Table 1 over training seeds",
        "",
        f"Seeds: {', '.join(str(s) for s in reports)}. Mean over seeds, ± the seed-to-seed "
        "standard deviation (ddof 1); the baselines do not depend on the training seed.",
        "",
        "| run | " + " | ".join(f"{s} {k}" for s, k in HEADLINE) + " |",
        "|---" * (len(HEADLINE) + 1) + "|",
    ]
    for r in runs:
        cells = []
        for sub, k in HEADLINE:
            v = m[(m["run"] == r) & (m["subset"] == sub) & (m["metric"] == k)]["value"]
            cells.append(
                f"{v.mean():.2f} ± {v.std(ddof=1):.2f}" if len(v) > 1 else f"{v.mean():.2f}"
            )
        lines.append(f"| `{r}` | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Stated differences (b − a): per seed, whether the 95 % block-bootstrap interval "
        "excludes zero, and on which side.",
        "",
        "| b − a | set | metric | mean difference | seeds b lower | seeds within noise | seeds b higher |",
        "|---|---|---|---|---|---|---|",
    ]
    d = m[m["run"].str.contains(" - ", regex=False)]
    for (pair, sub, metric), g in d[d["metric"].str.startswith("diff_")].groupby(
        ["run", "subset", "metric"], sort=False
    ):
        k = metric.removeprefix("diff_")
        lo = d[(d.run == pair) & (d.subset == sub) & (d.metric == f"ci_lo_{k}")]["value"]
        hi = d[(d.run == pair) & (d.subset == sub) & (d.metric == f"ci_hi_{k}")]["value"]
        lower, higher = int((hi < 0).sum()), int((lo > 0).sum())
        noise = len(lo) - lower - higher
        lines.append(
            f"| {pair} | {sub} | {k} | {g['value'].mean():.2f} | {lower} | {noise} | {higher} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--drives", type=int, default=40)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--sim-seed", type=int, default=0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=4000, help="optimisation steps per run")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--smoke", action="store_true", help="tiny size, checks the script runs")
    a = ap.parse_args()
    if a.smoke:
        a.drives, a.minutes, a.steps, a.seeds = 5, 0.6, 4, a.seeds[:2]
    a.out.mkdir(parents=True, exist_ok=True)
    overrides = {
        "trainer.epochs": 1,
        "trainer.max_steps_per_epoch": a.steps,
        "trainer.lr": a.lr,
        "trainer.device": a.device,
        "trainer.threads": 1 if a.device == "cpu" else 0,
    }
    if a.smoke:
        overrides.update({"trainer.batch_size": 8, "data.max_drivelets": 64})
    sim, graph, store = build_store(a.out, a.drives, a.minutes, a.sim_seed)
    reports = {s: train_and_evaluate(a.out, sim, graph, store, s, overrides) for s in a.seeds}
    text = pool(reports)
    (a.out / "table1.md").write_text(text, encoding="utf-8")
    if not a.smoke:
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / "table1.md").write_text(text, encoding="utf-8")
    print(text)


if __name__ == "__main__":
    main()
