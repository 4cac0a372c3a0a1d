"""Road graph: OSM or external edges -> directed graph folder; in-memory ``RoadGraph``.

See ``docs/graph.md`` for the folder layout, every column, the oneway and maxspeed rules
and the edge-id rule of imports.
"""

from __future__ import annotations

from mapfeat.graph.config import GraphConfig
from mapfeat.graph.edges import import_edges, import_graphml, read_edges_file
from mapfeat.graph.kubicka import read_kubicka_graph
from mapfeat.graph.maxspeed import parse_maxspeed
from mapfeat.graph.osm import build_graph
from mapfeat.graph.roadgraph import Candidates, RoadGraph

__all__ = [
    "RoadGraph",
    "Candidates",
    "GraphConfig",
    "build_graph",
    "import_edges",
    "import_graphml",
    "read_edges_file",
    "read_kubicka_graph",
    "parse_maxspeed",
]
