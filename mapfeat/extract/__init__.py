"""The 15 navigation-map features (docs/features.md) on the 0.1 s grid.

:func:`features_along_route` is the pure core (route edges + along-route distances →
features); :func:`extract_drive` turns one drive's matched fixes (and CAN speed) into the
0.1 s grid, point in time by default (:func:`causal_matched` gives its fixes); :func:`extract_store` runs it over a feature store. Definitions:
``docs/features.md``.
"""

from __future__ import annotations

from mapfeat.extract.causal import causal_matched
from mapfeat.extract.config import (
    FEATURE_COLUMNS,
    FUTURE_HEADING_M,
    MODES,
    OUTPUT_COLUMNS,
    ExtractConfig,
)
from mapfeat.extract.drive import extract_drive
from mapfeat.extract.features import features_along_route
from mapfeat.extract.route import RouteGeometry, build_route

__all__ = [
    "features_along_route",
    "extract_drive",
    "extract_store",
    "causal_matched",
    "MODES",
    "ExtractConfig",
    "FEATURE_COLUMNS",
    "OUTPUT_COLUMNS",
    "FUTURE_HEADING_M",
    "RouteGeometry",
    "build_route",
]


def __getattr__(name: str):
    if name == "extract_store":  # imports the store lazily
        from mapfeat.extract.store_job import extract_store

        return extract_store
    raise AttributeError(f"module 'mapfeat.extract' has no attribute {name!r}")
