"""Evaluate one or several runs and write the report (``report.md``, ``metrics.csv``, PNG).

:func:`evaluate_predictions` is the core: it takes prediction tables (one per run) and a
DuckDB connection with the store's views, and writes the report folder atomically (a
temporary folder renamed into place). :func:`evaluate` and :func:`compare_runs` load the
runs through :mod:`mapfeat.train` first.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from mapfeat._outdir import check_output_dir, replace_output_dir
from mapfeat.errors import InputError
from mapfeat.evaluate.baselines import BASELINE_LABELS, Baseline
from mapfeat.evaluate.bootstrap import BlockBootstrap, Interval, block_ids, unit_values
from mapfeat.evaluate.config import DEFAULT_CONFIG, EvalConfig
from mapfeat.evaluate.diagnosis import FEATURE_COLUMNS, diagnose, road_attributes
from mapfeat.evaluate.humanlike import fit_human_clusters, human_likeness
from mapfeat.evaluate.metrics import Prepared, accuracy, comfort, epoch_us, mse_1s, prepare
from mapfeat.evaluate.pid import PIDResult, fit_pid
from mapfeat.evaluate.report import Numbers, markdown_table
from mapfeat.evaluate.scenarios import SCENARIOS, fetch_features, fetch_frames, scenario_masks

__all__ = [
    "FLAGS",
    "RunPredictions",
    "EvalResult",
    "evaluate_predictions",
    "evaluate",
    "compare_runs",
    "load_run_predictions",
]

#: Table-1 columns describing a run: (flag, header).
FLAGS: tuple[tuple[str, str], ...] = (
    ("camera", "Camera"),
    ("route_map", "Route map"),
    ("map_features", "Map features"),
    ("comfort", "Comfort"),
    ("human_like", "Human-like"),
)
SUBSETS = ("S",) + tuple(SCENARIOS)


@dataclass(frozen=True)
class RunPredictions:
    """A run's predictions on its test split and what it was trained with.

    Attributes
    ----------
    name
        Run name (its folder name).
    predictions
        Predictions table (see :mod:`mapfeat.evaluate.metrics`).
    flags
        Branch and loss switches (the keys of :data:`FLAGS`).
    """

    name: str
    predictions: pd.DataFrame
    flags: dict[str, bool] = field(default_factory=dict)


@dataclass(frozen=True)
class EvalResult:
    """What :func:`evaluate_predictions` computed.

    Attributes
    ----------
    out
        The report folder.
    metrics
        Long table ``run, subset, metric, value`` (also ``metrics.csv``).
    diagnosis
        Per run, the diagnosis table.
    pid
        Per smoothed run, the PID search result.
    intervals
        Per stated difference ``(a, b, subset, metric)``, the block-bootstrap interval
        of ``b − a``.
    """

    out: Path
    metrics: pd.DataFrame
    diagnosis: dict[str, pd.DataFrame]
    pid: dict[str, PIDResult]
    intervals: dict[tuple[str, str, str, str], Interval] = field(default_factory=dict)


def _progress(msg: str) -> None:
    print(f"mapfeat evaluate: {msg}", file=sys.stderr, flush=True)


def _common_rows(runs: list[RunPredictions], config: EvalConfig) -> list[Prepared]:
    """Prepare every run on the (drive_id, ts) rows that all runs predict."""
    preps = [prepare(r.predictions, config, name=r.name) for r in runs]
    keys = preps[0].df[["drive_id", "ts"]]
    for p in preps[1:]:
        keys = keys.merge(p.df[["drive_id", "ts"]], on=["drive_id", "ts"], how="inner")
    if len(keys) == 0:
        names = ", ".join(r.name for r in runs)
        raise InputError(f"runs {names}: no (drive_id, ts) row is predicted by every run")
    if all(len(p.df) == len(keys) for p in preps):
        return preps
    out = []
    for r, p in zip(runs, preps, strict=True):
        df = p.df.merge(keys, on=["drive_id", "ts"], how="inner")
        out.append(prepare(df, config, name=r.name))
    return out


def _run_metrics(
    prep: Prepared, clusters, masks: dict[str, np.ndarray], config: EvalConfig
) -> dict:
    res = {}
    for sub in SUBSETS:
        m = masks.get(sub)
        if m is None:
            continue
        d = {}
        d.update(accuracy(prep, m))
        d.update(comfort(prep, config.step_s, m))
        d.update(human_likeness(prep, clusters, m))
        d.update(mse_1s(prep, m))
        res[sub] = d
    return res


def _flag_text(flags: dict[str, bool], key: str) -> str:
    return "✓" if flags.get(key) else ""


def _qualitative(con, preps, runs, sources_idx, config, path) -> bool:
    """Draw the paper's Fig. 5 for the human and the runs ``sources_idx``; False if no moment."""
    from mapfeat.evaluate.figures import GaugeValues, QualitativeMoment, qualitative_figure

    base = preps[0].df
    # the drive with the most rows; moments: largest human |steering|, >= 3 s apart
    drive = base["drive_id"].value_counts().idxmax()
    rows = base.index[base["drive_id"] == drive].to_numpy()
    sub = base.loc[rows]
    us = epoch_us(sub["ts"])
    t_last = us.max() - int(max(config.qual_offsets_s) * 1e6)
    order = np.argsort(-np.abs(sub["steering_true"].to_numpy()), kind="stable")
    chosen: list[int] = []
    for j in order:
        if us[j] > t_last:
            continue
        if all(abs(us[j] - us[c]) >= 3_000_000 for c in chosen):
            chosen.append(int(j))
        if len(chosen) == config.qual_moments:
            break
    if not chosen:
        return False
    chosen.sort()
    t0 = pd.Timestamp(int(us[chosen[0]]) * 1000, tz="UTC")
    t1 = pd.Timestamp(
        int(us[chosen[-1]] + (max(config.qual_offsets_s) + 0.2) * 1e6) * 1000, tz="UTC"
    )
    frames = (
        fetch_frames(con, drive, t0 - pd.Timedelta(seconds=0.2), t1) if con is not None else None
    )
    moments = []
    tables = [p.df.loc[rows] for p in (preps[i] for i in sources_idx)]
    for j in chosen:
        imgs, vals = [], []
        for off in config.qual_offsets_s:
            target = us[j] + int(off * 1e6)
            k = int(np.argmin(np.abs(us - target)))
            img = None
            if frames is not None and len(frames):
                fu = frames["us"].to_numpy(np.int64)
                before = np.flatnonzero(fu <= target + 1000)
                if len(before):
                    img = frames["image"].iloc[int(before[-1])]
            imgs.append(bytes(img) if img is not None else None)
            row = [
                GaugeValues(float(sub["steering_true"].iloc[k]), float(sub["speed_true"].iloc[k]))
            ]
            for t in tables:
                row.append(
                    GaugeValues(float(t["steering_pred"].iloc[k]), float(t["speed_pred"].iloc[k]))
                )
            vals.append(tuple(row))
        moments.append(
            QualitativeMoment(drive, tuple(config.qual_offsets_s), tuple(imgs), tuple(vals))
        )
    names = ("human",) + tuple(runs[i].name for i in sources_idx)
    qualitative_figure(moments, names, path)
    return True


