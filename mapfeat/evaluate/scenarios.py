"""Scenario subsets and map features for the prediction rows, selected in DuckDB.

The store's views ``scenario_a``, ``scenario_b``, ``scenario_c`` (docs/store.md) define the
subsets; a prediction row is in a subset when the view holds its ``(drive_id, ts)``.
Timestamps are compared as epoch microseconds so that a ``TIMESTAMP`` and a
``TIMESTAMPTZ`` column meet.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from mapfeat.errors import StoreError
from mapfeat.evaluate.metrics import epoch_us

__all__ = ["SCENARIOS", "scenario_masks", "fetch_features", "fetch_frames"]

#: subset name -> DuckDB view (S is the whole evaluation set).
SCENARIOS: dict[str, str] = {"A": "scenario_a", "B": "scenario_b", "C": "scenario_c"}


def _register_keys(con, keys: pd.DataFrame) -> str:
    k = pd.DataFrame(
        {
            "i": np.arange(len(keys), dtype=np.int64),
            "drive_id": keys["drive_id"].astype(str).to_numpy(object),
            "us": epoch_us(keys["ts"]),
        }
    )
    name = "_mapfeat_eval_keys"
    con.register(name, k)
    return name


def _columns(con, view: str) -> list[str]:
    try:
        return [r[0] for r in con.execute(f"DESCRIBE {view}").fetchall()]
    except Exception as exc:
        raise StoreError(
            f"store has no usable view {view!r}: {' '.join(str(exc).split())}"
        ) from None


def scenario_masks(con, keys: pd.DataFrame) -> dict[str, np.ndarray]:
    """Boolean row masks of the scenario subsets for the rows of ``keys``.

    Parameters
    ----------
    con
        DuckDB connection with the store's views (``mapfeat.store.open_store``).
    keys
        The prediction rows (``drive_id``, ``ts`` as ``datetime64[us, UTC]``).

    Returns
    -------
    dict
        ``{"A": mask, "B": mask, "C": mask}``.
    """
    name = _register_keys(con, keys)
    out = {}
    try:
        for sub, view in SCENARIOS.items():
            _columns(con, view)
            idx = con.execute(
                f"SELECT k.i FROM {name} k SEMI JOIN (SELECT DISTINCT CAST(drive_id AS VARCHAR) AS d, "
                f"epoch_us(ts) AS us FROM {view}) s ON k.drive_id = s.d AND k.us = s.us"
            ).fetchnumpy()["i"]
            m = np.zeros(len(keys), bool)
            m[np.asarray(idx, dtype=np.int64)] = True
            out[sub] = m
    finally:
        con.unregister(name)
    return out


def fetch_features(
    con, keys: pd.DataFrame, columns: tuple[str, ...]
) -> tuple[pd.DataFrame, np.ndarray]:
    """The map features of every prediction row (NaN where a column is absent).

    Parameters
    ----------
    con
        DuckDB connection with the ``features`` view.
    keys
        The prediction rows.
    columns
        Feature columns wanted.

    Returns
    -------
    features : pandas.DataFrame
        One row per key row, in order.
    valid : numpy.ndarray
        Rows that have a features row.
    """
    have = set(_columns(con, "features"))
    cols = [c for c in columns if c in have]
    name = _register_keys(con, keys)
    try:
        sel = ", ".join(f'f."{c}"' for c in cols)
        got = con.execute(
            f"SELECT k.i{', ' + sel if sel else ''} FROM {name} k JOIN features f "
            f"ON k.drive_id = CAST(f.drive_id AS VARCHAR) AND k.us = epoch_us(f.ts)"
        ).df()
    finally:
        con.unregister(name)
    got = got.drop_duplicates("i")
    feats = pd.DataFrame(index=np.arange(len(keys)), columns=list(columns), dtype="float64")
    idx = got["i"].to_numpy(np.int64)
    for c in cols:
        feats.loc[idx, c] = pd.to_numeric(got[c], errors="coerce").to_numpy(
            np.float64, na_value=np.nan
        )
    valid = np.zeros(len(keys), bool)
    valid[idx] = True
    return feats, valid


def fetch_frames(con, drive_id: str, t0: pd.Timestamp, t1: pd.Timestamp) -> pd.DataFrame:
    """Frames of one drive between two times (first camera by name), sorted by ``ts``.

    Parameters
    ----------
    con
        DuckDB connection with the ``frames`` view.
    drive_id
        Drive.
    t0, t1
        Time range (inclusive).

    Returns
    -------
    pandas.DataFrame
        ``ts`` (epoch µs) and ``image`` (bytes); empty when the store has no frames.
    """
    cols = set(_columns(con, "frames"))
    if "image" not in cols:
        return pd.DataFrame({"us": [], "image": []})
    q = (
        "SELECT epoch_us(ts) AS us, image, camera FROM frames WHERE CAST(drive_id AS VARCHAR) = ? "
        "AND epoch_us(ts) BETWEEN ? AND ? AND image IS NOT NULL ORDER BY camera, ts"
    )
    df = con.execute(q, [drive_id, int(t0.value // 1000), int(t1.value // 1000)]).df()
    if len(df):
        df = df[df["camera"] == df["camera"].min()]
    return df[["us", "image"]].reset_index(drop=True)
