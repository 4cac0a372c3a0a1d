"""Accuracy and comfort metrics of the paper (Sec. 4.2) on a predictions table.

A *predictions table* is a DataFrame with one row per 0.1 s step of the evaluation set:
``drive_id``, ``ts`` (``datetime64[us, UTC]``), ``steering_pred``, ``speed_pred``,
``steering_true``, ``speed_true`` (degrees of steering-wheel angle, km/h; the targets are
the human values at t + 0.5 s) and optionally ``steering_pred_1s``, ``speed_pred_1s``,
``steering_true_1s``, ``speed_true_1s``, ``segment`` and the noise-free human values
``steering_true_noise_free``, ``speed_true_noise_free`` (a simulator's truth).

All metrics take a boolean row mask so that the same prepared table serves the whole
set and the scenario subsets. Second differences and windows never cross a drive, a
segment or a time gap: a *sequence* is a maximal run of rows of one drive (and segment)
whose timestamps follow each other by exactly one step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from mapfeat.errors import InputError
from mapfeat.evaluate.config import DEFAULT_CONFIG, EvalConfig

__all__ = [
    "REQUIRED_COLUMNS",
    "ONE_SECOND_COLUMNS",
    "NOISE_FREE_COLUMNS",
    "Prepared",
    "prepare",
    "sequence_ids",
    "second_difference",
    "accuracy",
    "comfort",
    "mse_1s",
    "epoch_us",
]

REQUIRED_COLUMNS = (
    "drive_id",
    "ts",
    "steering_pred",
    "speed_pred",
    "steering_true",
    "speed_true",
)
ONE_SECOND_COLUMNS = ("steering_pred_1s", "speed_pred_1s", "steering_true_1s", "speed_true_1s")
#: The human's steering and speed at the target time without sensor noise (optional).
NOISE_FREE_COLUMNS = ("steering_true_noise_free", "speed_true_noise_free")


@dataclass(frozen=True)
class Prepared:
    """A predictions table sorted by (drive_id, ts) with its sequence ids.

    Attributes
    ----------
    df
        The sorted table (fresh RangeIndex).
    seq
        Sequence id of every row (int64, non-decreasing).
    """

    df: pd.DataFrame
    seq: np.ndarray


def _to_utc_us(ts: pd.Series) -> pd.Series:
    """Timestamps as ``datetime64[us, UTC]`` (naive values are taken as UTC)."""
    if not pd.api.types.is_datetime64_any_dtype(ts):
        ts = pd.to_datetime(ts, utc=True)
    if getattr(ts.dt, "tz", None) is None:
        ts = ts.dt.tz_localize("UTC")
    return ts.dt.tz_convert("UTC").astype("datetime64[us, UTC]")


def epoch_us(ts: pd.Series) -> np.ndarray:
    """Timestamps as int64 microseconds since the epoch (naive values are UTC)."""
    t = pd.to_datetime(pd.Series(ts), utc=True).dt.tz_localize(None)
    return t.to_numpy().astype("datetime64[us]").astype(np.int64)


def prepare(
    pred: pd.DataFrame, config: EvalConfig = DEFAULT_CONFIG, name: str = "predictions"
) -> Prepared:
    """Validate, sort and split a predictions table into sequences.

    Parameters
    ----------
    pred
        Predictions table (see the module docstring).
    config
        Evaluation configuration (grid step and gap tolerance).
    name
        How errors name the table (e.g. the run directory).

    Returns
    -------
    Prepared
        The sorted table and its sequence ids.
    """
    missing = [c for c in REQUIRED_COLUMNS if c not in pred.columns]
    if missing:
        raise InputError(f"{name}: missing column(s) {', '.join(missing)}")
    df = pred.copy()
    df["drive_id"] = df["drive_id"].astype(str)
    df["ts"] = _to_utc_us(df["ts"])
    for c in REQUIRED_COLUMNS[2:] + tuple(c for c in ONE_SECOND_COLUMNS if c in df.columns):
        df[c] = pd.to_numeric(df[c], errors="coerce").astype("float64")
    bad = df[list(REQUIRED_COLUMNS[2:])].isna().any(axis=1).to_numpy()
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InputError(f"{name}: row {row}: NaN in a steering/speed column")
    df = df.sort_values(["drive_id", "ts"], kind="stable").reset_index(drop=True)
    dup = df.duplicated(["drive_id", "ts"]).to_numpy()
    if dup.any():
        r = df.iloc[int(np.flatnonzero(dup)[0])]
        raise InputError(f"{name}: drive {r['drive_id']}: duplicate row at ts {r['ts']}")
    seg = df["segment"].to_numpy() if "segment" in df.columns else None
    return Prepared(df=df, seq=sequence_ids(df["drive_id"].to_numpy(), df["ts"], config, seg))


def sequence_ids(
    drive_id: np.ndarray,
    ts: pd.Series,
    config: EvalConfig = DEFAULT_CONFIG,
    segment: np.ndarray | None = None,
) -> np.ndarray:
    """Sequence id of every row of a table sorted by (drive_id, ts).

    Parameters
    ----------
    drive_id
        Drive of each row.
    ts
        Timestamp of each row (datetime-like).
    config
        Grid step and gap tolerance.
    segment
        Optional segment of each row; a change of segment starts a new sequence.

    Returns
    -------
    numpy.ndarray
        int64 ids, 0 for the first sequence, incremented at every break.
    """
    n = len(drive_id)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    t = epoch_us(ts) / 1e6
    dt = np.diff(t)
    brk = np.abs(dt - config.step_s) > config.gap_tol_s
    brk |= drive_id[1:] != drive_id[:-1]
    if segment is not None:
        brk |= segment[1:] != segment[:-1]
    return np.concatenate([[0], np.cumsum(brk)]).astype(np.int64)


def second_difference(
    x: np.ndarray, seq: np.ndarray, step_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """|x[i-1] - 2 x[i] + x[i+1]| / step² at every row i inside a sequence.

    Parameters
    ----------
    x
        Signal, one value per row.
    seq
        Sequence id of each row.
    step_s
        Grid step (1/f) in seconds.

    Returns
    -------
    values : numpy.ndarray
        The scaled absolute second differences, one per valid centre row.
    centre : numpy.ndarray
        Row index of the centre of each triple.
    """
    if len(x) < 3:
        return np.zeros(0), np.zeros(0, dtype=np.int64)
    ok = (seq[:-2] == seq[1:-1]) & (seq[1:-1] == seq[2:])
    d2 = np.abs(x[:-2] - 2.0 * x[1:-1] + x[2:]) / step_s**2
    centre = np.flatnonzero(ok) + 1
    return d2[ok], centre


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x)) if len(x) else float("nan")


def accuracy(prep: Prepared, mask: np.ndarray | None = None) -> dict[str, float]:
    """``A_s`` (deg) and ``A_v`` (km/h): mean absolute error at t + 0.5 s.

    Parameters
    ----------
    prep
        Prepared predictions.
    mask
        Rows to average over (default all).

    Returns
    -------
    dict
        ``A_s``, ``A_v`` and ``n`` (rows used).
    """
    df = prep.df
    m = np.ones(len(df), bool) if mask is None else mask
    es = np.abs(df["steering_pred"].to_numpy() - df["steering_true"].to_numpy())[m]
    ev = np.abs(df["speed_pred"].to_numpy() - df["speed_true"].to_numpy())[m]
    return {"A_s": _mean(es), "A_v": _mean(ev), "n": int(m.sum())}


def comfort(prep: Prepared, step_s: float, mask: np.ndarray | None = None) -> dict[str, float]:
    """``C_lat``, ``C_lon`` of the model and of the human on the same triples.

    Parameters
    ----------
    prep
        Prepared predictions.
    step_s
        Grid step (1/f).
    mask
        Rows whose triple (centred on them) counts (default all).

    Returns
    -------
    dict
        ``C_lat``, ``C_lon`` (model), ``C_lat_human``, ``C_lon_human`` and
        ``n_triples``; with the table's noise-free human columns
        (:data:`NOISE_FREE_COLUMNS`, e.g. a simulator's truth) also
        ``C_lat_human_noise_free``, ``C_lon_human_noise_free``; and every ``C`` also per
        step² (``…_per_step2``: the mean absolute second difference itself, ``C`` × step²).
    """
    df = prep.df
    out: dict[str, float] = {}
    n = 0
    free = all(c in df.columns for c in NOISE_FREE_COLUMNS)
    for key, pcol, tcol, fcol in (
        ("C_lat", "steering_pred", "steering_true", NOISE_FREE_COLUMNS[0]),
        ("C_lon", "speed_pred", "speed_true", NOISE_FREE_COLUMNS[1]),
    ):
        vm, centre = second_difference(df[pcol].to_numpy(), prep.seq, step_s)
        vh, _ = second_difference(df[tcol].to_numpy(), prep.seq, step_s)
        keep = np.ones(len(centre), bool) if mask is None else mask[centre]
        out[key] = _mean(vm[keep])
        out[f"{key}_human"] = _mean(vh[keep])
        if free:
            vf, _ = second_difference(df[fcol].to_numpy(np.float64), prep.seq, step_s)
            out[f"{key}_human_noise_free"] = _mean(vf[keep & np.isfinite(vf)])
        for k in [k for k in out if k.startswith(key) and not k.endswith("_per_step2")]:
            out[f"{k}_per_step2"] = out[k] * step_s**2
        n = int(keep.sum())
    out["n_triples"] = n
    return out


def mse_1s(prep: Prepared, mask: np.ndarray | None = None) -> dict[str, float]:
    """Challenge-style mean squared error 1 s ahead, when the run predicts it.

    Parameters
    ----------
    prep
        Prepared predictions.
    mask
        Rows to average over (default all).

    Returns
    -------
    dict
        ``MSE_s_1s`` (deg²) and ``MSE_v_1s`` ((km/h)²), or an empty dict when the
        table has no 1 s columns. Rows with a missing 1 s value are left out.
    """
    df = prep.df
    if not all(c in df.columns for c in ONE_SECOND_COLUMNS):
        return {}
    m = np.ones(len(df), bool) if mask is None else mask
    out = {}
    for key, p, t in (
        ("MSE_s_1s", "steering_pred_1s", "steering_true_1s"),
        ("MSE_v_1s", "speed_pred_1s", "speed_true_1s"),
    ):
        e = df[p].to_numpy() - df[t].to_numpy()
        e = e[m & np.isfinite(e)]
        out[key] = _mean(e**2)
    return out
