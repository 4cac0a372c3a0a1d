"""Matching one GPS trace onto a ``RoadGraph``: observe, decode the lattice, place.

The phases live in :mod:`mapfeat.match.observe` (fixes, candidates, σ_z, dead
reckoning, the HMM's steps), :mod:`mapfeat.match.lattice` (emission, transitions,
Viterbi and forward–backward, the route, the reason of every break) and
:mod:`mapfeat.match.place` (every fix along the route, ``prob``); each hands the next a
frozen record. This module only runs them in order.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pandas as pd

from mapfeat.errors import EmptyGraphError
from mapfeat.match.config import MatchConfig, MatchResult
from mapfeat.match.lattice import Lattice
from mapfeat.match.observe import observe
from mapfeat.match.place import empty_matched, matched_frame, place, route_frame
from mapfeat.match.routing import LineGraph
from mapfeat.match.stops import stop_nodes

__all__ = ["Matcher", "match_trace"]


def match_trace(
    graph, trace: pd.DataFrame, config: MatchConfig | None = None, can: pd.DataFrame | None = None
) -> MatchResult:
    """Map-match one GPS trace (Newson & Krumm HMM with Viterbi and posteriors).

    Parameters
    ----------
    graph
        A ``mapfeat.graph.RoadGraph``.
    trace
        Fixes with ``ts`` (datetime64, UTC), ``lat``, ``lon`` (WGS84 degrees) and
        optionally ``accuracy_m`` and ``speed_kmh`` (the GPS's own speed: an odometer
        when there is no ``can``). Order and duplicates are allowed: fixes are matched
        in time order (stable) and reported in input order. A fix with NaN/NaT or out of
        range coordinates, or with no road within its search radius, is reported with a
        NULL ``edge_id``.
    config
        Matcher parameters (default ``MatchConfig()``).
    can
        The drive's CAN log (``ts``, ``speed_kmh``, optionally ``steering_deg``). Dead
        reckoning from it places the fixes along the matched route
        (``MatchConfig.odometry``; :mod:`mapfeat.match.odometry`); the route itself is
        the HMM's either way.

    Returns
    -------
    MatchResult
        ``matched`` (one row per input fix) and ``route`` (edges driven per segment).

    Raises
    ------
    EmptyGraphError
        If the graph has no edge.
    InputError
        If ``trace`` lacks the ``ts``, ``lat`` or ``lon`` column, or ``can`` its ``ts`` or
        ``speed_kmh``.
    """
    return Matcher(graph, config).match(trace, can)


class Matcher:
    """A matcher bound to one graph: the turn graph is built once, reused per trace.

    Parameters
    ----------
    graph
        A ``mapfeat.graph.RoadGraph``.
    config
        Matcher parameters.

    Raises
    ------
    EmptyGraphError
        If the graph has no edge.
    """

    def __init__(self, graph, config: MatchConfig | None = None) -> None:
        if len(getattr(graph, "edge_u", ())) == 0:
            raise EmptyGraphError("the road graph has no edge: nothing to match onto")
        config = MatchConfig() if config is None else config
        self.graph = graph
        self.config = config
        self.lines = LineGraph.from_graph(graph, config.transition.uturn_penalty_m)
        self.lattice = Lattice(graph, self.lines, config)
        self.edge_len = self.lattice.edge_len
        self.stop_node = stop_nodes(graph)  # nodes a car waits before
        self.edge_ids = np.asarray(graph.edge_id, dtype=np.int64)
        # the nodes' lon/lat box, for the swapped-columns check of every trace (a pass
        # over every node: 6 ms a trace on a 150,000-edge graph)
        ll = np.asarray(graph.node_lonlat, dtype=np.float64)
        self._lonlat_box = (ll.min(axis=0), ll.max(axis=0)) if len(ll) else None
        # the geometry's box in the projection: the off-map check, and prob near the
        # graph's boundary (roads beyond it are not in the graph)
        gxy = np.asarray(graph.geom_xy, dtype=np.float64)
        self.extent = (*gxy.min(axis=0), *gxy.max(axis=0)) if len(gxy) else None
        # build the graph's spatial index for the default radius now, once per matcher
        gxy = np.asarray(graph.geom_xy[:1], dtype=np.float64)
        graph.nearest_edges(gxy[:, 0], gxy[:, 1], config.candidates.search_radius_m, k=1)

    def match(self, trace: pd.DataFrame, can: pd.DataFrame | None = None) -> MatchResult:
        """Match one trace; see :func:`match_trace`.

        Parameters
        ----------
        trace
            The fixes.
        can
            The drive's CAN log, or ``None``.

        Returns
        -------
        MatchResult
            The matched fixes and the route.
        """
        t0 = time.perf_counter()
        obs = observe(self.graph, trace, can, self.config, self._lonlat_box, self.extent)
        t1 = time.perf_counter()
        dec = self.lattice.decode(obs)
        t2 = time.perf_counter()
        stats = {
            "fixes": obs.fixes.n,
            "valid": obs.fixes.m,
            "with_candidates": int(obs.cands.has.sum()),
            "kept": len(obs.steps.kept),
            "sigma_z": obs.sigma,
            "parked": obs.parked,
            "matched_share": int(obs.cands.has.sum()) / max(obs.fixes.m, 1),
        }
        timing = {"candidates_s": t1 - t0, "routing_s": t2 - t1, "viterbi_s": 0.0}
        if dec is None:
            matched = empty_matched(trace, obs.fixes.n)
            stats.update(beta=math.nan, segments=0, unmatched=obs.fixes.n, warnings=[])
            return MatchResult(matched, route_frame([], []), {**stats, **timing, "output_s": 0.0})
        pl = place(self.graph, self.edge_len, self.stop_node, self.config, obs, dec, self.extent)
        matched = matched_frame(self.graph, self.edge_ids, trace, obs, pl, dec.break_reason)
        stats.update(outliers=dec.outliers + obs.jumps, kept=len(dec.steps.kept))
        if pl.can_offset is not None:
            stats["can_clock_offset"] = pl.can_offset
        stats["warnings"] = [*obs.notes, *pl.notes]
        stats.update(
            beta=dec.beta,
            segments=len(dec.routes),
            unmatched=int(matched["edge_id"].isna().sum()),
            **timing,
            output_s=time.perf_counter() - t2,
        )
        return MatchResult(matched, route_frame(dec.routes, self.edge_ids), stats)
