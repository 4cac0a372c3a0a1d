"""The paper's Table 1 at a size where its differences can be resolved: several seeds.

Simulates two towns: town A (``--sim-seed``, ``--drives`` × ``--minutes``) for training
(all but one drive, which is validation) and town B (``--sim-seed`` + 1, about 11 km
north, ``--test-drives`` × ``--test-minutes``) for test. Their OSM files are merged into
one (town B's ids shifted), so one graph and one store hold both and the route-map
branch renders every drive from the graph it was matched on. Town B's drive ids are
chosen so that the trainer's hash split holds out exactly town B as test (checked
after every run). Then graph → ingest → match → extract, the five
``pipelines/model*.toml`` with each of ``--seeds`` training seeds, and one report per
seed (baselines, block-bootstrap intervals, the human's noise-free comfort from the
simulator's truth). Finally it pools the seeds: per model the mean and the
seed-to-seed spread of every headline metric, and per stated difference how many
seeds' intervals exclude zero on the same side.

    .venv/bin/python benchmarks/table1.py --out /tmp/table1 \\
        [--drives 8] [--minutes 9] [--test-drives 12] [--test-minutes 5] \\
        [--seeds 0 1 2] [--steps 2000] [--lr 1e-3] [--device auto] [--smoke]

Seeds can run as separate processes on one ``--out`` (``--seeds 0``, ``--seeds 1``, ...,
after the store is built); a last call with all seeds reuses their runs and reports and
pools them. ``--smoke`` is a tiny run that checks the script end to end. Writes
``OUT/seed_<k>/report/`` per seed, ``OUT/scenario_counts.csv`` and ``OUT/table1.md``
(also copied to ``benchmarks/results/table1_pooled.md`` unless ``--smoke``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import shutil
import sys
import time
from pathlib import Path

import numpy as np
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


#: Town B's OSM node and way ids are shifted by this, so the two towns merge into one OSM.
ID_OFFSET = 10_000_000
#: Town B lies this far north of town A (degrees; about 11 km), so no road of one town is
#: near the other's GPS.
TOWN_B_DLAT = 0.1


def _simulate_town(out: Path, seed: int, drives: int, minutes: float, dlat: float) -> Path:
    from mapfeat.simulate import SimConfig, simulate

    cfg = SimConfig(
        seed=seed,
        minutes=minutes,
        drives=drives,
        image_width=64,
        image_height=32,
        origin_lat=SimConfig.origin_lat + dlat,
        truth_features=False,
        progress=False,
    )
    return simulate(out, cfg)


def _shift_osm_ids(text: str, offset: int) -> str:
    """OSM text with every node id, way id and node reference shifted by ``offset``."""

    def shift(m: re.Match) -> str:
        return f'{m.group(1)}"{int(m.group(2)) + offset}"'

    return re.sub(r'(<node id=|<way id=|<nd ref=)"(\d+)"', shift, text)


def _merge_osm(a: Path, b: Path, out: Path) -> None:
    """One OSM of both towns: A's nodes, B's nodes (shifted ids), A's ways, B's ways."""
    ta, tb = a.read_text(encoding="utf-8"), _shift_osm_ids(b.read_text(encoding="utf-8"), ID_OFFSET)

    def parts(t: str) -> tuple[str, str, str]:
        i, j, k = t.index("<node "), t.index("<way "), t.index("</osm>")
        return t[:i], t[i:j], t[j:k]

    (head, na, wa), (_, nb, wb) = parts(ta), parts(tb)
    head = re.sub(r"\s*<bounds[^>]*/>", "", head)  # the two towns' bounds differ; drop them
    tmp = out.with_suffix(".tmp")
    tmp.write_text(head + na + nb + wa + wb + "</osm>\n", encoding="utf-8")
    tmp.replace(out)


def test_drive_names(n_train: int, n_test: int, split_seed: int = 0) -> tuple[list, list]:
    """Drive ids for the two towns that the trainer's hash split sends where they belong.

    The trainer orders drives by ``sha256(f"{split_seed}:{id}")`` and holds out the first
    ``test_fraction`` of them as test. Town B's ids get a suffix that makes their hash
    start with ``0``, town A's a suffix whose hash does not, so with ``test_fraction =
    n_test / (n_train + n_test)`` the test split is exactly town B.
    """

    def name(prefix: str, i: int, want_zero: bool) -> str:
        for k in range(10_000):
            d = f"{prefix}_{i:03d}_{k}"
            h = hashlib.sha256(f"{split_seed}:{d}".encode()).hexdigest()
            if (h[0] == "0") == want_zero:
                return d
        raise RuntimeError("no drive name found")  # pragma: no cover (p = 1/16 per try)

    return (
        [name("towna", i, False) for i in range(n_train)],
        [name("townb", i, True) for i in range(n_test)],
    )


def _merge_sims(sims: list[tuple[Path, list[str]]], out: Path) -> None:
    """``out/drives`` and ``out/truth`` of several simulations, drives renamed."""
    for sub in ("drives", "truth"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    for sim, names in sims:
        for k, new in enumerate(names):
            for sub in ("drives", "truth"):
                shutil.copytree(sim / sub / f"drive_{k:03d}", out / sub / new)


def build_store(
    out: Path, drives: int, minutes: float, test_drives: int, test_minutes: float, seed: int
) -> tuple[Path, Path, Path, list[str]]:
    """Two towns (train: seed ``seed``; test: seed ``seed + 1``), one OSM, one store.

    Reused when ``out/.store-done`` matches. Returns the merged simulation folder (the
    truth of every drive), the graph, the store and the test drive ids.
    """
    sim, graph, store = out / "sim", out / "graph", out / "store"
    a_names, b_names = test_drive_names(drives, test_drives)
    key = f"v2:{drives}:{minutes}:{test_drives}:{test_minutes}:{seed}"
    done = out / ".store-done"
    if done.is_file() and done.read_text() == key:
        return sim, graph, store, b_names
    for p in (sim, graph, store, out / "sim_a", out / "sim_b"):
        shutil.rmtree(p, ignore_errors=True)
    t = time.perf_counter()
    sa = _simulate_town(out / "sim_a", seed, drives, minutes, 0.0)
    sb = _simulate_town(out / "sim_b", seed + 1, test_drives, test_minutes, TOWN_B_DLAT)
    _merge_sims([(sa, a_names), (sb, b_names)], sim)
    _merge_osm(sa / "town.osm", sb / "town.osm", sim / "town.osm")
    _log(f"simulated 2 towns in {time.perf_counter() - t:.0f} s")
    _cli(["graph", "--osm", str(sim / "town.osm"), "--out", str(graph)])
    _cli(["ingest", "--src", str(sim), "--store", str(store)])
    _cli(["match", "--graph", str(graph), "--store", str(store)])
    _cli(["extract", "--graph", str(graph), "--store", str(store)])
    for p in (out / "sim_a", out / "sim_b"):
        shutil.rmtree(p / "drives", ignore_errors=True)  # the frames live in the store now
    done.write_text(key)
    _log(
        f"store of {drives} x {minutes:g} min (town {seed}) + {test_drives} x "
        f"{test_minutes:g} min (town {seed + 1}) built in {time.perf_counter() - t:.0f} s"
    )
    return sim, graph, store, b_names


def train_and_evaluate(
    out: Path, sim, graph, store, seed: int, overrides: dict, test_ids: list[str]
) -> Path:
    """The five runs of one training seed and their report (test split checked = town B)."""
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
        got = json.loads((d / "split.json").read_text())["test"]
        if sorted(got) != sorted(test_ids):
            raise SystemExit(f"table1: {d}: test split {got} is not town B {test_ids}")
        runs.append(d)
    report = out / f"seed_{seed}" / "report"
    done = report / "metrics.csv"
    if done.is_file() and all(
        done.stat().st_mtime > (d / "run.json").stat().st_mtime for d in runs
    ):
        return report  # evaluated after its runs were trained (e.g. by a per-seed process)
    shutil.rmtree(report, ignore_errors=True)
    t = time.perf_counter()
    evaluate(store, runs[0], report, compare=tuple(runs[1:]), pid_reference=runs[-1], truth=sim)
    _log(f"seed {seed}: evaluated in {time.perf_counter() - t:.0f} s")
    return report


def scenario_counts(store: Path, test_ids: list[str], gap_s: float = 1.0) -> pd.DataFrame:
    """Per scenario view: test-drive steps, and events (runs of steps, split at gaps > 1 s)."""
    from mapfeat.store import open_store

    con = open_store(store)
    rows = []
    for sub in ("a", "b", "c"):
        df = con.execute(
            f"SELECT CAST(drive_id AS VARCHAR) AS d, epoch_us(ts) AS us FROM scenario_{sub} "
            "WHERE CAST(drive_id AS VARCHAR) IN (SELECT unnest(?)) ORDER BY d, us",
            [test_ids],
        ).df()
        new = (df["d"] != df["d"].shift()) | (df["us"].diff() > gap_s * 1e6)
        rows.append(
            {
                "scenario": sub.upper(),
                "steps": len(df),
                "events": int(new.sum()),
                "drives": df["d"].nunique(),
            }
        )
    return pd.DataFrame(rows)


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


#: The paper's three patterns and the baseline checks: (label, b, a, subset, metric).
CLAIMS = (
    ("(1) map features, intersections", "model3_map_features", "model1_camera", "C", "A_s"),
    ("(1) route map only", "model2_route_map", "model1_camera", "C", "A_s"),
    ("(1) map features over route map", "model3_map_features", "model2_route_map", "C", "A_s"),
    ("(2) comfort loss", "model4_comfort", "model3_map_features", "S", "C_lat"),
    ("(2) comfort loss", "model4_comfort", "model3_map_features", "S", "C_lon"),
    ("(3) adversarial loss", "model5_human_like", "model4_comfort", "S", "H"),
)
MODELS = (
    "model1_camera",
    "model2_route_map",
    "model3_map_features",
    "model4_comfort",
    "model5_human_like",
)


def _load_predictions(reports: dict[int, Path], runs: tuple[str, ...]) -> pd.DataFrame:
    """Every seed's predictions of ``runs`` on the rows all of them share, sorted."""
    frames = None
    for seed, rep in reports.items():
        for r in runs:
            df = pd.read_parquet(rep / "predictions" / f"{r}.parquet")
            key = ["drive_id", "ts"]
            cols = {c: f"{c}|{seed}|{r}" for c in ("steering_pred", "speed_pred")}
            df = df[key + ["steering_true", "speed_true", *cols]].rename(columns=cols)
            if frames is None:
                frames = df
            else:
                frames = frames.merge(df.drop(columns=["steering_true", "speed_true"]), on=key)
    frames["drive_id"] = frames["drive_id"].astype(str)
    return frames.sort_values(["drive_id", "ts"], ignore_index=True)