_PRED_COLUMNS = ("steering_pred", "speed_pred", "steering_pred_1s", "speed_pred_1s")
#: Differences with an interval: between runs (set, metric) ...
_RUN_DIFFS = (("S", "A_s"), ("S", "A_v"), ("S", "C_lat"), ("S", "C_lon"), ("S", "H"), ("C", "A_s"))
#: ... and between a run and the map-feature baseline.
_BASELINE_DIFFS = (("S", "A_s"), ("S", "A_v"), ("C", "A_s"))


def _baseline_preps(baselines: list[Baseline], base: Prepared) -> list[Prepared]:
    """Each baseline on exactly the rows (and sequences) of ``base``."""
    truth = base.df.drop(columns=[c for c in _PRED_COLUMNS if c in base.df.columns])
    out = []
    for b in baselines:
        p = b.predictions[["drive_id", "ts", *[c for c in _PRED_COLUMNS if c in b.predictions]]]
        p = p.assign(
            drive_id=p["drive_id"].astype(str),
            ts=pd.to_datetime(p["ts"], utc=True).astype("datetime64[us, UTC]"),
        )
        df = truth.merge(p, on=["drive_id", "ts"], how="left", validate="one_to_one")
        if df[["steering_pred", "speed_pred"]].isna().any().any():
            raise InputError(f"{b.name}: no prediction for some evaluated rows")
        out.append(Prepared(df=df, seq=base.seq))
    return out


