"""Parsing of the OSM ``maxspeed`` tag into km/h.

Accepted forms (OSM wiki, Key:maxspeed): a number (km/h), a number with a unit
(``km/h``, ``kmh``, ``kph``, ``mph``, ``knots``), the implicit national values
``CC:zone`` (``CH:urban``, ``DE:rural``, ``FR:motorway``, ``GB:nsl_single``,
``DE:zone30``, ``DE:zone:30``, …), ``walk`` and ``none``. Several values separated by
``;`` (per lane) give the first; a conditional part after ``@`` is dropped (the
``maxspeed:conditional`` key is never read). Anything else (``signals``, ``variable``,
typos) is unknown: NaN.
"""

from __future__ import annotations

import math
import re

__all__ = [
    "parse_maxspeed",
    "NATIONAL_DEFAULTS_KMH",
    "GENERIC_ZONE_KMH",
    "WALK_KMH",
    "MPH",
    "KNOT",
]

#: km per statute mile and per nautical mile.
MPH = 1.609344
KNOT = 1.852

#: ``maxspeed=walk`` (walking pace), km/h.
WALK_KMH = 5.0

_INF = math.inf

#: Implicit national limits in km/h (``inf``: no limit). Sources: OSM wiki "Default
#: speed limits" via westnordost/osm-legal-default-speeds (OSM wiki, "Key:maxspeed");
#: values marked in docs/graph.md as representative where a country varies by region.
NATIONAL_DEFAULTS_KMH: dict[str, dict[str, float]] = {
    "CH": {
        "urban": 50,
        "rural": 80,
        "motorway": 120,
        "trunk": 100,
        "motorroad": 100,
        "living_street": 20,
    },
    "DE": {
        "urban": 50,
        "rural": 100,
        "motorway": _INF,
        "trunk": 100,
        "motorroad": 100,
        "living_street": WALK_KMH,
        "bicycle_road": 30,
    },
    "AT": {
        "urban": 50,
        "rural": 100,
        "motorway": 130,
        "trunk": 100,
        "motorroad": 100,
        "living_street": WALK_KMH,
    },
    "FR": {
        "urban": 50,
        "rural": 80,
        "motorway": 130,
        "trunk": 110,
        "motorroad": 110,
        "living_street": 20,
    },
    "IT": {
        "urban": 50,
        "rural": 90,
        "motorway": 130,
        "trunk": 110,
        "motorroad": 110,
        "living_street": 20,
    },
    "GB": {
        "urban": 30 * MPH,
        "rural": 60 * MPH,
        "motorway": 70 * MPH,
        "trunk": 70 * MPH,
        "nsl_single": 60 * MPH,
        "nsl_dual": 70 * MPH,
        "nsl_restricted": 30 * MPH,
        "living_street": 20 * MPH,
    },
    "US": {
        "urban": 25 * MPH,
        "rural": 55 * MPH,
        "motorway": 65 * MPH,
        "trunk": 55 * MPH,
        "living_street": 15 * MPH,
    },
    "FI": {"urban": 50, "rural": 80, "motorway": 120, "trunk": 100, "living_street": 20},
}

#: Fallback for a country code not in the table (OSRM ``car.lua``): urban 50, rural 90,
#: trunk 110, motorway 130.
GENERIC_ZONE_KMH: dict[str, float] = {
    "urban": 50,
    "rural": 90,
    "trunk": 110,
    "motorroad": 110,
    "motorway": 130,
    "living_street": 20,
}

_NUM_UNIT = re.compile(
    r"^\s*(\d+(?:[.,]\d+)?)\s*(km/h|kmh|kph|km|mph|knots|knot|kn)?\s*$", re.IGNORECASE
)
_ZONE = re.compile(r"^\s*([A-Za-z]{2})(?:-[A-Za-z0-9]+)?\s*:\s*([A-Za-z_]+)\s*:?\s*(\d+)?\s*$")


def parse_maxspeed(value: str | float | int | None) -> float:
    """The speed limit in km/h that a ``maxspeed`` value means.

    Parameters
    ----------
    value
        The tag value (``"50"``, ``"30 mph"``, ``"CH:urban"``, ``"DE:zone30"``,
        ``"walk"``, ``"none"``, ``"80;60"``, ``"50 @ (22:00-06:00)"``), a number, or None.

    Returns
    -------
    float
        km/h; ``inf`` for ``none`` (no limit); NaN where missing or not understood.

    Examples
    --------
    >>> parse_maxspeed("30 mph")
    48.28032
    >>> parse_maxspeed("CH:rural")
    80.0
    """
    if value is None:
        return math.nan
    if isinstance(value, int | float):
        v = float(value)
        return v if v >= 0 and not math.isnan(v) else math.nan
    s = str(value).split("@", 1)[0].split(";", 1)[0].strip()
    if not s:
        return math.nan
    low = s.lower()
    if low in ("none", "unlimited"):
        return _INF
    if low in ("walk", "walking"):
        return WALK_KMH
    m = _NUM_UNIT.match(s)
    if m:
        v = float(m.group(1).replace(",", "."))
        unit = (m.group(2) or "").lower()
        if unit == "mph":
            v *= MPH
        elif unit in ("knots", "knot", "kn"):
            v *= KNOT
        return v
    m = _ZONE.match(s)
    if m:
        cc, zone, num = m.group(1).upper(), m.group(2).lower(), m.group(3)
        if zone.startswith("zone") and num is None and zone[4:].isdigit():
            num = zone[4:]
            zone = "zone"
        if zone == "zone" and num is not None:
            # zoneNN: NN in the country's unit (mph in GB and US)
            return float(num) * (MPH if cc in ("GB", "US") else 1.0)
        table = NATIONAL_DEFAULTS_KMH.get(cc, GENERIC_ZONE_KMH)
        if zone in table:
            return float(table[zone])
        if zone in ("living_street", "walk") or zone.startswith("living"):
            return float(table.get("living_street", WALK_KMH))
        if zone in ("motorroad", "expressway"):
            return float(table.get("motorroad", table.get("trunk", math.nan)))
    return math.nan