def _units(df: pd.DataFrame, metric: str, seed: int, run: str) -> tuple:
    """Per-unit values (rows for A, centre rows of 0.1 s triples for C) and their rows."""
    col = "steering" if metric in ("A_s", "C_lat") else "speed"
    pred = df[f"{col}_pred|{seed}|{run}"].to_numpy(float)
    if metric in ("A_s", "A_v"):
        return np.abs(pred - df[f"{col}_true"].to_numpy(float)), np.arange(len(df))
    us = df["ts"].astype("datetime64[us, UTC]").astype("int64").to_numpy()
    drv = df["drive_id"].to_numpy()
    step = (np.abs(np.diff(us) - 100_000) <= 20_000) & (drv[1:] == drv[:-1])
    centre = np.flatnonzero(step[:-1] & step[1:]) + 1
    d2 = np.abs(pred[centre - 1] - 2 * pred[centre] + pred[centre + 1]) / 0.01
    return d2, centre


def pooled_intervals(reports: dict[int, Path], store: Path) -> pd.DataFrame:
    """Seed-mean differences b − a with 95 % block-bootstrap intervals over the test set.

    Per unit (row or triple) the difference is averaged over the seeds, then 10 s blocks
    of one drive are resampled (2000 times, seed 0) as the report does: the interval is
    the test-set sampling uncertainty of the mean over these seeds (seeds held fixed).
    ``H`` needs the report's clusters, so it is pooled from the reports' own intervals in
    :func:`pool` instead.
    """
    from mapfeat.evaluate.bootstrap import BlockBootstrap
    from mapfeat.evaluate.scenarios import scenario_masks
    from mapfeat.store import open_store

    base = ("baseline_train_mean", "baseline_gbt_map")
    df = _load_predictions(reports, MODELS + base)
    us = df["ts"].astype("datetime64[us, UTC]").astype("int64").to_numpy()
    code = pd.factorize(df["drive_id"])[0].astype(np.int64)
    t0 = pd.Series(us).groupby(code).transform("min").to_numpy()
    k = (us - t0) // 10_000_000
    _, blocks = np.unique(code * (int(k.max()) + 1) + k, return_inverse=True)
    boot = BlockBootstrap(blocks.ravel(), 2000, 0, 0.95)
    masks = {"S": None, **scenario_masks(open_store(store), df[["drive_id", "ts"]])}
    pairs = [(lab, b, a, sub, m) for lab, b, a, sub, m in CLAIMS if m != "H"]
    for m in MODELS:
        for bl in base:
            pairs += [(f"(4) vs {bl}", m, bl, sub, k) for sub, k in (("S", "A_s"), ("S", "A_v"))]
    rows = []
    for label, b, a, sub, metric in pairs:
        seeds = list(reports)
        va = [_units(df, metric, s, a) for s in seeds]
        vb = [_units(df, metric, s, b) for s in seeds]
        rows_ = va[0][1]
        da = np.mean([v for v, _ in va], axis=0)
        db = np.mean([v for v, _ in vb], axis=0)
        iv = boot.difference(da, db, rows_, masks[sub])
        keep = np.ones(len(rows_), bool) if masks[sub] is None else masks[sub][rows_]
        rows.append(
            {
                "claim": label,
                "b": b,
                "a": a,
                "set": sub,
                "metric": metric,
                "a_value": float(da[keep].mean()),
                "b_value": float(db[keep].mean()),
                "diff": iv.diff,
                "ci_lo": iv.lo,
                "ci_hi": iv.hi,
                "units": iv.n_units,
                "blocks": iv.n_blocks,
            }
        )
    return pd.DataFrame(rows)