def _comparisons(names: list[str], baseline_names: list[str]) -> list[tuple[str, str, str, str]]:
    """The differences the report states: ``(a, b, subset, metric)`` for ``b − a``.

    Each run against the one before it (the paper's table adds one thing per row) and
    against the first run, and each run against the map-feature baseline.
    """
    pairs = [(names[i - 1], names[i]) for i in range(1, len(names))]
    pairs += [(names[0], names[i]) for i in range(2, len(names))]
    out = [(a, b, sub, m) for a, b in pairs for sub, m in _RUN_DIFFS]
    if "baseline_gbt_map" in baseline_names:
        out += [("baseline_gbt_map", n, sub, m) for n in names for sub, m in _BASELINE_DIFFS]
    return out


def _intervals(comparisons, preps_by_name, clusters, masks, base, config):
    """Block-bootstrap interval of each comparison (one set of resamples for all)."""
    boot = BlockBootstrap(
        block_ids(base, config.boot_block_s), config.boot_n, config.boot_seed, config.boot_level
    )
    cache: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}

    def values(name: str, metric: str):
        if (name, metric) not in cache:
            cache[name, metric] = unit_values(preps_by_name[name], metric, config.step_s, clusters)
        return cache[name, metric]

    out: dict[tuple[str, str, str, str], Interval] = {}
    for a, b, sub, metric in comparisons:
        m = masks.get(sub)
        if m is None or not m.any():
            continue
        va, rows = values(a, metric)
        vb, _ = values(b, metric)
        out[a, b, sub, metric] = boot.difference(va, vb, rows, m)
    return out


def _check_out(out: Path) -> None:
    """Refuse to replace anything but an earlier report of ours (or an empty folder)."""
    check_output_dir(out, "evaluate", what="mapfeat report")


