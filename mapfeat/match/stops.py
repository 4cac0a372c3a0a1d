"""Stops placed before stop nodes: a car waits before a signal, a sign or a crossing.

Shared by the matcher (its along-route fit, from the fit's own speed) and the extractor
(its 0.1 s grid, from CAN speed)."""

from __future__ import annotations

import numpy as np

__all__ = ["stop_before_nodes", "stop_nodes"]

#: The node tags a car waits before.
STOP_TAGS = ("node_traffic_signals", "node_give_way", "node_stop", "node_crossing")


def stop_nodes(graph, nodes: np.ndarray | None = None) -> np.ndarray:
    """Whether each node is one a car waits before: a signal, a give-way or stop sign,
    or a crossing.

    Parameters
    ----------
    graph
        The road graph.
    nodes
        Node indices to look up (``None``: every node of the graph).

    Returns
    -------
    numpy.ndarray
        bool per node.
    """
    sel = slice(None) if nodes is None else nodes
    out = np.asarray(getattr(graph, STOP_TAGS[0]), dtype=bool)[sel]
    for name in STOP_TAGS[1:]:
        out = out | np.asarray(getattr(graph, name), dtype=bool)[sel]
    return out


def stop_before_nodes(
    t_grid: np.ndarray,
    s_grid: np.ndarray,
    v_grid: np.ndarray,
    node_s: np.ndarray,
    snap_m: float,
    gap_m: float = 1.0,
    ramp_s: float = 3.0,
    v_stop: float = 0.3,
    min_stop_s: float = 1.0,
) -> np.ndarray:
    """Move stops that the position estimate puts just past a stop node back before it.

    A car waits *before* a signal, a give-way or stop sign or a crossing, never on it. The
    GPS bias (metres, correlated over a minute) cannot be averaged away, so a stop at the
    line is estimated past the node about half of the time, and the distance to the next
    such node then jumps to the following one. Where CAN says the car stands
    (speed < ``v_stop`` for ``min_stop_s`` or longer) and the estimate lies less than
    ``snap_m`` past a stop node, with no other stop node within ``snap_m`` ahead (it may
    be waiting for that one), the stop is placed ``gap_m`` before the node. The shift
    fades linearly over ``ramp_s`` seconds before and after the stop; the result is made
    non-decreasing again (a reverse running minimum: never ahead of a later position).

    Parameters
    ----------
    t_grid, s_grid, v_grid
        Grid times (s), along-route distances (m) and CAN speeds (m/s, NaN: unknown).
    node_s
        Along-route distances of the route's stop nodes, sorted.
    snap_m
        Largest distance past a node that is taken as an error of the estimate.
    gap_m
        Where the car stands before the node.
    ramp_s
        Fade of the shift before and after the stop.
    v_stop, min_stop_s
        What counts as standing.

    Returns
    -------
    numpy.ndarray
        The corrected distances (``s_grid`` where nothing applies).
    """
    t = np.asarray(t_grid, np.float64)
    s = np.asarray(s_grid, np.float64)
    node_s = np.asarray(node_s, np.float64)
    if len(s) < 2 or len(node_s) == 0 or snap_m <= 0:
        return s
    still = np.nan_to_num(np.asarray(v_grid, np.float64), nan=np.inf) < v_stop
    edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(np.int8), [0]])))
    starts, ends = edges[::2], edges[1::2] - 1  # inclusive runs of standing
    corr = np.zeros(len(s))
    for a, b in zip(starts, ends, strict=True):
        if t[b] - t[a] < min_stop_s:
            continue
        s_stop = float(np.median(s[a : b + 1]))
        j = int(np.searchsorted(node_s, s_stop, side="right")) - 1
        if j < 0 or s_stop - node_s[j] >= snap_m:
            continue
        if j + 1 < len(node_s) and node_s[j + 1] - s_stop < snap_m:
            continue  # another stop node close ahead: it may be the one waited for
        delta = node_s[j] - gap_m - s_stop
        if delta >= 0:
            continue
        # the shift: delta on the stop, fading linearly to 0 over ramp_s either side
        w = np.clip(1.0 - np.maximum(t[a] - t, t - t[b]) / ramp_s, 0.0, 1.0)
        corr = np.minimum(corr, delta * w)
    if not corr.any():
        return s
    return np.minimum.accumulate((s + corr)[::-1])[::-1]
