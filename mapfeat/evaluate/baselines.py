"""Reference predictors reported beside the runs: what a model has to beat.

Each baseline yields a predictions table on the rows the runs predict (``drive_id``,
``ts``, ``steering_pred``, ``speed_pred`` and, when the runs have the 1 s head,
``steering_pred_1s``, ``speed_pred_1s``), scored by exactly the same metrics:

- ``baseline_train_mean``: the training split's mean steering and speed (the run's
  ``norm.json``), a constant;
- ``baseline_persistence``: the current CAN value at t (steering and speed at the
  step whose inputs the runs use). *Privileged*: the paper's models get no CAN input;
- ``baseline_gbt_map``: scikit-learn ``HistGradientBoostingRegressor`` (default
  hyper-parameters, one thread) per signal and horizon on the map-feature inputs of the
  map branch, encoded as for training: categories 1–4 at t and 0.5, 1, 1.5 and 1.9 s
  before (the ends and quarters of the LSTM's 2 s history, clipped at the run's start)
  and the 7 values of categories 5–6 at t; fitted on the training split's prediction
  steps and applied to the evaluated rows.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from mapfeat.errors import InputError

__all__ = [
    "Baseline",
    "BASELINE_LABELS",
    "GBT_MAX_TRAIN_ROWS",
    "GBT_HISTORY_STEPS",
    "mean_baseline",
    "persistence_baseline",
    "gbt_baseline",
    "run_baselines",
]

#: How the report describes each baseline.
BASELINE_LABELS: dict[str, str] = {
    "baseline_train_mean": "training mean (constant)",
    "baseline_persistence": "persistence: the CAN value at t (privileged: CAN input)",
    "baseline_gbt_map": "gradient-boosted trees on the map features",
}
#: Training rows of the gradient-boosted trees at most (an even subsample beyond).
GBT_MAX_TRAIN_ROWS = 200_000
#: Steps before t whose categories 1–4 the trees see (0: t itself).
GBT_HISTORY_STEPS: tuple[int, ...] = (19, 15, 10, 5, 0)
_SEED = 0


@dataclass(frozen=True)
class Baseline:
    """A baseline's predictions.

    Attributes
    ----------
    name
        Its run name in the report and ``metrics.csv`` (a key of :data:`BASELINE_LABELS`).
    predictions
        ``drive_id``, ``ts`` and the prediction columns (see the module docstring).
    flags
        Table-1 switches (the inputs it uses).
    """

    name: str
    predictions: pd.DataFrame
    flags: dict[str, bool]


def _progress(msg: str) -> None:
    print(f"mapfeat evaluate: {msg}", file=sys.stderr, flush=True)


def _has_1s(keys: pd.DataFrame) -> bool:
    return "steering_true_1s" in keys.columns and "speed_true_1s" in keys.columns


def mean_baseline(keys: pd.DataFrame, norm: dict) -> Baseline:
    """The training mean at every row of ``keys`` (``drive_id``, ``ts``).

    Parameters
    ----------
    keys
        The evaluated rows (with ``steering_true_1s`` when the runs predict 1 s ahead).
    norm
        ``{"steering_deg": {"mean": ...}, "speed_kmh": {"mean": ...}}`` of the training split.
    """
    out = keys[["drive_id", "ts"]].copy()
    s, v = float(norm["steering_deg"]["mean"]), float(norm["speed_kmh"]["mean"])
    out["steering_pred"], out["speed_pred"] = s, v
    if _has_1s(keys):
        out["steering_pred_1s"], out["speed_pred_1s"] = s, v
    return Baseline("baseline_train_mean", out, {})


def _lookup(ds, keys: pd.DataFrame) -> np.ndarray:
    """Global row of ``ds`` for every (drive_id, ts) of ``keys`` (-1 where absent)."""
    rows = np.arange(len(ds.ts))
    have = pd.DataFrame(
        {"drive_id": pd.Series(ds.drive_of(rows), dtype=object).astype(str), "us": ds.ts}
    )
    have["row"] = rows
    want = pd.DataFrame(
        {
            "drive_id": keys["drive_id"].astype(str).to_numpy(),
            "us": pd.to_datetime(keys["ts"], utc=True)
            .dt.tz_localize(None)
            .to_numpy()
            .astype("datetime64[us]")
            .astype(np.int64),
        }
    )
    got = want.merge(have, on=["drive_id", "us"], how="left")["row"]
    return got.fillna(-1).to_numpy(np.int64)


def persistence_baseline(keys: pd.DataFrame, ds) -> Baseline:
    """The CAN steering and speed at t (carried forward over a missing value).

    Parameters
    ----------
    keys
        The evaluated rows.
    ds
        A :class:`~mapfeat.train.data.DriveletDataset` over the evaluated drives.
    """
    rows = _lookup(ds, keys)
    if (rows < 0).any():
        i = int(np.flatnonzero(rows < 0)[0])
        raise InputError(
            f"baselines: drive {keys['drive_id'].iloc[i]}: no samples row at {keys['ts'].iloc[i]}"
        )
    cur = pd.DataFrame({"s": ds.steering, "v": ds.speed, "d": ds.drive_index})
    cur[["s", "v"]] = cur.groupby("d")[["s", "v"]].ffill()
    cur[["s", "v"]] = cur.groupby("d")[["s", "v"]].bfill()
    out = keys[["drive_id", "ts"]].copy()
    out["steering_pred"] = cur["s"].to_numpy()[rows]
    out["speed_pred"] = cur["v"].to_numpy()[rows]
    if _has_1s(keys):
        out["steering_pred_1s"] = out["steering_pred"]
        out["speed_pred_1s"] = out["speed_pred"]
    if out[["steering_pred", "speed_pred"]].isna().any().any():
        raise InputError("baselines: a drive has no CAN value at all (persistence undefined)")
    return Baseline("baseline_persistence", out, {})


def _map_inputs(ds, rows: np.ndarray) -> np.ndarray:
    """The trees' inputs at ``rows``: float32[N, 5·8 + 7] (history clipped at the run)."""
    lags = np.array([k for k in GBT_HISTORY_STEPS if k < ds.config.data.history_steps])
    hist = rows[:, None] - lags[None, :]
    hist = np.maximum(hist, ds.run_start[rows][:, None])
    return np.concatenate([ds.map14[hist].reshape(len(rows), -1), ds.map56[rows]], axis=1)