def evaluate_predictions(
    runs: list[RunPredictions],
    con,
    out: str | os.PathLike[str],
    *,
    pid_reference: str | None = None,
    config: EvalConfig = DEFAULT_CONFIG,
    store_label: str = "",
    figures: bool = True,
    baselines: list[Baseline] | None = None,
) -> EvalResult:
    """Compute every metric for ``runs`` and write the report folder ``out``.

    Parameters
    ----------
    runs
        The runs; with several, all are evaluated on the rows every run predicts.
    con
        DuckDB connection with the store's views (``features``, ``frames``,
        ``scenario_a|b|c``), or ``None`` for the whole set only (no subsets,
        diagnosis or frames).
    out
        Report folder (replaced atomically).
    pid_reference
        Name of the run whose comfort the PID baseline of every other run must match.
    config
        Evaluation parameters.
    store_label
        How the report names the store.
    figures
        Draw the PNG figures.
    baselines
        Reference predictors (:func:`mapfeat.evaluate.baselines.run_baselines`), scored
        on the same rows and listed under the runs in every table.

    Returns
    -------
    EvalResult
        The metrics, diagnosis tables, PID results and difference intervals.
    """
    if not runs:
        raise InputError("evaluate: no run given")
    names = [r.name for r in runs]
    if len(set(names)) != len(names):
        raise InputError(f"evaluate: run names must differ, got {', '.join(names)}")
    if pid_reference is not None and pid_reference not in names:
        raise InputError(f"--pid-reference {pid_reference}: not among the evaluated runs")
    out = Path(out)
    _check_out(out)
    preps = _common_rows(runs, config)
    base = preps[0]
    keys = base.df[["drive_id", "ts"]]
    masks: dict[str, np.ndarray] = {"S": np.ones(len(keys), bool)}
    attrs = valid = None
    if con is not None:
        _progress("selecting scenario subsets in DuckDB")
        masks.update(scenario_masks(con, keys))
        feats, valid = fetch_features(con, keys, FEATURE_COLUMNS)
        attrs = road_attributes(feats, base.seq, base.df["ts"], config)
    _progress(f"fitting human-likeness clusters on {len(keys)} rows")
    clusters = fit_human_clusters(base, config)

    results: dict[str, dict] = {}
    for r, p in zip(runs, preps, strict=True):
        results[r.name] = _run_metrics(p, clusters, masks, config)
    baselines = list(baselines or [])
    if set(names) & {b.name for b in baselines}:
        raise InputError(f"evaluate: a run is named like a baseline ({', '.join(BASELINE_LABELS)})")
    bpreps = _baseline_preps(baselines, base)
    for b, p in zip(baselines, bpreps, strict=True):
        results[b.name] = _run_metrics(p, clusters, masks, config)
    _progress("block-bootstrap intervals of the stated differences")
    by_name = dict(zip(names + [b.name for b in baselines], preps + bpreps, strict=True))
    comparisons = _comparisons(names, [b.name for b in baselines])
    intervals = _intervals(comparisons, by_name, clusters, masks, base, config)

    pid: dict[str, PIDResult] = {}
    if pid_reference is not None:
        ref = results[pid_reference]["S"]
        for r, p in zip(runs, preps, strict=True):
            if r.name == pid_reference:
                continue
            _progress(f"PID grid search for {r.name}")
            res = fit_pid(p, ref["C_lat"], ref["C_lon"], config)
            pid[r.name] = res
            results[f"{r.name}+PID"] = _run_metrics(
                Prepared(df=res.predictions, seq=p.seq), clusters, masks, config
            )

    diag: dict[str, pd.DataFrame] = {}
    if attrs is not None:
        for r, p in zip(runs, preps, strict=True):
            diag[r.name] = diagnose(p, attrs, valid, config)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        focus = pid_reference or names[-1]
        has_frames = False
        if figures:
            _progress("drawing figures")
            from mapfeat.evaluate.figures import diagnosis_figure

            for name, table in diag.items():
                diagnosis_figure(table, tmp / f"diagnosis_{name}.png", title=name)
            src = (
                [0]
                if len(runs) == 1
                else [0, names.index(focus) if focus != names[0] else len(runs) - 1]
            )
            has_frames = _qualitative(con, preps, runs, src, config, tmp / "qualitative.png")
        nums = Numbers()
        text = _markdown(
            runs,
            results,
            pid,
            diag,
            focus,
            nums,
            config,
            store_label,
            figures,
            has_frames,
            baselines,
            intervals,
        )
        (tmp / "report.md").write_text(text, encoding="utf-8")
        metrics = nums.frame()
        metrics.to_csv(tmp / "metrics.csv", index=False)
        for name, table in diag.items():
            table.to_csv(tmp / f"diagnosis_{name}.csv", index=False)
        (tmp / "predictions").mkdir()
        for r, p in zip(runs, preps, strict=True):
            p.df.to_parquet(tmp / "predictions" / f"{r.name}.parquet", index=False)
        for name, res in pid.items():
            res.predictions.to_parquet(tmp / "predictions" / f"{name}+PID.parquet", index=False)
        for b, p in zip(baselines, bpreps, strict=True):
            p.df.to_parquet(tmp / "predictions" / f"{b.name}.parquet", index=False)
        # the marker lists what is in tmp now: only that is replaced by a later run
        replace_output_dir(tmp, out, "evaluate", what="mapfeat report")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return EvalResult(out=out, metrics=metrics, diagnosis=diag, pid=pid, intervals=intervals)


def _spec(metric: str) -> str:
    """Per-step² values are 100x smaller at 10 Hz: two more decimals."""
    return ".4f" if metric.endswith("_per_step2") else ".2f"


