"""Reader and scorer for the Kubička et al. (2015) map-matching dataset.

Each track folder ``N/`` holds tab-separated ``N.nodes`` (lon, lat; node id = line),
``N.arcs`` (from, to; arc id = line), ``N.track`` (lon, lat, t seconds) and ``N.route``
(the true arc ids, in order). The score is Newson & Krumm's route mismatch fraction on
arc ids, scored as follows: arcs with identical endpoint coordinates
count as one arc, an arc repeated back to back in the matched path is one traversal, and
both routes are multisets (loops count).

The road graph of a track comes from the graph package
(``mapfeat.graph.kubicka.kubicka_to_graph``: one directed edge per arc, ``edge_id`` =
arc id); this module reads the trace and the true route and scores a match.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from mapfeat.errors import InputError

__all__ = ["KubickaTrack", "read_kubicka", "route_correct", "haversine_m"]

_R = 6371008.8


@dataclass(frozen=True)
class KubickaTrack:
    """One track of the dataset.

    Attributes
    ----------
    name
        The folder name (e.g. ``"00000000"``).
    nodes
        ``(N, 2)`` lon, lat.
    arcs
        ``(E, 2)`` from, to node ids.
    trace
        DataFrame ``ts`` (datetime64[us, UTC], from 1970-01-01 + t), ``lat``, ``lon``.
    route
        The true arc ids in driving order.
    """

    name: str
    nodes: np.ndarray
    arcs: np.ndarray
    trace: pd.DataFrame
    route: np.ndarray


def _load(path: Path, dtype, cols: int) -> np.ndarray:
    try:
        a = np.loadtxt(path, dtype=dtype, ndmin=2, delimiter="\t")
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read: {exc}") from None
    if a.size == 0:
        return a.reshape(0, cols)
    if a.shape[1] < cols:
        raise InputError(f"{path}: expected {cols} tab-separated columns, got {a.shape[1]}")
    return a[:, :cols]


def read_kubicka(folder: str | Path) -> KubickaTrack:
    """Read one track folder.

    Parameters
    ----------
    folder
        The ``N/`` folder.

    Returns
    -------
    KubickaTrack
        The track.
    """
    folder = Path(folder)
    name = folder.name
    nodes = _load(folder / f"{name}.nodes", np.float64, 2)
    arcs = _load(folder / f"{name}.arcs", np.int64, 2)
    tr = _load(folder / f"{name}.track", np.float64, 3)
    route = _load(folder / f"{name}.route", np.int64, 1)[:, 0]
    ts = pd.to_datetime(np.round(tr[:, 2] * 1e6).astype(np.int64), unit="us", utc=True)
    trace = pd.DataFrame({"ts": ts, "lat": tr[:, 1], "lon": tr[:, 0]})
    return KubickaTrack(name, nodes, arcs, trace, route)


def haversine_m(lon1, lat1, lon2, lat2) -> np.ndarray:
    """Great-circle distance in metres (spherical Earth, R = 6371008.8 m).

    Parameters
    ----------
    lon1, lat1, lon2, lat2
        Degrees, broadcastable arrays.

    Returns
    -------
    numpy.ndarray
        Distances in metres.
    """
    lon1, lat1, lon2, lat2 = (
        np.radians(np.asarray(v, dtype=np.float64)) for v in (lon1, lat1, lon2, lat2)
    )
    a = (
        np.sin((lat2 - lat1) / 2) ** 2
        + np.cos(lat1) * np.cos(lat2) * np.sin((lon2 - lon1) / 2) ** 2
    )
    return 2 * _R * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))


def route_correct(track: KubickaTrack, matched_arcs) -> float:
    """Newson–Krumm route correctness ``max(0, 1 - (d- + d+) / d0)`` of a matched path.

    Parameters
    ----------
    track
        The track (its nodes, arcs and true route).
    matched_arcs
        Arc ids of the matched path, in order (segments concatenated).

    Returns
    -------
    float
        The correct fraction in [0, 1].
    """
    nodes, arcs = track.nodes, track.arcs
    p = nodes[arcs[:, 0]]
    q = nodes[arcs[:, 1]]
    length = haversine_m(p[:, 0], p[:, 1], q[:, 0], q[:, 1])
    # arcs with identical endpoint coordinates are one arc: canonical = first such arc
    key = np.ascontiguousarray(np.column_stack([p, q])).view(np.dtype((np.void, 32))).ravel()
    _, first_idx, inv = np.unique(key, return_index=True, return_inverse=True)
    canon = first_idx[inv.ravel()]

    def seq(ids) -> list[int]:
        ids = np.asarray(ids, dtype=np.int64)
        ids = ids[(ids >= 0) & (ids < len(arcs))]
        c = canon[ids]
        if len(c) == 0:
            return []
        keep = np.ones(len(c), dtype=bool)
        keep[1:] = c[1:] != c[:-1]
        return c[keep].tolist()

    truth = Counter(seq(track.route))
    match = Counter(seq(matched_arcs))
    d0 = float(sum(length[a] * n for a, n in truth.items()))
    if d0 <= 0:
        return 1.0 if not match else 0.0
    dminus = sum(length[a] * n for a, n in (truth - match).items())
    dplus = sum(length[a] * n for a, n in (match - truth).items())
    return max(0.0, 1.0 - (dminus + dplus) / d0)
