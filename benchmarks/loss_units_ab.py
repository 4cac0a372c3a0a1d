"""A/B of SmoothL1's β on z-scores: models 3 and 4 with β = 1° / 1 km/h vs β = 1 z-unit.

On an existing demo folder (``mapfeat demo --out DEMO``), takes the demo's
``model3_map_features`` and ``model4_comfort`` (the objective as it is: β = 1° / 1 km/h,
i.e. β = 1/std in z-units) and trains both again with the demo's sizes with β = 1 in
z-units (SmoothL1 quadratic for every error under one std), then evaluates the four
together, so the cost in accuracy of the comfort term (model 3 → 4) can be compared
with the paper's (a 5 % larger ``A_s``).

    .venv/bin/python benchmarks/loss_units_ab.py --demo DEMO

Writes ``benchmarks/results/loss_units_ab.md``.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import pandas as pd

RESULTS = Path(__file__).resolve().parent / "results"


def _train(demo: Path, model: str, out: Path, z_beta: bool) -> None:
    import torch

    import mapfeat.train.objective as O
    from mapfeat.demo import DEMO_SIZE, pipeline_configs
    from mapfeat.train import config as tc
    from mapfeat.train import load_config, train

    cfg_path = next(p for p in pipeline_configs() if p.stem == model)
    over = dict(tc.DEMO_OVERRIDES)
    over.update(dict(DEMO_SIZE.train_overrides))
    over.update({"trainer.device": "cpu", "trainer.threads": 1})
    original = O.Objective

    class ZBeta(original):
        def __init__(self, config, norm) -> None:
            super().__init__(config, norm)
            self.beta = torch.ones(2)  # β = 1 in z-units: the objective before the fix

    O.Objective = ZBeta if z_beta else original
    try:
        train(
            demo / "store", load_config(cfg_path, over), out, graph=demo / "graph", progress=False
        )
    finally:
        O.Objective = original


def main() -> None:
    from mapfeat.evaluate import evaluate

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", required=True, type=Path)
    ap.add_argument("--work", type=Path, default=None)
    a = ap.parse_args()
    work = a.work or a.demo / "loss_ab"
    runs = {
        "model3_beta_phys": ("model3_map_features", False),
        "model4_beta_phys": ("model4_comfort", False),
        "model3_beta_z1": ("model3_map_features", True),
        "model4_beta_z1": ("model4_comfort", True),
    }
    for name, (model, z) in runs.items():
        if (work / name / "run.json").is_file():
            continue
        mine = a.demo / "runs" / model
        if not z and (mine / "run.json").is_file():
            # the demo's own run is this run (same code, sizes and one thread)
            shutil.copytree(mine, work / name)
        else:
            _train(a.demo, model, work / name, z)
    rep = work / "report"
    dirs = [work / n for n in runs]
    evaluate(a.demo / "store", dirs[0], rep, compare=tuple(dirs[1:]), truth=a.demo / "sim")
    m = pd.read_csv(rep / "metrics.csv", keep_default_na=False)
    m = m[m["value"] != ""]

    def v(run, sub, k):
        x = m[(m.run == run) & (m.subset == sub) & (m.metric == k)]["value"]
        return float(x.iloc[0]) if len(x) else float("nan")

    names = list(runs)
    lines = [
        "# SmoothL1's β on z-scores: the comfort model's accuracy cost",
        "",
        f"`.venv/bin/python benchmarks/loss_units_ab.py --demo {a.demo}` (the demo's store, "
        "test split and training size; one torch thread).",
        "",
        "| run | S A_s | S A_v | S C_lat | S C_lon | S H | C A_s | A_s vs its model 3 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in names:
        cells = [v(r, "S", k) for k in ("A_s", "A_v", "C_lat", "C_lon", "H")] + [v(r, "C", "A_s")]
        m3 = r.replace("model4", "model3")
        rel = "" if m3 == r else f"{100 * (v(r, 'S', 'A_s') / v(m3, 'S', 'A_s') - 1):+.0f} %"
        lines.append(f"| `{r}` | " + " | ".join(f"{c:.2f}" for c in cells) + f" | {rel} |")
    lines += ["", "Intervals (b − a, 95 %, 10 s blocks) from the report:", ""]
    for key in sorted({r for r in m["run"] if " - " in r}):
        for sub, k in (("S", "A_s"), ("S", "A_v"), ("S", "C_lat"), ("S", "C_lon")):
            lo, hi = v(key, sub, f"ci_lo_{k}"), v(key, sub, f"ci_hi_{k}")
            d = v(key, sub, f"diff_{k}")
            if d == d:
                lines.append(f"- `{key}`, {sub} {k}: {d:+.2f} [{lo:.2f}, {hi:.2f}]")
    text = "\n".join(lines) + "\n"
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "loss_units_ab.md").write_text(text, encoding="utf-8")
    print(text)


if __name__ == "__main__":
    main()
