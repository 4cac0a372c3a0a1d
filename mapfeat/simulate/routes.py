"""Routes: chains of fastest paths between random places that cover every road type."""

from __future__ import annotations

import networkx as nx
import numpy as np

from mapfeat.errors import MapfeatError
from mapfeat.simulate.town import Town

__all__ = ["road_network", "plan_route", "DESTINATION_AREAS"]

#: Areas visited in random order, a place in town after every second one.
DESTINATION_AREAS = ("rural_a", "rural_b", "rural_c", "motorway", "link", "roundabout")
# The first round of every drive: one of two tours that take every road class (town
# streets, roundabout, primary, motorway, ramps, secondary) within about ten minutes.
_FIRST_TOURS = (
    ("roundabout", "rural_c", "motorway", "link", "rural_a", "town", "rural_b", "town"),
    ("roundabout", "rural_c", "motorway", "link", "rural_b", "town", "rural_a", "town"),
)


def road_network(town: Town) -> nx.DiGraph:
    """The node-level drivable network of ``town``.

    Returns
    -------
    networkx.DiGraph
        Nodes are OSM node ids; one edge per drivable way segment with ``length`` (m),
        ``way`` (index into ``town.ways``) and ``time`` (s at the speed limit).
    """
    G = nx.DiGraph()
    for a, b, wi in town.directed_segments():
        L = float(np.hypot(*(town.pos([b])[0] - town.pos([a])[0])))
        G.add_edge(a, b, length=L, way=wi, time=L / (town.ways[wi].maxspeed / 3.6))
    return G


def plan_route(
    town: Town, G: nx.DiGraph, rng: np.random.Generator, min_length_m: float
) -> list[int]:
    """A chain of fastest paths between random places, at least ``min_length_m`` long.

    The places are nodes of the areas of :data:`DESTINATION_AREAS`: first one of two
    tours over every road class (the roundabout, the primary road to the southern
    motorway end, the motorway, a ramp, back to town by a secondary road), then the areas in a random
    order (re-permuted each round) with a random town node after every second area. Where one path ends and the next begins
    the car may not turn back onto the segment it came on (no U-turns).

    Parameters
    ----------
    town
        The town.
    G
        Its :func:`road_network`.
    rng
        Random source.
    min_length_m
        Stop adding paths once the chain is this long.

    Returns
    -------
    list of int
        OSM node ids in driving order; consecutive ids are a way segment.
    """
    town_nodes = town.anchors["town"]
    cur = int(town_nodes[rng.integers(len(town_nodes))])
    route = [cur]
    length = 0.0
    prev = None
    plan: list[str] = []
    failures = stuck = 0
    while length < min_length_m:
        if failures > 100:
            raise MapfeatError(f"simulate: no route found from node {cur} (town not connected)")
        if not plan and len(route) == 1:  # first round: a tour over every road class
            plan = list(_FIRST_TOURS[int(rng.integers(len(_FIRST_TOURS)))])
        elif not plan:
            order = [DESTINATION_AREAS[i] for i in rng.permutation(len(DESTINATION_AREAS))]
            for k, area in enumerate(order):
                plan += [area, "town"] if k % 2 else [area]
        area = plan.pop(0)
        nodes = town.anchors[area]
        dest = int(nodes[rng.integers(len(nodes))])
        if dest == cur:
            continue

        def weight(u, v, d, _cur=cur, _prev=prev):
            return None if (u == _cur and v == _prev) else d["time"]

        try:
            # Stuck 10 times at one node: its only way out is back (a dead end), where a
            # driver does turn round.
            path = nx.shortest_path(G, cur, dest, weight="time" if stuck >= 10 else weight)
        except nx.NetworkXNoPath:
            failures += 1
            stuck += 1
            continue
        stuck = 0
        for a, b in zip(path[:-1], path[1:], strict=True):
            length += G[a][b]["length"]
        route.extend(path[1:])
        prev = path[-2]
        cur = dest
    return route