def _comfort_section(listed, results, nums: Numbers, config) -> list[str]:
    """Comfort of every row beside the human's, logged and (when known) noise-free."""
    f = nums.fmt
    r0 = listed[0][0]
    s0 = results[r0]["S"]
    free = "C_lat_human_noise_free" in s0
    lines = [
        "### Comfort beside the human driver",
        "",
        "C_lat in deg/s² (steering-wheel angle), C_lon in (km/h)/s²: the mean absolute second "
        f"difference over {f(config.step_s, '', 'params', 'step_s', 'g')} s steps divided by "
        "the step². The human rows are the same measure on the same triples: *logged* on the "
        "recorded CAN values, whose sensor noise dominates a second difference over one step"
        + (
            "; *noise-free* on the simulator's true commands (`--truth`)."
            if free
            else " (with `--truth SIM` on simulated drives the report adds the noise-free value)."
        )
        + " The per-step² columns are the mean absolute second difference itself (C × step²), "
        "the scale of a raw difference of consecutive predictions.",
        "",
    ]
    keys = ("C_lat", "C_lon", "C_lat_per_step2", "C_lon_per_step2")
    rows = []
    for name, _ in listed:
        s = results[name]["S"]
        rows.append([f"`{name}`"] + [f(s.get(k), name, "S", k, _spec(k)) for k in keys])
    humans = [("human (logged CAN)", "human")] + (
        [("human (noise-free truth)", "human_noise_free")] if free else []
    )
    for label, sfx in humans:
        rows.append(
            [label]
            + [
                f(s0.get(k.replace("C_lat", f"C_lat_{sfx}").replace("C_lon", f"C_lon_{sfx}")),
                  r0, "S", k.replace("C_lat", f"C_lat_{sfx}").replace("C_lon", f"C_lon_{sfx}"),
                  _spec(k))
                for k in keys
            ]
        )  # fmt: skip
    hdr = ["Run", "C_lat", "C_lon", "C_lat per step²", "C_lon per step²"]
    return lines + [markdown_table(hdr, rows), ""]


def _intervals_section(intervals, nums: Numbers, config) -> list[str]:
    """The stated differences with their block-bootstrap intervals."""
    f = nums.fmt
    pct = f(100 * config.boot_level, "", "params", "boot_level_pct", "g")
    lines = [
        f"### Differences with {pct} % intervals",
        "",
        f"Difference b − a of each metric on the same steps; the interval is a block "
        f"bootstrap over the evaluated steps (blocks of "
        f"{f(config.boot_block_s, '', 'params', 'boot_block_s', 'g')} s of one drive, "
        f"{f(config.boot_n, '', 'params', 'boot_n', 'd')} resamples). *within noise*: the "
        "interval contains zero, the data do not tell the two apart.",
        "",
    ]
    rows = []
    for (a, b, sub, metric), iv in intervals.items():
        key = f"{b} - {a}"
        if iv.within_noise:
            reading = "within noise"
        else:
            better = (iv.diff > 0) == (metric == "H")  # A and C: lower is better
            reading = ("b higher" if iv.diff > 0 else "b lower") + (
                " (better)" if better else " (worse)"
            )
        rows.append(
            [f"`{b}` − `{a}`", sub, metric, f(iv.diff, key, sub, f"diff_{metric}")]
            + [
                f"[{f(iv.lo, key, sub, f'ci_lo_{metric}')}, "
                f"{f(iv.hi, key, sub, f'ci_hi_{metric}')}]",
                reading,
            ]
        )
        nums.record(iv.n_blocks, key, sub, f"n_blocks_{metric}")
    hdr = ["b − a", "Set", "Metric", "Difference", "Interval", "Reading"]
    return lines + [markdown_table(hdr, rows), ""]


