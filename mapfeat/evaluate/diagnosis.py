"""Error diagnosis by road attribute (paper Sec. 4.2.4, Fig. 4).

A prediction is a *steering error* when ``|steering_pred - steering_true| >
steer_err_deg`` and a *speed error* when ``|speed_pred - speed_true| > speed_err_kmh``.
Every row with map features falls into exactly one subset of each of five attributes
(thresholds in :class:`~mapfeat.evaluate.config.EvalConfig`):

- ``speed_limit``: ``30`` (limit ≤ 40), ``50`` (≤ 65), ``80`` (≤ 100), ``120`` (above);
- ``traffic_light``: ``near`` when ``dist_traffic_light_m < near_m``, else ``far``;
- ``crossing``: ``near`` when ``dist_pedestrian_crossing_m < near_m``, else ``far``;
- ``road``: a bend when ``curvature_1pm ≥ bend_curvature_1pm`` or
  ``|future_heading_20m_deg| ≥ bend_heading_deg``; ``left`` / ``right`` by the sign of
  ``future_heading_20m_deg`` (left positive; 10 m, then 5 m ahead where 20 m is NULL);
  ``straight`` otherwise (also a bend whose heading sign is 0 or unknown);
- ``intersection``: ``inside`` when the next intersection is closer than ``inside_m`` or
  one was passed at most ``inside_after_s`` ago; else ``approaching`` when it is within
  ``approach_m``; else ``departing`` when one was passed at most ``depart_s`` ago; else
  ``none``. An intersection is *passed* at the step where ``dist_intersection_m`` was at
  most ``pass_m`` and then grows by more than a metre or becomes NULL (within a
  sequence of consecutive steps).

The error rate of a subset is its share of erroneous rows; the *relative* error rate
(%) divides it by the sum of the rates of that attribute's subsets, so the bars of an
attribute sum to 100 (empty subsets are left out).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from mapfeat.evaluate.config import DEFAULT_CONFIG, EvalConfig
from mapfeat.evaluate.metrics import Prepared, epoch_us

__all__ = ["ATTRIBUTES", "FEATURE_COLUMNS", "road_attributes", "diagnose"]

ATTRIBUTES: dict[str, tuple[str, ...]] = {
    "speed_limit": ("30", "50", "80", "120"),
    "traffic_light": ("near", "far"),
    "crossing": ("near", "far"),
    "road": ("left", "straight", "right"),
    "intersection": ("approaching", "inside", "departing", "none"),
}

FEATURE_COLUMNS = (
    "speed_limit_kmh",
    "dist_traffic_light_m",
    "dist_pedestrian_crossing_m",
    "dist_intersection_m",
    "curvature_1pm",
    "future_heading_5m_deg",
    "future_heading_10m_deg",
    "future_heading_20m_deg",
)


def _col(df: pd.DataFrame, name: str) -> np.ndarray:
    if name not in df.columns:
        return np.full(len(df), np.nan)
    return pd.to_numeric(df[name], errors="coerce").to_numpy(np.float64, na_value=np.nan)


def road_attributes(
    feats: pd.DataFrame, seq: np.ndarray, ts: pd.Series, config: EvalConfig = DEFAULT_CONFIG
) -> pd.DataFrame:
    """The five diagnosis attributes of every row.

    Parameters
    ----------
    feats
        Map features aligned with the prepared rows (the columns of
        :data:`FEATURE_COLUMNS`; NULL distances mean "none within 250 m").
    seq
        Sequence id of every row.
    ts
        Timestamp of every row.
    config
        Thresholds.

    Returns
    -------
    pandas.DataFrame
        One string column per attribute of :data:`ATTRIBUTES`.
    """
    n = len(feats)
    lim = _col(feats, "speed_limit_kmh")
    speed = np.select(
        [lim <= 40, lim <= 65, lim <= 100, lim > 100], ["30", "50", "80", "120"], default=""
    )
    tl = _col(feats, "dist_traffic_light_m")
    cw = _col(feats, "dist_pedestrian_crossing_m")
    light = np.where(tl < config.near_m, "near", "far")
    cross = np.where(cw < config.near_m, "near", "far")

    curv = _col(feats, "curvature_1pm")
    head = _col(feats, "future_heading_20m_deg")
    for alt in ("future_heading_10m_deg", "future_heading_5m_deg"):
        a = _col(feats, alt)
        head = np.where(np.isnan(head), a, head)
    bend = (curv >= config.bend_curvature_1pm) | (np.abs(head) >= config.bend_heading_deg)
    road = np.where(bend & (head > 0), "left", np.where(bend & (head < 0), "right", "straight"))

    d = _col(feats, "dist_intersection_m")
    t = epoch_us(ts).astype(np.float64)  # µs: exact integers in float64
    passed = np.zeros(n, bool)
    if n > 1:
        same = seq[1:] == seq[:-1]
        prev, cur = d[:-1], d[1:]
        passed[1:] = same & (prev <= config.pass_m) & (np.isnan(cur) | (cur > prev + 1.0))
    last_pass = pd.Series(np.where(passed, t, np.nan)).groupby(seq).ffill().to_numpy()
    since = t - last_pass  # µs; NaN where no intersection was passed yet in this sequence
    inside = (d < config.inside_m) | (since <= config.inside_after_s * 1e6 + 0.5)
    approaching = ~inside & (d <= config.approach_m)
    departing = ~inside & ~approaching & (since <= config.depart_s * 1e6 + 0.5)
    inter = np.select(
        [inside, approaching, departing], ["inside", "approaching", "departing"], "none"
    )
    return pd.DataFrame(
        {
            "speed_limit": speed,
            "traffic_light": light,
            "crossing": cross,
            "road": road,
            "intersection": inter,
        }
    )


def diagnose(
    prep: Prepared, attrs: pd.DataFrame, valid: np.ndarray, config: EvalConfig = DEFAULT_CONFIG
) -> pd.DataFrame:
    """Error rate and relative error rate per attribute subset.

    Parameters
    ----------
    prep
        Prepared predictions.
    attrs
        :func:`road_attributes` of the same rows.
    valid
        Rows that have map features (others are left out).
    config
        Error thresholds.

    Returns
    -------
    pandas.DataFrame
        One row per (attribute, subset) in :data:`ATTRIBUTES` order with ``n``, error
        counts ``steer_errors``, ``speed_errors``, ``any_errors``, rates ``*_rate`` (0..1)
        and relative rates ``*_rel_pct`` (percent of the attribute's summed rate).
    """
    df = prep.df
    es = (
        np.abs(df["steering_pred"].to_numpy() - df["steering_true"].to_numpy())
        > config.steer_err_deg
    )
    ev = np.abs(df["speed_pred"].to_numpy() - df["speed_true"].to_numpy()) > config.speed_err_kmh
    errs = {"steer": es, "speed": ev, "any": es | ev}
    rows = []
    for attr, subsets in ATTRIBUTES.items():
        col = attrs[attr].to_numpy()
        block = []
        for sub in subsets:
            m = valid & (col == sub)
            r = {"attribute": attr, "subset": sub, "n": int(m.sum())}
            for k, e in errs.items():
                r[f"{k}_errors"] = int((e & m).sum())
                r[f"{k}_rate"] = r[f"{k}_errors"] / r["n"] if r["n"] else float("nan")
            block.append(r)
        for k in errs:
            total = np.nansum([r[f"{k}_rate"] for r in block])
            for r in block:
                rate = r[f"{k}_rate"]
                r[f"{k}_rel_pct"] = (
                    float("nan") if np.isnan(rate) else (100.0 * rate / total if total > 0 else 0.0)
                )
        rows.extend(block)
    return pd.DataFrame(rows)
