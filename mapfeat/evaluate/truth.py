"""The human's noise-free steering and speed from a simulator output, for the comfort reference.

The logged human ``C`` is computed on CAN values, whose sensor noise dominates a second
difference over 0.1 s (on the simulator's CAN, noise alone gives ``C_lat`` ≈ 39 deg/s²
and ``C_lon`` ≈ 20 (km/h)/s²). Where the drives come from ``mapfeat simulate``, its
``truth/<drive>/controls.parquet`` holds the commands without noise; this module puts
them beside a predictions table at each row's target time.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from mapfeat.errors import InputError
from mapfeat.evaluate.metrics import NOISE_FREE_COLUMNS, epoch_us

__all__ = ["attach_noise_free"]

#: A truth sample counts for a target time when it is this close (µs).
_TOLERANCE_US = 20_000


def _controls(sim_dir: Path, drive_id: str) -> pd.DataFrame:
    path = sim_dir / "truth" / drive_id / "controls.parquet"
    if not path.is_file():
        raise InputError(
            f"{path}: not found (--truth must be the `mapfeat simulate` output the store "
            "was ingested from)"
        )
    try:
        df = pd.read_parquet(path, columns=["ts", "steering_deg", "speed_kmh"])
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"{path}: unreadable truth controls: {exc}") from None
    return df


def attach_noise_free(
    pred: pd.DataFrame, sim_dir: str | os.PathLike[str], horizon_s: float = 0.5
) -> pd.DataFrame:
    """``pred`` with :data:`NOISE_FREE_COLUMNS` at each row's target time.

    Parameters
    ----------
    pred
        Predictions table; the target time is ``ts_target`` when present, else ``ts`` +
        ``horizon_s``.
    sim_dir
        The simulator output folder (``truth/<drive>/controls.parquet``).
    horizon_s
        Target horizon when the table has no ``ts_target``.

    Returns
    -------
    pandas.DataFrame
        A copy with the two columns (NaN where the truth has no sample within 20 ms).
    """
    sim = Path(sim_dir)
    if not (sim / "truth").is_dir():
        raise InputError(f"{sim}: no truth/ folder (not a `mapfeat simulate` output)")
    out = pred.copy()
    if "ts_target" in out.columns:
        target = epoch_us(out["ts_target"])
    else:
        target = epoch_us(out["ts"]) + round(horizon_s * 1e6)
    s = np.full(len(out), np.nan)
    v = np.full(len(out), np.nan)
    ids = out["drive_id"].astype(str).to_numpy()
    for drive in np.unique(ids):
        rows = np.flatnonzero(ids == drive)
        c = _controls(sim, str(drive))
        cu = epoch_us(c["ts"])
        j = np.clip(np.searchsorted(cu, target[rows]), 0, max(len(cu) - 1, 0))
        if len(cu) == 0:
            continue
        # nearest of the two neighbours
        jm = np.maximum(j - 1, 0)
        j = np.where(np.abs(cu[jm] - target[rows]) < np.abs(cu[j] - target[rows]), jm, j)
        ok = np.abs(cu[j] - target[rows]) <= _TOLERANCE_US
        s[rows[ok]] = c["steering_deg"].to_numpy(np.float64)[j[ok]]
        v[rows[ok]] = c["speed_kmh"].to_numpy(np.float64)[j[ok]]
    out[NOISE_FREE_COLUMNS[0]], out[NOISE_FREE_COLUMNS[1]] = s, v
    return out