def _markdown(
    runs,
    results,
    pid,
    diag,
    focus,
    nums: Numbers,
    config,
    store_label,
    figures,
    has_frames,
    baselines=(),
    intervals=None,
) -> str:
    f = nums.fmt
    # every computed number goes to the CSV, printed or not
    for run, subs in results.items():
        for sub, d in subs.items():
            for k, v in d.items():
                nums.record(v, run, sub, k)
    lines = ["# mapfeat evaluation report", ""]
    if store_label:
        nums.rows.append(
            {
                "run": "",
                "subset": "meta",
                "metric": "store",
                "value": float("nan"),
                "display": store_label,
            }
        )
        lines += [f"Store: `{store_label}`", ""]
    first = results[runs[0].name]
    n_drives = runs[0].predictions["drive_id"].astype(str).nunique()
    lines += [
        "Runs: " + ", ".join(f"`{r.name}`" for r in runs) + ".",
        f"Evaluation set: the test split; drives: {f(n_drives, '', 'S', 'n_drives', 'd')}, "
        f"prediction steps: {f(first['S']['n'], '', 'S', 'n', 'd')}"
        + (" (common to every run)." if len(runs) > 1 else "."),
        "Definitions and thresholds: `docs/evaluate.md`; every number below is in `metrics.csv`.",
        "",
        "## Accuracy, comfort and human-likeness",
        "",
        "Layout of the paper's main table. S: the whole evaluation set; A: traffic light or "
        "pedestrian crossing in the city; B: winding road; C: approaching an intersection. "
        "A in deg (steering-wheel angle) and km/h (speed), lower is better; C_lat in deg/s², "
        "C_lon in (km/h)/s², lower is better; H in percent, higher is better. The rows "
        "`baseline_*` are reference predictors scored on the same steps (below the table).",
        "",
    ]
    header = ["Run"] + [h for _, h in FLAGS]
    header += ["S A_s", "S A_v", "S C_lat", "S C_lon", "S H"]
    for sub in SCENARIOS:
        header += [f"{sub} A_s", f"{sub} A_v", f"{sub} H"]
    listed = [(r.name, r.flags) for r in runs] + [(b.name, b.flags) for b in baselines]
    rows = []
    for name, flags in listed:
        res = results[name]
        row = [f"`{name}`"] + [_flag_text(flags, k) for k, _ in FLAGS]
        s = res["S"]
        row += [f(s[k], name, "S", k) for k in ("A_s", "A_v", "C_lat", "C_lon", "H")]
        for sub in SCENARIOS:
            d = res.get(sub)
            row += [f(d[k] if d else None, name, sub, k) for k in ("A_s", "A_v", "H")]
        rows.append(row)
    lines += [markdown_table(header, rows), ""]
    if baselines:
        lines += ["Baselines (not trained with the paper's objective):", ""]
        lines += [f"- `{b.name}`: {BASELINE_LABELS.get(b.name, b.name)}" for b in baselines]
        lines += [""]

    lines += ["### Subset sizes", ""]
    r0 = runs[0].name
    sz = [
        ["prediction steps (every run)"]
        + [f(results[r0][s]["n"], r0, s, "n", "d") if s in results[r0] else "–" for s in SUBSETS]
    ]
    lines += [markdown_table(["", *SUBSETS], sz), ""]

    lines += _comfort_section(listed, results, nums, config)

    if any("MSE_s_1s" in results[r.name]["S"] for r in runs):
        lines += ["### One second ahead (challenge-style mean squared error)", ""]
        rows = []
        for name, _ in listed:
            res = results[name]
            row = [f"`{name}`"]
            for sub in SUBSETS:
                d = res.get(sub, {})
                row += [
                    f(d.get("MSE_s_1s"), name, sub, "MSE_s_1s"),
                    f(d.get("MSE_v_1s"), name, sub, "MSE_v_1s"),
                ]
            rows.append(row)
        hdr = ["Run"] + [f"{s} {m}" for s in SUBSETS for m in ("MSE_s", "MSE_v")]
        lines += [markdown_table(hdr, rows), ""]

    if intervals:
        lines += _intervals_section(intervals, nums, config)

    if pid:
        lines += [
            "## PID baseline",
            "",
            f"Predictions of each run smoothed by a PID loop whose gains (grid search) bring its "
            f"comfort to that of `{focus}` on the whole set; layout of the paper's PID table.",
            "",
        ]
        rows = []
        for name in pid:
            key = f"{name}+PID"
            s = results[key]["S"]
            rows.append(
                [f"`{name}` + PID"]
                + [f(s[k], key, "S", k) for k in ("A_s", "A_v", "C_lat", "C_lon", "H")]
            )
            s = results[name]["S"]
            rows.append(
                [f"`{name}`"]
                + [f(s[k], name, "S", k) for k in ("A_s", "A_v", "C_lat", "C_lon", "H")]
            )
        s = results[focus]["S"]
        rows.append(
            [f"`{focus}` (reference)"]
            + [f(s[k], focus, "S", k) for k in ("A_s", "A_v", "C_lat", "C_lon", "H")]
        )
        lines += [markdown_table(["Method", "A_s", "A_v", "C_lat", "C_lon", "H"], rows), ""]
        rows = []
        for name, res in pid.items():
            key = f"{name}+PID"
            row = [f"`{name}`"]
            for sig, g in (("steering", res.steering), ("speed", res.speed)):
                if g is None:
                    row += ["none"] * 3
                    continue
                row += [
                    f(getattr(g, k), key, "S", f"pid_{sig}_{k}", ".3g") for k in ("kp", "ki", "kd")
                ]
            rows.append(row)
        hdr = [
            "Run",
            "steering Kp",
            "steering Ki",
            "steering Kd",
            "speed Kp",
            "speed Ki",
            "speed Kd",
        ]
        lines += [
            "PID gains chosen (none: the prediction was already as comfortable as the "
            "reference and is left unsmoothed):",
            "",
            markdown_table(hdr, rows),
            "",
        ]

    if diag:
        lines += [
            "## Error diagnosis",
            "",
            f"Relative error rate (percent) per road-attribute subset of `{focus}`: an error "
            f"when steering is off by more than {f(config.steer_err_deg, '', 'params', 'steer_err_deg', 'g')} "
            f"deg or speed by more than {f(config.speed_err_kmh, '', 'params', 'speed_err_kmh', 'g')} km/h; "
            "the rates of one attribute sum to one hundred. Every run's table is in "
            "`diagnosis_<run>.csv`.",
            "",
        ]
        table = diag[focus]
        rows = []
        for _, t in table.iterrows():
            sub = f"{t['attribute']}={t['subset']}"
            rows.append(
                [t["attribute"].replace("_", " "), f"`{t['subset']}`"]
                + [f(t["n"], focus, sub, "n", "d")]
                + [
                    f(t[f"{k}_rel_pct"], focus, sub, f"{k}_rel_pct", ".1f")
                    for k in ("steer", "speed")
                ]
            )
        lines += [
            markdown_table(["Attribute", "Subset", "Rows", "Steering (%)", "Speed (%)"], rows),
            "",
        ]
        for name, t in diag.items():
            for _, row in t.iterrows():
                sub = f"{row['attribute']}={row['subset']}"
                for k in ("steer", "speed", "any"):
                    nums.record(row[f"{k}_rate"], name, sub, f"{k}_rate")
                    nums.record(row[f"{k}_rel_pct"], name, sub, f"{k}_rel_pct")
        if figures:
            lines += [f"![error diagnosis](diagnosis_{focus}.png)", ""]
    if figures and has_frames:
        lines += [
            "## Qualitative examples",
            "",
            "Frames at the moment and one and two seconds later, with steering (left dial, "
            "needle turned by the wheel angle) and speed gauges (right dial): human in blue, "
            "the runs in orange and red.",
            "",
            "![qualitative examples](qualitative.png)",
            "",
        ]
    return "\n".join(lines)


