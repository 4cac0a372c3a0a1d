"""Routes: chains of fastest paths between places that cover every road type."""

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


def road_class(way) -> str:
    """The road type a drive must cover: ``highway``, or ``roundabout`` for its ring."""
    return "roundabout" if way.tags.get("junction") == "roundabout" else way.highway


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
        way = town.ways[wi]
        G.add_edge(a, b, length=L, way=wi, cls=road_class(way), time=L / (way.maxspeed / 3.6))
    return G


def plan_route(
    town: Town, G: nx.DiGraph, rng: np.random.Generator, min_length_m: float
) -> list[int]:
    """A chain of fastest paths between random places, at least ``min_length_m`` long.

    The places are nodes of the areas of :data:`DESTINATION_AREAS`. The chain starts at a
    random town node with one of two tours over every road class (the roundabout, the
    primary road to the southern motorway end, the motorway, a ramp, back to town by a
    secondary road), each stop the area's nearest node by time, to keep the tour short.
    The tour may miss a class (a town node on a tertiary street, a motorway entered from
    its rural end): then the chain drives the nearest segment of each class not yet
    covered, so that the first round covers every road type of the town. After that come
    the areas in a random order (re-permuted each round), a random node of each, with a
    random town node after every second area. Where one path ends and the next begins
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
    plan: list[str | int] = []
    failures = stuck = 0
    by_class: dict[str, list[tuple[int, int]]] = {}
    for a, b, c in G.edges(data="cls"):
        by_class.setdefault(c, []).append((a, b))
    covered: set[str] = set()
    top_ups = 0
    n_tour = 0  # tour stops left at the head of ``plan``
    while length < min_length_m:
        if failures > 100:
            raise MapfeatError(f"simulate: no route found from node {cur} (town not connected)")
        if not plan and len(route) == 1:  # first round: a tour over every road class
            plan = list(_FIRST_TOURS[int(rng.integers(len(_FIRST_TOURS)))])
            n_tour = len(plan)
        elif not plan and top_ups < 3 and set(by_class) - covered:
            # end of the tour: drive the nearest segment (start node, end node) of each
            # missed class; again if the way there had no U-turn-free path over it (rare)
            top_ups += 1
            t = nx.single_source_dijkstra_path_length(G, cur, weight="time")
            for c in sorted(set(by_class) - covered):
                a, b = min(by_class[c], key=lambda e: t.get(e[0], np.inf))
                plan += [int(a), int(b)]
            continue
        if not plan:
            order = [DESTINATION_AREAS[i] for i in rng.permutation(len(DESTINATION_AREAS))]
            for k, area in enumerate(order):
                plan += [area, "town"] if k % 2 else [area]
        item = plan.pop(0)
        if isinstance(item, str) and n_tour > 0:
            # a tour stop: the area's nearest place (by time), to keep the tour short
            n_tour -= 1
            t = nx.single_source_dijkstra_path_length(G, cur, weight="time")
            nodes = [n for n in town.anchors[item] if n != cur and n in t]
            dest = int(min(nodes, key=t.__getitem__)) if nodes else cur
        elif isinstance(item, str):
            nodes = town.anchors[item]
            dest = int(nodes[rng.integers(len(nodes))])
        else:  # a node given by the top-up
            dest = item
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
            covered.add(G[a][b]["cls"])
        route.extend(path[1:])
        prev = path[-2]
        cur = dest
    return route
