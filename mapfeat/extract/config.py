"""Configuration of feature extraction."""

from __future__ import annotations

from dataclasses import dataclass, fields

from mapfeat.errors import ConfigError

__all__ = ["ExtractConfig", "FEATURE_COLUMNS", "OUTPUT_COLUMNS", "FUTURE_HEADING_M"]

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
OUTPUT_COLUMNS: tuple[str, ...] = ("ts", "segment", "s_m", "edge_id", *FEATURE_COLUMNS)


@dataclass(frozen=True)
class ExtractConfig:
    """Parameters of feature extraction (every definition is in ``docs/features.md``).

    Attributes
    ----------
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
        ``"geometry"`` (curve speed capped by the limit) or ``"fleet"`` (median speed
        observed per edge in the other drives of the store, geometry where too few).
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
    free_flow: str = "geometry"
    fleet_min_samples: int = 5
    can_max_gap_s: float = 1.0
    can_smoothing_s: float = 20.0
    stop_snap_m: float = 5.0
    stop_gap_m: float = 1.0

    def __post_init__(self) -> None:
        positive = (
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
