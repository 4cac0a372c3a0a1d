"""Configuration of feature extraction."""

from __future__ import annotations

import os
from dataclasses import dataclass, fields

from mapfeat.errors import ConfigError

__all__ = [
    "ExtractConfig",
    "FEATURE_COLUMNS",
    "OUTPUT_COLUMNS",
    "FUTURE_HEADING_M",
    "MODES",
    "FREE_FLOW_SOURCES",
]

#: Extraction modes: ``causal`` (point in time: a row at t from logs up to t) and
#: ``offline`` (positions smoothed with the whole drive).
MODES: tuple[str, ...] = ("causal", "offline")

#: Values of the ``free_flow_source`` column.
FREE_FLOW_SOURCES: tuple[str, ...] = ("fleet", "geometry")

#: Look-ahead distances of the ``future_heading_*`` features (6.a–e in docs/features.md), metres.
FUTURE_HEADING_M: tuple[int, ...] = (1, 5, 10, 20, 50)

#: The 15 feature columns (docs/features.md), in table order.
FEATURE_COLUMNS: tuple[str, ...] = (
    "dist_intersection_m",
    "dist_traffic_light_m",
    "dist_pedestrian_crossing_m",
    "dist_yield_sign_m",
    "speed_limit_kmh",
    "free_flow_speed_kmh",
    "curvature_1pm",
    "turn_number",
    "our_road_heading_deg",
    "other_roads_heading_deg",
    *(f"future_heading_{x}m_deg" for x in FUTURE_HEADING_M),
)

#: Columns of :func:`~mapfeat.extract.extract_drive` (the store adds ``drive_id``).
OUTPUT_COLUMNS: tuple[str, ...] = (
    "ts",
    "segment",
    "s_m",
    "edge_id",
    *FEATURE_COLUMNS,
    "free_flow_source",
)