def _reading(lo: float, hi: float) -> str:
    return "within noise" if lo <= 0 <= hi else ("b lower" if hi < 0 else "b higher")


def pooled_md(iv: pd.DataFrame) -> str:
    """Markdown table of :func:`pooled_intervals`."""
    lines = [
        "| claim | b − a | set | metric | a | b | b − a [95 % CI] | reading |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in iv.itertuples(index=False):
        lines.append(
            f"| {r.claim} | {r.b} − {r.a} | {r.set} | {r.metric} | {r.a_value:.2f} | "
            f"{r.b_value:.2f} | {r.diff:+.2f} [{r.ci_lo:+.2f}, {r.ci_hi:+.2f}] | "
            f"{_reading(r.ci_lo, r.ci_hi)} |"
        )
    return "\n".join(lines) + "\n"


def _md(df: pd.DataFrame) -> str:
    """A markdown table of ``df`` (no optional dependency)."""
    lines = ["| " + " | ".join(map(str, df.columns)) + " |", "|---" * len(df.columns) + "|"]
    lines += ["| " + " | ".join(map(str, r)) + " |" for r in df.itertuples(index=False)]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--drives", type=int, default=8, help="town A drives (train + 1 val)")
    ap.add_argument("--minutes", type=float, default=9.0, help="minutes per town A drive")
    ap.add_argument("--test-drives", type=int, default=12, help="town B drives (test)")
    ap.add_argument("--test-minutes", type=float, default=5.0)
    ap.add_argument("--sim-seed", type=int, default=0, help="town A; town B is this + 1")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=2000, help="optimisation steps per run")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--stride", type=int, default=1, help="steps between training drivelets")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--smoke", action="store_true", help="tiny size, checks the script runs")
    a = ap.parse_args()
    if a.smoke:
        a.drives, a.minutes, a.test_drives, a.test_minutes = 3, 0.6, 2, 0.6
        a.steps, a.seeds = 4, a.seeds[:2]
    a.out.mkdir(parents=True, exist_ok=True)
    n = a.drives + a.test_drives
    overrides = {
        "trainer.epochs": 1,
        "trainer.max_steps_per_epoch": a.steps,
        "trainer.lr": a.lr,
        "trainer.batch_size": a.batch_size,
        "trainer.device": a.device,
        "trainer.threads": 1 if a.device == "cpu" else 0,
        "data.stride": a.stride,
        # the hash split holds out exactly town B as test, and one town A drive as val
        "split.test_fraction": a.test_drives / n,
        "split.val_fraction": 1 / n,
    }
    if a.smoke:
        overrides.update({"trainer.batch_size": 8, "data.max_drivelets": 64})
    sim, graph, store, test_ids = build_store(
        a.out, a.drives, a.minutes, a.test_drives, a.test_minutes, a.sim_seed
    )
    counts = scenario_counts(store, test_ids)
    _log("test-set scenario counts:\n" + counts.to_string(index=False))
    counts.to_csv(a.out / "scenario_counts.csv", index=False)
    reports = {
        s: train_and_evaluate(a.out, sim, graph, store, s, overrides, test_ids) for s in a.seeds
    }
    text = pool(reports)
    if len(reports) > 1:
        iv = pooled_intervals(reports, store)
        iv.to_csv(a.out / "pooled_intervals.csv", index=False)
        text += (
            "\nSeed-mean differences (per unit averaged over the seeds), 95 % 10 s "
            "block-bootstrap intervals over the test set:\n\n" + pooled_md(iv)
        )
    text += (
        f"\nTest set: town {a.sim_seed + 1}, {a.test_drives} drives x {a.test_minutes:g} min; "
        f"training town {a.sim_seed}, {a.drives - 1} drives x {a.minutes:g} min (+1 val).\n\n"
        "Scenario steps and events (runs of steps split at gaps > 1 s) in the test drives:\n\n"
        + _md(counts)
        + "\n"
    )
    (a.out / "table1.md").write_text(text, encoding="utf-8")
    if not a.smoke:
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / "table1_pooled.md").write_text(text, encoding="utf-8")
        if len(reports) > 1:
            shutil.copy(a.out / "pooled_intervals.csv", RESULTS / "table1_pooled_intervals.csv")
    print(text)


if __name__ == "__main__":
    main()
