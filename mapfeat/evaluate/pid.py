"""PID baseline (paper Sec. 4.2.2, Table 2): smooth a run's predictions with a PID loop.

Per sequence of consecutive steps, a discrete PID controller drives an integrator plant
so that its output ``y`` tracks the predicted signal ``r`` (steering or speed):

    e[n] = r[n] - y[n]
    u[n] = Kp e[n] + Ki dt Σ_{k≤n} e[k] + Kd (e[n] - e[n-1]) / dt
    y[n+1] = y[n] + dt u[n],        y[0] = r[0]

``y`` is the smoothed prediction. The closed loop is linear and time-invariant, so it is
applied as one IIR filter (``scipy.signal.lfilter``) over all sequences at once. Gains
come from an exhaustive grid search, separately for steering and speed: of the stable
gains whose comfort (``C_lat`` for steering, ``C_lon`` for speed) lies within
``pid_tolerance`` of the target, the most accurate (lowest ``A_s`` / ``A_v``) wins; when
no gain reaches the tolerance, the one with the closest comfort wins. A signal that is
already at least as comfortable as the target (within the tolerance) is left as it is
(gains ``None``): a smoother that had to make it rougher would be no baseline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from mapfeat.evaluate.config import DEFAULT_CONFIG, EvalConfig
from mapfeat.evaluate.metrics import Prepared, second_difference

__all__ = [
    "PIDGains",
    "PIDGrid",
    "DEFAULT_GRID",
    "PIDResult",
    "pid_coefficients",
    "pid_filter",
    "fit_pid",
]


@dataclass(frozen=True)
class PIDGains:
    """Gains of one PID loop (``kp`` 1/s, ``ki`` 1/s², ``kd`` dimensionless)."""

    kp: float
    ki: float
    kd: float


@dataclass(frozen=True)
class PIDGrid:
    """The gain grid searched (every combination is tried)."""

    kp: tuple[float, ...] = tuple(float(x) for x in np.geomspace(0.1, 19.0, 20))
    ki: tuple[float, ...] = (0.0, 0.1, 0.3, 1.0, 3.0)
    kd: tuple[float, ...] = (0.0, 0.02, 0.05, 0.1, 0.2)


#: The default gain grid.
DEFAULT_GRID = PIDGrid()


@dataclass(frozen=True)
class PIDResult:
    """Outcome of :func:`fit_pid`.

    Attributes
    ----------
    steering, speed
        Chosen gains; ``None`` where the prediction already met the target and was
        left unsmoothed.
    target_c_lat, target_c_lon
        Comfort targets (the reference run's).
    c_lat, c_lon
        Comfort reached by the smoothed predictions.
    predictions
        The input table with ``steering_pred`` and ``speed_pred`` replaced by the
        smoothed signals.
    """

    steering: PIDGains | None
    speed: PIDGains | None
    target_c_lat: float
    target_c_lon: float
    c_lat: float
    c_lon: float
    predictions: pd.DataFrame


def pid_coefficients(gains: PIDGains, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """IIR coefficients ``(b, a)`` in powers of z⁻¹ of the closed loop ``Y/R``.

    Parameters
    ----------
    gains
        PID gains.
    dt
        Step in seconds.

    Returns
    -------
    tuple of numpy.ndarray
        Numerator and denominator for ``scipy.signal.lfilter``. With ``ki == 0`` the
        common factor (1 - z⁻¹) is cancelled so that no marginal pole remains.
    """
    kp, ki, kd = gains.kp, gains.ki, gains.kd
    if ki == 0.0:
        b = np.array([0.0, dt * kp + kd, -kd])
        a = np.array([1.0, -1.0 + dt * kp + kd, -kd])
    else:
        c = np.array([kp + ki * dt + kd / dt, -kp - 2.0 * kd / dt, kd / dt])
        b = np.concatenate([[0.0], dt * c])
        a = np.array([1.0, -2.0, 1.0, 0.0]) + b
    return b, a


def _stable(a: np.ndarray) -> bool:
    r = np.roots(a)
    return bool(np.all(np.abs(r) < 1.0 - 1e-9))


def _padded(x: np.ndarray, seq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sequences as rows of a zero-padded matrix (minus their first value)."""
    starts = np.flatnonzero(np.concatenate([[True], seq[1:] != seq[:-1]]))
    lengths = np.diff(np.concatenate([starts, [len(x)]]))
    pos = np.arange(len(x)) - np.repeat(starts, lengths)
    row = np.repeat(np.arange(len(starts)), lengths)
    first = x[starts]
    mat = np.zeros((len(starts), int(lengths.max())))
    mat[row, pos] = x - first[row]
    return mat, row, pos


def pid_filter(x: np.ndarray, seq: np.ndarray, gains: PIDGains, dt: float) -> np.ndarray:
    """Smooth ``x`` with the PID loop, restarting at every sequence.

    Parameters
    ----------
    x
        Predicted signal, one value per row.
    seq
        Sequence id per row (non-decreasing).
    gains
        PID gains.
    dt
        Step in seconds.

    Returns
    -------
    numpy.ndarray
        The plant output ``y`` per row.
    """
    from scipy.signal import lfilter

    if len(x) == 0:
        return np.zeros(0)
    mat, row, pos = _padded(np.asarray(x, np.float64), seq)
    b, a = pid_coefficients(gains, dt)
    y = lfilter(b, a, mat, axis=1)
    return y[row, pos] + (np.asarray(x, np.float64) - mat[row, pos])


def _search(
    x: np.ndarray,
    truth: np.ndarray,
    seq: np.ndarray,
    target: float,
    dt: float,
    tol: float,
    grid: PIDGrid,
) -> tuple[PIDGains | None, float]:
    from scipy.signal import lfilter

    d2, _ = second_difference(x, seq, dt)
    raw = float(d2.mean()) if len(d2) else float("nan")
    if not raw > target * (1.0 + tol):  # already as comfortable (or no triple at all)
        return None, raw
    mat, row, pos = _padded(x, seq)
    offset = x - mat[row, pos]
    best_in: tuple[float, PIDGains, float] | None = None
    best_near: tuple[float, PIDGains, float] | None = None
    for kp in grid.kp:
        for ki in grid.ki:
            for kd in grid.kd:
                g = PIDGains(kp, ki, kd)
                b, a = pid_coefficients(g, dt)
                if not _stable(a):
                    continue
                y = lfilter(b, a, mat, axis=1)[row, pos] + offset
                d2, _ = second_difference(y, seq, dt)
                c = float(d2.mean()) if len(d2) else float("nan")
                acc = float(np.mean(np.abs(y - truth)))
                gap = abs(c - target)
                if gap <= tol * abs(target) and (best_in is None or acc < best_in[0]):
                    best_in = (acc, g, c)
                if best_near is None or gap < best_near[0]:
                    best_near = (gap, g, c)
    assert best_near is not None  # the grid always holds stable gains (e.g. small kp)
    chosen = best_in if best_in is not None else best_near
    return chosen[1], chosen[2]


def fit_pid(
    prep: Prepared,
    target_c_lat: float,
    target_c_lon: float,
    config: EvalConfig = DEFAULT_CONFIG,
    grid: PIDGrid = DEFAULT_GRID,
) -> PIDResult:
    """Grid-search PID gains so that the smoothed predictions reach the target comfort.

    Parameters
    ----------
    prep
        Prepared predictions of the run to smooth.
    target_c_lat, target_c_lon
        Comfort of the reference run on the same rows.
    config
        Grid step and tolerance.
    grid
        Gains to try.

    Returns
    -------
    PIDResult
        Chosen gains, reached comfort and the smoothed predictions.
    """
    df = prep.df
    dt = config.step_s
    out = df.copy()
    gains = {}
    reached = {}
    for key, p, t, target in (
        ("s", "steering_pred", "steering_true", target_c_lat),
        ("v", "speed_pred", "speed_true", target_c_lon),
    ):
        x = df[p].to_numpy(np.float64)
        g, c = _search(
            x, df[t].to_numpy(np.float64), prep.seq, target, dt, config.pid_tolerance, grid
        )
        gains[key], reached[key] = g, c
        if g is not None:
            out[p] = pid_filter(x, prep.seq, g, dt)
    return PIDResult(
        steering=gains["s"],
        speed=gains["v"],
        target_c_lat=float(target_c_lat),
        target_c_lon=float(target_c_lon),
        c_lat=reached["s"],
        c_lon=reached["v"],
        predictions=out,
    )
