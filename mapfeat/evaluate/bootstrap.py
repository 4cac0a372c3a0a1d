"""Block-bootstrap confidence intervals for the differences a report states.

Consecutive 0.1 s steps are strongly correlated, so resampling single steps would give
intervals far too narrow. The evaluated steps are cut into *blocks* of ``block_s``
seconds of one drive (10 s by default), and the blocks are resampled with replacement.

Two runs are always scored on the same rows, triples and windows, so a difference is
the mean of paired per-unit differences ``b − a`` (units: rows for ``A``, triples for
``C``, windows for ``H``), each unit in the block of its (centre) row. A bootstrap
replicate draws ``n_blocks`` blocks and takes ``Σ_blocks sum / Σ_blocks count``; the
interval is the percentile interval of ``n_boot`` replicates. An interval that contains
zero is *within noise*.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from mapfeat.evaluate.metrics import Prepared, epoch_us, second_difference

__all__ = ["Interval", "block_ids", "unit_values", "BlockBootstrap"]

_ACC = {"A_s": ("steering_pred", "steering_true"), "A_v": ("speed_pred", "speed_true")}
_COM = {"C_lat": "steering_pred", "C_lon": "speed_pred"}


@dataclass(frozen=True)
class Interval:
    """A difference and its bootstrap interval.

    Attributes
    ----------
    diff
        The observed difference ``b − a``.
    lo, hi
        The percentile interval's ends.
    n_units, n_blocks
        Units (rows, triples or windows) and blocks it rests on.
    tol
        Differences this small are rounding (1e-9 of the values' scale): zero.
    """

    diff: float
    lo: float
    hi: float
    n_units: int
    n_blocks: int

    tol: float = 0.0

    @property
    def within_noise(self) -> bool:
        """True when the interval contains zero (within ``tol``) or is undefined."""
        return not (self.lo > self.tol or self.hi < -self.tol)


def block_ids(prep: Prepared, block_s: float) -> np.ndarray:
    """Block of every row: ``block_s`` seconds of one drive, counted from its first row.

    Parameters
    ----------
    prep
        Prepared predictions (sorted by drive, ts).
    block_s
        Block length in seconds.

    Returns
    -------
    numpy.ndarray
        int64 block id per row, 0 .. n_blocks − 1.
    """
    df = prep.df
    if len(df) == 0:
        return np.zeros(0, np.int64)
    us = epoch_us(df["ts"])
    code = pd.factorize(df["drive_id"])[0].astype(np.int64)
    t0 = pd.Series(us).groupby(code).transform("min").to_numpy()
    k = ((us - t0) // round(block_s * 1e6)).astype(np.int64)
    _, inv = np.unique(code * (int(k.max()) + 1) + k, return_inverse=True)
    return inv.astype(np.int64).ravel()


def unit_values(
    prep: Prepared, metric: str, step_s: float, clusters=None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-unit values of ``metric`` whose mean is the metric, and each unit's row.

    Parameters
    ----------
    prep
        Prepared predictions.
    metric
        ``A_s``, ``A_v`` (absolute errors per row), ``C_lat``, ``C_lon`` (absolute
        second differences / step², per triple, at its centre row) or ``H`` (100 for a
        human-like window, else 0, at its centre row).
    step_s
        Grid step.
    clusters
        The fitted :class:`~mapfeat.evaluate.humanlike.HumanClusters` (for ``H``).

    Returns
    -------
    values : numpy.ndarray
    rows : numpy.ndarray
    """
    df = prep.df
    if metric in _ACC:
        p, t = _ACC[metric]
        return np.abs(df[p].to_numpy() - df[t].to_numpy()), np.arange(len(df))
    if metric in _COM:
        return second_difference(df[_COM[metric]].to_numpy(), prep.seq, step_s)
    if metric == "H":
        if clusters is None or len(clusters.starts) == 0:
            return np.zeros(0), np.zeros(0, np.int64)
        s = df["steering_pred"].to_numpy(np.float64)
        v = df["speed_pred"].to_numpy(np.float64)
        same = clusters.labels(s, v) == clusters.human_labels
        return 100.0 * same, clusters.starts + clusters.width // 2
    raise ValueError(f"no per-unit values for metric {metric!r}")


class BlockBootstrap:
    """One set of block resamples, shared by every comparison of a report.

    Parameters
    ----------
    blocks
        Block id of every row (:func:`block_ids`).
    n_boot
        Replicates.
    seed
        Random seed (a report is reproducible).
    level
        Interval coverage (0.95).
    """

    def __init__(self, blocks: np.ndarray, n_boot: int, seed: int, level: float) -> None:
        self.blocks = np.asarray(blocks, np.int64)
        self.n_blocks = int(self.blocks.max()) + 1 if len(self.blocks) else 0
        self.level = level
        nb = self.n_blocks
        rng = np.random.default_rng(seed)
        draw = rng.integers(0, max(nb, 1), (n_boot, nb))
        flat = (draw + nb * np.arange(n_boot)[:, None]).ravel()
        # weights[r, b]: how often replicate r drew block b
        self.weights = np.bincount(flat, minlength=n_boot * nb).reshape(n_boot, nb).astype(float)

    def difference(
        self, a: np.ndarray, b: np.ndarray, rows: np.ndarray, mask: np.ndarray | None = None
    ) -> Interval:
        """Interval of ``mean(b − a)`` over the units whose row is in ``mask``.

        Parameters
        ----------
        a, b
            Per-unit values of the two runs (same units).
        rows
            Row of each unit.
        mask
            Rows of the subset (default all).
        """
        keep = np.ones(len(rows), bool) if mask is None else mask[rows]
        d = (np.asarray(b, float) - np.asarray(a, float))[keep]
        blk = self.blocks[rows[keep]]
        if len(d) == 0:
            nan = float("nan")
            return Interval(nan, nan, nan, 0, 0)
        sums = np.bincount(blk, weights=d, minlength=self.n_blocks)
        counts = np.bincount(blk, minlength=self.n_blocks).astype(float)
        num, den = self.weights @ sums, self.weights @ counts
        reps = num[den > 0] / den[den > 0]
        q = (1.0 - self.level) / 2.0
        lo, hi = np.quantile(reps, [q, 1.0 - q]) if len(reps) else (np.nan, np.nan)
        scale = max(1.0, float(np.max(np.abs(a))), float(np.max(np.abs(b))))
        n_blk = int((counts > 0).sum())
        return Interval(float(d.mean()), float(lo), float(hi), int(len(d)), n_blk, 1e-9 * scale)