# --------------------------------------------------------------------------- runs


def _flags_of(cfg) -> dict[str, bool]:
    """Table-1 switches of a :class:`mapfeat.train.TrainConfig`."""
    m, o = getattr(cfg, "model", None), getattr(cfg, "objective", None)
    return {
        "camera": bool(getattr(m, "camera", False)),
        "route_map": bool(getattr(m, "route_map", False)),
        "map_features": bool(getattr(m, "map_features", False)),
        "comfort": bool(getattr(o, "comfort", False)),
        "human_like": bool(getattr(o, "human_like", False)),
    }


def load_run_predictions(
    store: str | os.PathLike[str], run_dir: str | os.PathLike[str]
) -> RunPredictions:
    """Load a trained run and predict its recorded test split.

    Parameters
    ----------
    store
        Feature store root.
    run_dir
        Run folder written by ``mapfeat train``.

    Returns
    -------
    RunPredictions
        The run's predictions and flags.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: run folder not found")
    from mapfeat import train as T

    model, cfg, _split, _norm = T.load_run(run_dir)
    pred = T.predict(model, store)
    if len(pred) == 0:
        raise InputError(f"{run_dir}: the run predicts no row on its test split")
    return RunPredictions(name=run_dir.name, predictions=pred, flags=_flags_of(cfg))


def evaluate(
    store: str | os.PathLike[str],
    run: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    compare: tuple[str | os.PathLike[str], ...] = (),
    pid_reference: str | os.PathLike[str] | None = None,
    config: EvalConfig = DEFAULT_CONFIG,
    truth: str | os.PathLike[str] | None = None,
) -> EvalResult:
    """Evaluate a run (and optionally others beside it) on its test split.

    Parameters
    ----------
    store
        Feature store root.
    run
        Run folder.
    out
        Report folder to write.
    compare
        More run folders for the comparison table.
    pid_reference
        Run folder whose comfort the PID baselines must match (added to the runs when
        not among them).
    config
        Evaluation parameters.
    truth
        The ``mapfeat simulate`` output the store's drives come from: the report then
        gives the human's comfort on the noise-free commands too.

    Returns
    -------
    EvalResult
        The computed metrics (with the baselines of
        :func:`mapfeat.evaluate.baselines.run_baselines`, fitted on the first run's
        training split).
    """
    from mapfeat.evaluate.baselines import run_baselines
    from mapfeat.store import Store, open_store

    if not Store(store).exists():
        raise InputError(f"{store}: store not found")
    _check_out(Path(out))  # before the (slow) predictions
    dirs = [Path(run), *(Path(c) for c in compare)]
    for d in dirs + ([Path(pid_reference)] if pid_reference is not None else []):
        if not d.is_dir():
            raise InputError(f"{d}: run folder not found")
    if truth is not None and not (Path(truth) / "truth").is_dir():
        raise InputError(f"--truth {truth}: no truth/ folder (not a `mapfeat simulate` output)")
    ref_name = None
    if pid_reference is not None:
        ref = Path(pid_reference)
        ref_name = ref.name
        if all(d.resolve() != ref.resolve() for d in dirs):
            dirs.append(ref)
    runs = []
    for d in dirs:
        _progress(f"predicting test split of {d.name}")
        runs.append(load_run_predictions(store, d))
    if truth is not None:
        from mapfeat.evaluate.truth import attach_noise_free

        runs = [
            RunPredictions(r.name, attach_noise_free(r.predictions, truth), r.flags) for r in runs
        ]
    con = open_store(store)
    try:
        baselines = run_baselines(con, dirs[0], runs[0].predictions)
        return evaluate_predictions(
            runs,
            con,
            out,
            pid_reference=ref_name,
            config=config,
            store_label=str(store),
            baselines=baselines,
        )
    finally:
        con.close()


def compare_runs(
    store: str | os.PathLike[str],
    runs: list[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    *,
    pid_reference: str | os.PathLike[str] | None = None,
    config: EvalConfig = DEFAULT_CONFIG,
    truth: str | os.PathLike[str] | None = None,
) -> EvalResult:
    """The comparison report (paper Table 1 layout) over several runs.

    Parameters
    ----------
    store
        Feature store root.
    runs
        Run folders, in table order.
    out
        Report folder.
    pid_reference
        Run whose comfort the PID baselines match.
    config
        Evaluation parameters.
    truth
        The simulator output of the drives (see :func:`evaluate`).

    Returns
    -------
    EvalResult
        The computed metrics.
    """
    if not runs:
        raise InputError("compare_runs: no run given")
    return evaluate(
        store,
        runs[0],
        out,
        compare=tuple(runs[1:]),
        pid_reference=pid_reference,
        config=config,
        truth=truth,
    )
