"""Simulator: a synthetic town (``town.osm``) and human-like drives with ground truth.

See ``docs/simulate.md`` for the town, the driver model and its parameters, the
sensors and the truth files.
"""

from __future__ import annotations

from mapfeat.simulate.config import SimConfig
from mapfeat.simulate.core import simulate
from mapfeat.simulate.town import Town, build_town, write_osm

__all__ = ["simulate", "SimConfig", "Town", "build_town", "write_osm"]
