"""mapfeat: map-feature pipeline and feature store for learning driving models.

After Hecker, Dai and Van Gool, "Learning Accurate, Comfortable and Human-like Driving"
(2019). The public names of each stage are re-exported here lazily, so that
``import mapfeat`` does not import torch or DuckDB until they are used.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> module that defines it
_EXPORTS: dict[str, str] = {
    "build_graph": "mapfeat.graph",
    "import_edges": "mapfeat.graph",
    "RoadGraph": "mapfeat.graph",
    "GraphConfig": "mapfeat.graph",
    "parse_maxspeed": "mapfeat.graph",
    "simulate": "mapfeat.simulate",
    "SimConfig": "mapfeat.simulate",
    "read_gps": "mapfeat.io",
    "read_can": "mapfeat.io",
    "read_frames": "mapfeat.io",
    "Store": "mapfeat.store",
    "open_store": "mapfeat.store",
    "ingest": "mapfeat.store",
    "match_trace": "mapfeat.match",
    "MatchConfig": "mapfeat.match",
    "MatchResult": "mapfeat.match",
    "match_store": "mapfeat.match",
    "extract_drive": "mapfeat.extract",
    "features_along_route": "mapfeat.extract",
    "ExtractConfig": "mapfeat.extract",
    "extract_store": "mapfeat.extract",
    "TrainConfig": "mapfeat.train",
    "train": "mapfeat.train",
    "evaluate": "mapfeat.evaluate",
    "run_drives": "mapfeat.engine",
    "run_demo": "mapfeat.demo",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'mapfeat' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