@dataclass(frozen=True)
class ExtractConfig:
    """Parameters of feature extraction (every definition is in ``docs/features.md``).

    Attributes
    ----------
    mode
        ``"causal"`` (the default): the position at grid time t comes from the fixes and
        CAN samples up to t only (fixes matched by the online matcher with lag 0, a
        forward filter along the route, dead reckoning after the last fix), so a row at t
        never carries the motion after t. ``"offline"``: positions interpolated between
        fixes and smoothed over ``±can_smoothing_s`` (hindsight; a separate feature
        version in the store). The route ahead (the driven route, standing in for the
        planned route) is used by both.
    odometry
        Whether CAN speed shapes the position between fixes (causal: dead reckoning from
        the last fix; offline: the CAN-shaped interpolation and residual smoothing).
        False: GPS only (causal: a constant-velocity filter).
    gps_sigma_m
        Causal mode: standard deviation of a fix's along-route position (m).
    odometry_drift
        Causal mode: error of the CAN distance as a fraction of the distance driven (the
        filter's process noise: with it the fixes also pull the estimate towards a slowly
        varying GPS bias instead of lagging behind it).
    accel_sigma_mps2
        Causal mode without CAN: standard deviation of the acceleration of the
        constant-velocity model (m/s²).
    gate_m
        Causal mode: a fix further than ``max(gate_m, 4 σ)`` from the prediction is
        skipped; three skipped in a row restart the filter at the fix.
    dead_reckon_max_s
        Causal mode: rows are written up to this long after the last fix used; later
        grid times (a GPS outage) have no row until the next fix.
    dead_reckon_can_s
        Causal mode: the same where CAN covers the time since that fix (CAN odometry
        carries the position through a GPS outage).
    grid_step_s
        Step of the time grid in seconds; grid times are multiples of it.
    lookahead_m
        Category 1 and 4–5 features look this far ahead along the route; beyond it they
        are NULL (``turn_number`` 0). The feature definitions fix 250 m.
    node_pass_m
        A node (intersection, signal, crossing, sign) stays the "next" one, at distance 0,
        until the car is this far past it. 0 (the definition): only nodes at or ahead count.
    intersection_min_roads
        A route node is an intersection when its ``node_road_count`` is at least this.
    road_heading_probe_m
        The heading of a road at an intersection is the direction from the node to the
        point this far along the road's geometry (or its far end when shorter).
    heading_chord_m
        The heading of the route at a point (``future_heading_*``) is the direction of the
        chord of this length centred on it (0: the direction of the polyline segment).
    curvature_half_window_m
        Curvature at ``s`` is fitted to the route on ``[s - w, s + w]``.
    curvature_step_m
        The route is resampled at (at most) this spacing for the circle fit.
    curvature_min_rel_det
        Fits whose scatter matrix is this close to singular (relative determinant) are
        straight: curvature 0 (radius beyond about 1000 km for the default window).
    a_lat_mps2
        Comfortable lateral acceleration of the geometric free-flow speed.
    free_flow_window_m
        The geometric free-flow speed uses the largest curvature on ``[s, s + window]``.
    free_flow
        ``"fleet"`` (the default: median speed observed per edge in the *other* drives
        of the store, leave-one-out, with the geometric value where the fleet has too
        few samples) or ``"geometry"`` (curve speed capped by the limit everywhere). The
        ``free_flow_source`` column says which one each row got.
    fleet_min_samples
        An edge needs at least this many observed speeds for the fleet value.
    can_max_gap_s
        CAN samples further apart than this break CAN coverage; such fix intervals are
        interpolated linearly instead.
    can_smoothing_s
        Where CAN covers the fixes, the GPS-minus-odometry residual is smoothed by a local
        linear regression over ±this many seconds (0: positions pass through the raw
        fixes exactly).
    stop_snap_m
        Where CAN says the car stands and the position estimate is less than this past a
        stop node (signal, give-way or stop sign, crossing), the stop is placed
        ``stop_gap_m`` before the node: cars wait before such nodes, and GPS bias puts
        them past it (see :func:`mapfeat.match.stops.stop_before_nodes`). 0: off.
    stop_gap_m
        How far before the node such a stop is placed.
    """

    mode: str = "causal"
    odometry: bool = True
    gps_sigma_m: float = 5.0
    odometry_drift: float = 0.1
    accel_sigma_mps2: float = 6.0
    gate_m: float = 15.0
    dead_reckon_max_s: float = 5.0
    dead_reckon_can_s: float = 60.0
    grid_step_s: float = 0.1
    lookahead_m: float = 250.0
    node_pass_m: float = 0.0
    intersection_min_roads: int = 3
    road_heading_probe_m: float = 10.0
    heading_chord_m: float = 8.0
    curvature_half_window_m: float = 20.0
    curvature_step_m: float = 1.0
    curvature_min_rel_det: float = 1e-10
    a_lat_mps2: float = 2.0
    free_flow_window_m: float = 40.0
    free_flow: str = "fleet"
    fleet_min_samples: int = 5
    can_max_gap_s: float = 1.0
    can_smoothing_s: float = 20.0
    stop_snap_m: float = 5.0
    stop_gap_m: float = 1.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(
                f"ExtractConfig.mode must be 'causal' or 'offline', got {self.mode!r}"
            )
        if not isinstance(self.odometry, bool):
            raise ConfigError(
                f"ExtractConfig.odometry must be True or False, got {self.odometry!r}"
            )
        positive = (
            "gps_sigma_m",
            "odometry_drift",
            "accel_sigma_mps2",
            "gate_m",
            "dead_reckon_max_s",
            "dead_reckon_can_s",
            "grid_step_s",
            "lookahead_m",
            "road_heading_probe_m",
            "curvature_half_window_m",
            "curvature_step_m",
            "a_lat_mps2",
            "can_max_gap_s",
        )
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int | float) or not value > 0:
                raise ConfigError(f"ExtractConfig.{name} must be a positive number, got {value!r}")
        if not isinstance(self.can_smoothing_s, int | float) or self.can_smoothing_s < 0:
            raise ConfigError(
                f"ExtractConfig.can_smoothing_s must be >= 0, got {self.can_smoothing_s!r}"
            )
        for name in ("stop_snap_m", "stop_gap_m"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not value >= 0:
                raise ConfigError(f"ExtractConfig.{name} must be >= 0, got {value!r}")
        if not isinstance(self.node_pass_m, int | float) or self.node_pass_m < 0:
            raise ConfigError(f"ExtractConfig.node_pass_m must be >= 0, got {self.node_pass_m!r}")
        if not isinstance(self.heading_chord_m, int | float) or self.heading_chord_m < 0:
            raise ConfigError(
                f"ExtractConfig.heading_chord_m must be >= 0, got {self.heading_chord_m!r}"
            )
        if self.free_flow_window_m < 0:
            raise ConfigError(
                f"ExtractConfig.free_flow_window_m must be >= 0, got {self.free_flow_window_m!r}"
            )
        if self.free_flow not in ("geometry", "fleet"):
            raise ConfigError(
                f"ExtractConfig.free_flow must be 'geometry' or 'fleet', got {self.free_flow!r}"
            )
        if int(self.intersection_min_roads) < 1:
            raise ConfigError("ExtractConfig.intersection_min_roads must be >= 1")
        if int(self.fleet_min_samples) < 1:
            raise ConfigError("ExtractConfig.fleet_min_samples must be >= 1")
        step_us = self.grid_step_s * 1e6
        if abs(step_us - round(step_us)) > 1e-6:
            raise ConfigError(
                f"ExtractConfig.grid_step_s must be a whole number of microseconds, got {self.grid_step_s!r}"
            )

    def to_dict(self) -> dict:
        """The configuration as a plain dict (for fingerprints and manifests).

        Returns
        -------
        dict
            Field name to value.
        """
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_toml(cls, path: str | os.PathLike[str]) -> ExtractConfig:
        """Read a configuration from a TOML file of ``field = value`` lines.

        Parameters
        ----------
        path
            The file; fields it leaves out keep their defaults.

        Returns
        -------
        ExtractConfig
            The configuration.

        Raises
        ------
        ConfigError
            If the file is missing, not TOML, names an unknown field or sets a bad value.
        """
        import tomllib

        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except OSError as exc:
            raise ConfigError(f"{path}: {exc.strerror or exc}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not TOML: {exc}") from None
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(
                f"{path}: unknown setting(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})"
            )
        try:
            return cls(**data)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None
