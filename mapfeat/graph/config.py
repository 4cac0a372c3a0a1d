"""Configuration of the road-graph stage: drivable classes and speed-limit defaults."""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = [
    "GraphConfig",
    "DRIVABLE_HIGHWAYS",
    "DEFAULT_SPEED_KMH",
    "FALLBACK_SPEED_KMH",
    "NO_LIMIT_KMH",
]

#: Drivable OSM ``highway`` classes kept by default (``service`` needs ``--service``).
DRIVABLE_HIGHWAYS: tuple[str, ...] = (
    "motorway",
    "motorway_link",
    "trunk",
    "trunk_link",
    "primary",
    "primary_link",
    "secondary",
    "secondary_link",
    "tertiary",
    "tertiary_link",
    "unclassified",
    "residential",
    "living_street",
    "road",
)

#: Speed limit (km/h) assumed for an edge whose ``maxspeed`` is missing or unparsable,
#: by OSM ``highway`` class. Round values of the classes the paper bins limits into
#: (30/50/80/120); urban-leaning where a class is used both in and out of towns.
DEFAULT_SPEED_KMH: tuple[tuple[str, float], ...] = (
    ("motorway", 120.0),
    ("motorway_link", 80.0),
    ("trunk", 100.0),
    ("trunk_link", 80.0),
    ("primary", 80.0),
    ("primary_link", 50.0),
    ("secondary", 50.0),
    ("secondary_link", 50.0),
    ("tertiary", 50.0),
    ("tertiary_link", 50.0),
    ("unclassified", 50.0),
    ("residential", 50.0),
    ("living_street", 20.0),
    ("road", 50.0),
    ("service", 20.0),
)

#: Default for a class not in :data:`DEFAULT_SPEED_KMH` (or an edge without ``highway``).
FALLBACK_SPEED_KMH: float = 50.0

#: Speed limit used for ``maxspeed=none`` (no legal limit): the German advisory 130 km/h.
NO_LIMIT_KMH: float = 130.0


@dataclass(frozen=True)
class GraphConfig:
    """How a road graph is built.

    Parameters
    ----------
    service
        Also keep ``highway=service`` roads (CLI ``--service``).
    highways
        The drivable ``highway`` classes kept (``service`` is added when ``service``).
    default_speeds
        ``(highway, km/h)`` pairs: the speed limit of an edge without a usable
        ``maxspeed`` tag.
    fallback_speed_kmh
        Speed limit for a class missing from ``default_speeds``.
    no_limit_kmh
        Speed limit used where ``maxspeed=none`` (``maxspeed_kmh`` keeps ``inf``).
    split_at_tagged_nodes
        Make every traffic signal, crossing, give-way and stop node on a kept way a
        graph node (an edge endpoint), so that the node tables carry them.
    progress
        Show a tqdm progress bar on stderr while reading big files.
    """

    service: bool = False
    highways: tuple[str, ...] = DRIVABLE_HIGHWAYS
    default_speeds: tuple[tuple[str, float], ...] = DEFAULT_SPEED_KMH
    fallback_speed_kmh: float = FALLBACK_SPEED_KMH
    no_limit_kmh: float = NO_LIMIT_KMH
    split_at_tagged_nodes: bool = True
    progress: bool = field(default=True, compare=False)

    def kept_highways(self) -> frozenset[str]:
        """The set of ``highway`` values that are drivable under this config."""
        kept = set(self.highways)
        if self.service:
            kept.add("service")
        return frozenset(kept)

    def speed_defaults(self) -> dict[str, float]:
        """``default_speeds`` as a dict (``highway`` -> km/h)."""
        return {k: float(v) for k, v in self.default_speeds}