def gbt_baseline(keys: pd.DataFrame, train_ds, test_ds) -> Baseline:
    """Gradient-boosted trees on the map features, fitted on ``train_ds``.

    Parameters
    ----------
    keys
        The evaluated rows.
    train_ds, test_ds
        :class:`~mapfeat.train.data.DriveletDataset` over the training drives and the
        evaluated drives (map features on, normalised with the run's ``norm``).
    """
    from sklearn.ensemble import HistGradientBoostingRegressor
    from threadpoolctl import threadpool_limits

    rows = train_ds.prediction_rows()
    if len(rows) == 0:
        raise InputError("baselines: the training split has no prediction step")
    if len(rows) > GBT_MAX_TRAIN_ROWS:
        rows = rows[np.linspace(0, len(rows) - 1, GBT_MAX_TRAIN_ROWS).round().astype(np.int64)]
    x = _map_inputs(train_ds, rows)
    test_rows = _lookup(test_ds, keys)
    if (test_rows < 0).any():
        raise InputError("baselines: an evaluated row has no map features in the store")
    xt = _map_inputs(test_ds, test_rows)
    norm = train_ds.norm
    out = keys[["drive_id", "ts"]].copy()
    n_h = 2 if _has_1s(keys) and train_ds.target.shape[1] > 1 else 1
    for h in range(n_h):
        sfx = "" if h == 0 else "_1s"
        for ch, (col, key) in enumerate((("steering", "steering_deg"), ("speed", "speed_kmh"))):
            y = train_ds.target[rows, h, ch].astype(np.float64)
            model = HistGradientBoostingRegressor(random_state=_SEED)
            # one OpenMP thread: on a busy machine more threads spin-wait (20x slower
            # measured on 2 shared cores), and the report stays the same on any machine
            with threadpool_limits(1):
                model.fit(x, y)
                pred = model.predict(xt) * norm[key]["std"] + norm[key]["mean"]
            out[f"{col}_pred{sfx}"] = pred
    if _has_1s(keys) and n_h == 1:
        out["steering_pred_1s"], out["speed_pred_1s"] = out["steering_pred"], out["speed_pred"]
    return Baseline("baseline_gbt_map", out, {"map_features": True})


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: not found (is this a run folder of `mapfeat train`?)") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: unreadable: {exc}") from None


def run_baselines(con, run_dir: str | Path, keys: pd.DataFrame) -> list[Baseline]:
    """Every baseline on the rows ``keys``, with the training split of ``run_dir``.

    Parameters
    ----------
    con
        DuckDB connection with the store views (or a store folder).
    run_dir
        A run folder: its ``config.toml`` (grid, history), ``split.json`` (the training
        drives) and ``norm.json`` (the training mean and std).
    keys
        The evaluated rows: ``drive_id``, ``ts`` and, when the runs have the 1 s head,
        ``steering_true_1s``.

    Returns
    -------
    list of Baseline
        Training mean, persistence, gradient-boosted trees (in that order).
    """
    from mapfeat.train.config import load_config
    from mapfeat.train.data import DriveletDataset

    run_dir = Path(run_dir)
    cfg = load_config(run_dir / "config.toml").replace(
        {"model.camera": False, "model.route_map": False, "model.map_features": True}
    )
    split = _read_json(run_dir / "split.json")
    norm = _read_json(run_dir / "norm.json")
    train_ids = [str(i) for i in split.get("train", [])]
    if not train_ids:
        raise InputError(f"{run_dir / 'split.json'}: no training drive")
    test_ids = sorted(keys["drive_id"].astype(str).unique())
    _progress("baselines: loading the map features of the training and evaluated drives")
    train_ds = DriveletDataset(con, train_ids, cfg, norm=norm, progress=False)
    test_ds = DriveletDataset(con, test_ids, cfg, norm=norm, progress=False)
    _progress(
        f"baselines: fitting gradient-boosted trees on {len(train_ds.prediction_rows())} steps"
    )
    return [
        mean_baseline(keys, norm),
        persistence_baseline(keys, test_ds),
        gbt_baseline(keys, train_ds, test_ds),
    ]
