"""Human-likeness score ``H`` (paper Sec. 4.2.3).

Human manoeuvres are windows of ``h_window`` consecutive samples (0.5 s at 0.1 s, one
window starting at every step) of steering ``s`` and speed ``v`` from the evaluation set.
Each window is the vector ``(s_1..s_W, v_1..v_W)`` with ``s`` and ``v`` z-scored with the
mean and standard deviation of the human values of all windows (one mean and one scale
per signal, not per position, so that a window keeps its shape). KMeans (scikit-learn,
``h_clusters`` clusters, fixed seed) is fitted on the human windows. A model window (the
predicted ``s``, ``v`` on the same rows, scaled with the *human* statistics) is
human-like when the fitted KMeans puts it in the same cluster as the human window at the
same time. ``H`` is the percentage of human-like windows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapfeat.evaluate.config import DEFAULT_CONFIG, EvalConfig
from mapfeat.evaluate.metrics import Prepared

__all__ = [
    "HumanClusters",
    "window_starts",
    "window_matrix",
    "fit_human_clusters",
    "human_likeness",
]


def window_starts(seq: np.ndarray, width: int) -> np.ndarray:
    """Start rows of every window of ``width`` consecutive rows inside one sequence.

    Parameters
    ----------
    seq
        Sequence id per row (non-decreasing).
    width
        Window length in rows.

    Returns
    -------
    numpy.ndarray
        int64 start indices.
    """
    n = len(seq)
    if n < width:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(seq[: n - width + 1] == seq[width - 1 :]).astype(np.int64)


def window_matrix(s: np.ndarray, v: np.ndarray, starts: np.ndarray, width: int) -> np.ndarray:
    """Stack the windows ``(s[i:i+W], v[i:i+W])`` for every start ``i``.

    Parameters
    ----------
    s, v
        Signals (already scaled).
    starts
        Window start rows.
    width
        Window length.

    Returns
    -------
    numpy.ndarray
        float64 array of shape (len(starts), 2 * width).
    """
    idx = starts[:, None] + np.arange(width)[None, :]
    return np.hstack([s[idx], v[idx]]).astype(np.float64)


@dataclass(frozen=True)
class HumanClusters:
    """A KMeans fitted on the human windows of an evaluation set.

    Attributes
    ----------
    kmeans
        The fitted ``sklearn.cluster.KMeans``.
    s_mean, s_std, v_mean, v_std
        Scaling of steering and speed (human statistics).
    starts
        Window start rows in the prepared table it was fitted on.
    width
        Window length.
    human_labels
        Cluster of every human window.
    """

    kmeans: object
    s_mean: float
    s_std: float
    v_mean: float
    v_std: float
    starts: np.ndarray
    width: int
    human_labels: np.ndarray

    def labels(self, s: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Cluster of the windows (at ``starts``) of the raw signals ``s``, ``v``."""
        if len(self.starts) == 0:
            return np.zeros(0, dtype=np.int64)
        x = window_matrix(
            (s - self.s_mean) / self.s_std, (v - self.v_mean) / self.v_std, self.starts, self.width
        )
        return self.kmeans.predict(x)


def fit_human_clusters(prep: Prepared, config: EvalConfig = DEFAULT_CONFIG) -> HumanClusters:
    """Fit the KMeans of ``H`` on the human windows of a prepared evaluation set.

    Parameters
    ----------
    prep
        Prepared predictions (the human values are ``steering_true``, ``speed_true``).
    config
        Window length, cluster count and seed.

    Returns
    -------
    HumanClusters
        The fitted clustering. With fewer distinct human windows than
        ``config.h_clusters``, the cluster count drops to their number.
    """
    from sklearn.cluster import KMeans

    s = prep.df["steering_true"].to_numpy(np.float64)
    v = prep.df["speed_true"].to_numpy(np.float64)
    w = config.h_window
    starts = window_starts(prep.seq, w)
    rows = np.unique((starts[:, None] + np.arange(w)[None, :]).ravel()) if len(starts) else starts
    s_mean, v_mean = (float(s[rows].mean()), float(v[rows].mean())) if len(rows) else (0.0, 0.0)
    s_std = float(s[rows].std()) if len(rows) else 1.0
    v_std = float(v[rows].std()) if len(rows) else 1.0
    s_std = s_std if s_std > 1e-9 else 1.0
    v_std = v_std if v_std > 1e-9 else 1.0
    if len(starts) == 0:
        return HumanClusters(None, s_mean, s_std, v_mean, v_std, starts, w, starts)
    x = window_matrix((s - s_mean) / s_std, (v - v_mean) / v_std, starts, w)
    k = int(min(config.h_clusters, len(np.unique(np.round(x, 9), axis=0))))
    km = KMeans(n_clusters=k, random_state=config.h_seed, n_init=config.h_n_init)
    labels = km.fit_predict(x)
    return HumanClusters(km, s_mean, s_std, v_mean, v_std, starts, w, labels)


def human_likeness(
    prep: Prepared,
    clusters: HumanClusters,
    mask: np.ndarray | None = None,
    pred_cols: tuple[str, str] = ("steering_pred", "speed_pred"),
) -> dict[str, float]:
    """``H`` (%) of the model windows against the human windows.

    Parameters
    ----------
    prep
        Prepared predictions, the same table ``clusters`` was fitted on.
    clusters
        Human clustering from :func:`fit_human_clusters`.
    mask
        Rows of the subset; a window counts when its centre row is in it.
    pred_cols
        Columns holding the model's steering and speed.

    Returns
    -------
    dict
        ``H`` (percent) and ``n_windows``.
    """
    if len(clusters.starts) == 0:
        return {"H": float("nan"), "n_windows": 0}
    s = prep.df[pred_cols[0]].to_numpy(np.float64)
    v = prep.df[pred_cols[1]].to_numpy(np.float64)
    same = clusters.labels(s, v) == clusters.human_labels
    if mask is not None:
        same = same[mask[clusters.starts + clusters.width // 2]]
    h = float(100.0 * same.mean()) if len(same) else float("nan")
    return {"H": h, "n_windows": int(len(same))}
