"""Compare extracted features with truth features (the simulator's, or any reference).

The accuracy targets on noisy 1 Hz GPS are :data:`TARGETS`;
:func:`compare_features` computes the same figures for any pair of feature tables.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from mapfeat.extract.config import FUTURE_HEADING_M
from mapfeat.extract.route import wrap_deg

__all__ = ["compare_features", "TARGETS", "DIST_COLUMNS"]

DIST_COLUMNS: tuple[str, ...] = (
    "dist_intersection_m",
    "dist_traffic_light_m",
    "dist_pedestrian_crossing_m",
    "dist_yield_sign_m",
)

#: metric -> (comparison, bound): ``("<=", b)`` for errors, ``(">=", b)`` for agreement.
TARGETS: dict[str, tuple[str, float]] = {
    **{f"{c}_mae_m": ("<=", 3.0) for c in DIST_COLUMNS},
    "speed_limit_equal": (">=", 0.99),
    "turn_number_equal": (">=", 0.97),
    **{f"future_heading_{x}m_mae_deg": ("<=", 3.0) for x in FUTURE_HEADING_M},
    "curvature_mae_1pm": ("<=", 0.002),
}


def _keys(pred: pd.DataFrame, truth: pd.DataFrame) -> list[str]:
    return (
        ["drive_id", "ts"] if "drive_id" in pred.columns and "drive_id" in truth.columns else ["ts"]
    )


def compare_features(pred: pd.DataFrame, truth: pd.DataFrame, near_m: float = 100.0) -> dict:
    """Accuracy of extracted features against truth on the common grid times.

    Rows are joined on ``ts`` (and ``drive_id`` where both have it). Distances are scored
    where the truth is at most ``near_m`` and the extracted value is not NULL (an
    extracted NULL there counts in ``*_missing``); ``*_median_m`` is the median error and
    ``*_gross`` the share of those rows off by more than 20 m or NULL (the estimate is on
    the other side of a node than the truth, so it sees the next one). Headings are
    scored where both are defined.

    Parameters
    ----------
    pred
        Extracted features (``extract_drive`` output or the store's ``features``).
    truth
        Truth features with the same columns.
    near_m
        Distance features are scored where the truth is within this.

    Returns
    -------
    dict
        ``rows`` (joined), ``edge_equal`` (share of rows on the truth's edge), per metric
        its value, and ``pass`` (metric -> bool) for the
        metrics of :data:`TARGETS`.
    """
    keys = _keys(pred, truth)
    p = pred.copy()
    t = truth.copy()
    for df in (p, t):
        df["ts"] = pd.to_datetime(df["ts"], utc=True).astype("datetime64[us, UTC]")
    j = p.merge(t, on=keys, suffixes=("_p", "_t"))
    out: dict = {"rows": int(len(j))}
    if "edge_id_p" in j.columns and "edge_id_t" in j.columns:
        out["edge_equal"] = (
            float(np.mean(j["edge_id_p"].to_numpy() == j["edge_id_t"].to_numpy()))
            if len(j)
            else 0.0
        )
    if len(j) == 0:
        out["pass"] = {k: False for k in TARGETS}
        return out

    def num(name: str, side: str) -> np.ndarray:
        return pd.to_numeric(j[f"{name}_{side}"], errors="coerce").to_numpy(np.float64)

    for c in DIST_COLUMNS:
        tp, tt = num(c, "p"), num(c, "t")
        near = np.isfinite(tt) & (tt <= near_m)
        both = near & np.isfinite(tp)
        err = np.abs(tp[both] - tt[both])
        out[f"{c}_mae_m"] = float(err.mean()) if both.any() else float("nan")
        out[f"{c}_median_m"] = float(np.median(err)) if both.any() else float("nan")
        # gross: the other side of a node (a wrap to the next one) or missing
        gross = np.count_nonzero(err > 20.0) + np.count_nonzero(near & ~np.isfinite(tp))
        out[f"{c}_gross"] = float(gross / near.sum()) if near.any() else 0.0
        out[f"{c}_missing"] = float(np.mean(~np.isfinite(tp[near]))) if near.any() else 0.0
        out[f"{c}_null_agree"] = float(np.mean(np.isfinite(tp) == np.isfinite(tt)))
    sl_p, sl_t = num("speed_limit_kmh", "p"), num("speed_limit_kmh", "t")
    out["speed_limit_equal"] = float(np.mean(np.abs(sl_p - sl_t) < 0.5))
    out["turn_number_equal"] = float(np.mean(num("turn_number", "p") == num("turn_number", "t")))
    for x in FUTURE_HEADING_M:
        c = f"future_heading_{x}m_deg"
        hp, ht = num(c, "p"), num(c, "t")
        both = np.isfinite(hp) & np.isfinite(ht)
        err = np.abs(wrap_deg(hp[both] - ht[both]))
        out[f"future_heading_{x}m_mae_deg"] = float(err.mean()) if both.any() else float("nan")
    cp, ct = num("curvature_1pm", "p"), num("curvature_1pm", "t")
    both = np.isfinite(cp) & np.isfinite(ct)
    out["curvature_mae_1pm"] = (
        float(np.mean(np.abs(cp[both] - ct[both]))) if both.any() else float("nan")
    )
    ours_p, ours_t = num("our_road_heading_deg", "p"), num("our_road_heading_deg", "t")
    both = np.isfinite(ours_p) & np.isfinite(ours_t)
    out["our_road_heading_mae_deg"] = (
        float(np.mean(np.abs(wrap_deg(ours_p[both] - ours_t[both]))))
        if both.any()
        else float("nan")
    )
    out["pass"] = {}
    for k, (op, bound) in TARGETS.items():
        v = out.get(k, float("nan"))
        out["pass"][k] = bool(np.isnan(v) or (v <= bound if op == "<=" else v >= bound))
    return out
