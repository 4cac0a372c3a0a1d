"""The shared Kubička et al. (2015) road snippets as an edges table for ``import_edges``.

``N/N.nodes`` (lon, lat; node id = 0-based line) and ``N/N.arcs`` (from, to; arc id =
0-based line) become one edge per arc: ``edge_id`` = arc id, ``oneway`` true (arcs are
already directed; a two-way road is two opposite arcs, paired as twins by
``RoadGraph.from_tables``), a straight two-point geometry.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mapfeat.errors import InputError

__all__ = ["read_kubicka_graph", "kubicka_to_graph"]


def _table(path: Path, dtype, cols: int) -> np.ndarray:
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        a = np.loadtxt(path, dtype=dtype, ndmin=2, delimiter="\t")
    except ValueError as exc:
        raise InputError(f"{path}: not {cols} tab-separated columns ({exc})") from None
    if a.size and a.shape[1] < cols:
        raise InputError(f"{path}: expected {cols} tab-separated columns, got {a.shape[1]}")
    return a[:, :cols].reshape(-1, cols)


def read_kubicka_graph(track_dir: str | os.PathLike):
    """Edges and nodes tables of one Kubička track folder.

    Parameters
    ----------
    track_dir
        The folder ``N/`` holding ``N.nodes`` and ``N.arcs``.

    Returns
    -------
    tuple of pandas.DataFrame
        ``(edges, nodes)``: edges with ``edge_id`` (arc id), ``u``, ``v``, ``oneway``
        (true), ``highway`` (None) and ``geometry`` (shapely LineStrings); nodes with
        ``node_id``, ``lon``, ``lat``.

    Raises
    ------
    InputError
        Missing or malformed files, or an arc naming a node that does not exist.
    """
    import pandas as pd
    import shapely

    d = Path(track_dir)
    name = d.name
    nodes = _table(d / f"{name}.nodes", np.float64, 2)
    arcs = _table(d / f"{name}.arcs", np.int64, 2)
    bad = np.flatnonzero((arcs < 0).any(axis=1) | (arcs >= len(nodes)).any(axis=1))
    if bad.size:
        raise InputError(f"{d / f'{name}.arcs'}: line {int(bad[0]) + 1}: node id out of range")
    u, v = arcs[:, 0], arcs[:, 1]
    coords = np.stack([nodes[u], nodes[v]], axis=1)
    edges = pd.DataFrame(
        {
            "edge_id": np.arange(len(arcs), dtype=np.int64),
            "u": u,
            "v": v,
            "oneway": np.ones(len(arcs), dtype=bool),
            "highway": np.full(len(arcs), None, dtype=object),
            "geometry": shapely.linestrings(coords) if len(arcs) else np.empty(0, dtype=object),
        }
    )
    nodes_df = pd.DataFrame(
        {"node_id": np.arange(len(nodes), dtype=np.int64), "lon": nodes[:, 0], "lat": nodes[:, 1]}
    )
    return edges, nodes_df


def kubicka_to_graph(track_dir: str | os.PathLike):
    """The ``RoadGraph`` of one Kubička track folder (edge id = arc id).

    Parameters
    ----------
    track_dir
        The folder ``N/``.

    Returns
    -------
    RoadGraph
        The graph; ``edge_id`` equals the arc id for every arc, and every arc is one
        edge: the dataset's ground truth is a sequence of arc ids, so arcs are not cut
        (a few arcs are exact duplicates of others; none starts where it ends).
    """
    from mapfeat.graph.roadgraph import RoadGraph

    edges, nodes = read_kubicka_graph(track_dir)
    return RoadGraph.from_tables(edges, nodes, split_loops=False, source=str(track_dir))
