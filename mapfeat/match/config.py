"""Configuration and result types of the map matcher.

:class:`MatchConfig` groups the parameters by the phase that reads them::

    MatchConfig(
        candidates=CandidateConfig(...),  # observe: where to look for roads
        emission=EmissionConfig(...),     # lattice: how far a fix may lie off its road
        transition=TransitionConfig(...), # lattice: how a route between fixes is judged
        segments=SegmentConfig(...),      # observe/lattice: where a trace breaks
        outliers=OutlierConfig(...),      # observe/lattice: fixes left out of the HMM
        stops=StopConfig(...),            # observe/place: thinning and stops
        placement=PlacementConfig(...),   # place: along-route fit and prob
        odometry=OdometryConfig(...),     # place: dead reckoning
        can=CanConfig(...),               # observe/place: CAN clock and unit checks
    )

Every field keeps a flat name too: ``MatchConfig(sigma_z=3.0, odometry=False)`` builds
the same configuration as ``MatchConfig(emission=EmissionConfig(sigma_z=3.0),
odometry=OdometryConfig(enabled=False))``, and :meth:`MatchConfig.from_dict` reads the
grouped tables of a TOML file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

import pandas as pd

from mapfeat.errors import ConfigError

__all__ = [
    "MatchConfig",
    "CandidateConfig",
    "EmissionConfig",
    "TransitionConfig",
    "SegmentConfig",
    "OutlierConfig",
    "StopConfig",
    "PlacementConfig",
    "OdometryConfig",
    "CanConfig",
    "MatchResult",
    "MATCHED_COLUMNS",
    "ROUTE_COLUMNS",
    "BREAK_REASONS",
]

MATCHED_COLUMNS = (
    "ts",
    "edge_id",
    "offset_m",
    "snap_lat",
    "snap_lon",
    "dist_m",
    "segment",
    "prob",
    "break_reason",
)
ROUTE_COLUMNS = ("segment", "seq", "edge_id")
#: Why a segment starts where it does (``break_reason`` of its fixes; NULL for the first).
BREAK_REASONS = ("gap", "no_candidate", "speed", "unroutable")


def _check(obj) -> None:
    """Common checks of a group: numbers finite and >= 0, bools bools, the ``_positive``
    fields > 0, ``None`` only where the group's ``_optional`` allows it."""
    name = type(obj).__name__
    bools = getattr(obj, "_bools", ())
    for f in fields(obj):
        v = getattr(obj, f.name)
        if v is None:
            if f.name in getattr(obj, "_optional", ()):
                continue
            raise ConfigError(f"{name}.{f.name} must not be None")
        if f.name in bools:
            if not isinstance(v, bool):
                raise ConfigError(f"{name}.{f.name} must be a bool, got {v!r}")
            continue
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ConfigError(f"{name}.{f.name} must be a finite number, got {v!r}")
        if v < 0:
            raise ConfigError(f"{name}.{f.name} must be >= 0, got {v!r}")
        if f.name in getattr(obj, "_positive", ()) and v <= 0:
            raise ConfigError(f"{name}.{f.name} must be > 0, got {v!r}")


def _ordered(obj, lo: str, hi: str) -> None:
    if getattr(obj, lo) > getattr(obj, hi):
        raise ConfigError(f"{type(obj).__name__}.{lo} must be <= {hi}")


@dataclass(frozen=True)
class CandidateConfig:
    """Where the matcher looks for a fix's roads (observe phase).

    Attributes
    ----------
    search_radius_m
        Candidate search radius (m) of a fix without ``accuracy_m`` (Valhalla Meili's
        default).
    accuracy_factor
        With ``accuracy_m``: radius = clip(accuracy_factor × accuracy_m,
        ``min_radius_m``, ``max_radius_m``) (dimensionless; as OSRM, which searches 3 ×
        a fix's stated accuracy).
    min_radius_m, max_radius_m
        Bounds of that per-fix radius (m): half the default radius, and the 200 m of
        Newson & Krumm and Barefoot.
    k
        At most this many candidates per fix, nearest first (count;
        cross-validated: benchmarks/results/cv_match.md).
    min_matched_share
        A trace with a smaller share of its fixes within their search radius of a road
        is matched with a warning (0–1; a reporting threshold, it does not change the
        match). None at all is an error.
    max_trace_speed_mps
        A trace whose median straight-line speed between consecutive fixes exceeds this
        (m/s) is matched with a warning: no car keeps that up (0: no check).
    refuse_trace_speed_mps
        Above this median speed (m/s) the trace is refused: a wrong time unit, or not a
        drive (0: no check).
    """

    search_radius_m: float = 50.0
    accuracy_factor: float = 3.0
    min_radius_m: float = 25.0
    max_radius_m: float = 200.0
    k: int = 16
    min_matched_share: float = 0.5
    max_trace_speed_mps: float = 90.0
    refuse_trace_speed_mps: float = 300.0
    _positive = ("search_radius_m", "k")

    def __post_init__(self) -> None:
        _check(self)
        _ordered(self, "min_radius_m", "max_radius_m")
        if self.min_matched_share > 1:
            raise ConfigError("CandidateConfig.min_matched_share must be <= 1")


@dataclass(frozen=True)
class EmissionConfig:
    """How far a fix may lie off its road (lattice phase).

    Attributes
    ----------
    sigma_z
        GPS noise σ_z (m) of the Gaussian emission; ``None``: 1.4826 × the median
        distance of each fix to its nearest candidate, clipped to
        [``sigma_min``, ``sigma_max``] (Newson & Krumm's robust estimate).
    sigma_min, sigma_max
        Bounds of the estimated σ_z (m). ``sigma_min``: cross-validated:
        benchmarks/results/cv_match.md; ``sigma_max``: the largest noise Newson & Krumm
        tested.
    floor_sigma
        The emission is ``exp(-d²/2σ_z²) + exp(-k²/2)`` with ``k`` = ``floor_sigma``
        (in units of σ_z): a mixture with outliers (multipath fixes, a road drawn metres
        off), so that the route decides between far candidates. 0: the plain Gaussian
        (cross-validated: benchmarks/results/cv_match.md).
    floor_max_dt_s
        The floor applies only to a fix with a neighbour at most this many seconds
        away: in a sparse trace each fix is the only evidence of where the car went (s;
        cross-validated: benchmarks/results/cv_match.md).
    """

    sigma_z: float | None = None
    sigma_min: float = 2.0
    sigma_max: float = 30.0
    floor_sigma: float = 3.0
    floor_max_dt_s: float = 3.0
    _optional = ("sigma_z",)
    _positive = ("sigma_z",)

    def __post_init__(self) -> None:
        _check(self)
        _ordered(self, "sigma_min", "sigma_max")


@dataclass(frozen=True)
class TransitionConfig:
    """How the route between two consecutive steps is judged (lattice phase).

    Attributes
    ----------
    beta
        Scale (m) of the exponential transition on |route − straight line|; ``None``:
        the median over steps of the best pair's deviation / ln 2, clipped to
        [``beta_min``, ``beta_max``]. The default is Valhalla Meili's (also
        cross-validated: benchmarks/results/cv_match.md).
    beta_min, beta_max
        Bounds of the estimated β (m; used only with ``beta=None``).
    max_speed_mps
        A route may not exceed ``max_speed_mps`` × Δt + ``route_slack_m`` (m/s; not
        applied when Δt = 0; 198 km/h, above the 180 km/h of OSRM's car profile). A
        step that only this bound stops breaks the segment with the reason ``speed``.
    route_factor
        A route may not exceed ``route_factor`` × straight line + ``route_slack_m``
        (dimensionless; Valhalla's ``max_route_distance_factor``).
    route_slack_m
        Additive slack of both bounds (m): GPS noise at both ends
        (cross-validated: benchmarks/results/cv_match.md).
    uturn_penalty_m
        Route length added for a U-turn, at an edge's end or mid-edge on a two-way road
        (m; cross-validated: benchmarks/results/cv_match.md).
    window
        HMM steps per batched shortest-path search (count; speed only, no effect on the
        result).
    """

    beta: float | None = 3.0
    beta_min: float = 1.0
    beta_max: float = 50.0
    max_speed_mps: float = 55.0
    route_factor: float = 5.0
    route_slack_m: float = 60.0
    uturn_penalty_m: float = 80.0
    window: int = 48
    _optional = ("beta",)
    _positive = ("beta", "max_speed_mps", "window")

    def __post_init__(self) -> None:
        _check(self)
        _ordered(self, "beta_min", "beta_max")


@dataclass(frozen=True)
class SegmentConfig:
    """Where a trace breaks into segments.

    Attributes
    ----------
    max_gap_s
        A time gap longer than this (s) between consecutive fixes starts a new segment
        (reason ``gap``; cross-validated: benchmarks/results/cv_match.md).
    gap_still_factor
        Where the fixes either side of such a gap lie within ``gap_still_factor`` × σ_z
        of each other (the car stood), the HMM runs on across the gap, so the car keeps
        its edge and direction; the segment still starts anew (dimensionless; 0: every
        gap also breaks the HMM; cross-validated: benchmarks/results/cv_match.md).
    breakage_distance_m
        Consecutive steps farther apart than this (m) start a new segment (reason
        ``gap``; Valhalla's ``breakage_distance``).
    """

    max_gap_s: float = 180.0
    gap_still_factor: float = 3.0
    breakage_distance_m: float = 2000.0

    def __post_init__(self) -> None:
        _check(self)


@dataclass(frozen=True)
class OutlierConfig:
    """Fixes left out of the HMM and placed on the route afterwards.

    Attributes
    ----------
    outlier_skip
        A step that no route reaches from its neighbour, while the steps either side of
        it reach each other, is dropped from the HMM rather than breaking the segment
        (cross-validated: benchmarks/results/cv_match.md).
    outlier_fix_max_dt_s
        With ``outlier_skip``: a fix more than 6σ_z from the position its neighbours
        give for its time, while those two are closer to each other than to it and at
        most this many seconds apart, is a lone GPS jump (s; 0 disables;
        cross-validated: benchmarks/results/cv_match.md).
    excursion_min_s
        Parked with the GPS elsewhere: a run of at least this many seconds (s; 0
        disables) slower than ``excursion_speed_mps`` that ends within
        ``excursion_radius_m`` of where it began, with at least a tenth of its fixes
        farther than that from the start and none farther than 10 × that (the logger
        carried away on foot, or the GPS drifting): its inner fixes are placed at the
        stop.
    excursion_speed_mps
        Walking pace of that rule (m/s): the median step speed over 11 steps, or the
        displacement over 10 s.
    excursion_radius_m
        Radius of that rule (m).

    The three ``excursion_*`` values are cross-validated: benchmarks/results/cv_match.md.
    """

    outlier_skip: bool = True
    outlier_fix_max_dt_s: float = 3.0
    excursion_min_s: float = 60.0
    excursion_speed_mps: float = 2.5
    excursion_radius_m: float = 50.0
    _bools = ("outlier_skip",)

    def __post_init__(self) -> None:
        _check(self)


@dataclass(frozen=True)
class StopConfig:
    """Thinning and stops.

    Attributes
    ----------
    thin_factor
        Fixes within ``thin_factor`` × σ_z of the last kept fix are left out of the HMM
        and placed along the route afterwards (dimensionless; 0 disables thinning;
        Newson & Krumm's 2σ_z pre-filter).
    stop_radius_factor, stop_window_s, stop_min_fixes
        A fix where the mean positions of the fixes in the ``stop_window_s`` (s) before
        and after it (each at least ``stop_min_fixes`` fixes: dense traces only) lie
        within ``stop_radius_factor`` × σ_z of each other is standing; a run of
        standing fixes is one stop, observed once by the HMM at its median position
        and mean time (0 disables). Chosen for dense (10 Hz) traces: at 1 Hz the window
        holds too few fixes, so the 1 Hz tracks of benchmarks/results/cv_match.md do not
        test it.
    stop_snap_m, stop_gap_m
        After the along-route fit, a stop (slower than 0.6 m/s for 1 s or more) less
        than ``stop_snap_m`` (m) past a stop node (signal, give-way or stop sign,
        crossing) is placed ``stop_gap_m`` (m) before it: cars wait before such nodes
        (0 disables). Design values: about twice the GPS bias σ of the odometry model,
        and a car waiting at the line; they move a stop along its road, never the route.
    """

    thin_factor: float = 2.0
    stop_radius_factor: float = 1.5
    stop_window_s: float = 3.0
    stop_min_fixes: int = 6
    stop_snap_m: float = 5.0
    stop_gap_m: float = 1.0

    def __post_init__(self) -> None:
        _check(self)


@dataclass(frozen=True)
class PlacementConfig:
    """Placing every fix along the matched route, and its ``prob`` (place phase).

    Attributes
    ----------
    smooth_accel_psd
        The fixes' along-route distances are smoothed with a random-acceleration prior
        of this spectral density (m²/s³; smaller: smoother; 0 disables) before the
        monotone (isotonic) fit.
    smooth_window_m
        How far (m along the route) beyond its kept neighbours a fix's own projection
        may lie in that fit.
    along_sigma_gps, along_sigma_own_odometer, along_sigma_dead_reckoning
        The error of a fix's placement along the route as a fraction of σ_z
        (dimensionless), placed from the GPS alone, with the trace's own steps as an
        odometer, and by dead reckoning: ``prob`` is the route's posterior at the fix
        times the chance that such an error keeps the fix between its edge's ends.
    boundary_prior
        Prior probability (0–1) that a road outside the graph's extent lies near a fix
        close to or beyond that extent: ``prob`` is multiplied by e / (e + p·e_out),
        where e is the emission of the matched road and e_out that of a road at the
        fix's distance from the extent (0 disables).

    These values were set on simulated drives, whose truth gives the along-route error
    and the reliability of ``prob``; they do not change the matched route.
    """

    smooth_accel_psd: float = 10.0
    smooth_window_m: float = 15.0
    along_sigma_gps: float = 0.7
    along_sigma_own_odometer: float = 0.4
    along_sigma_dead_reckoning: float = 0.27
    boundary_prior: float = 0.02

    def __post_init__(self) -> None:
        _check(self)
        if self.boundary_prior > 1:
            raise ConfigError("PlacementConfig.boundary_prior must be <= 1")


@dataclass(frozen=True)
class OdometryConfig:
    """Dead reckoning along the route (place phase;
    :func:`mapfeat.match.odometry.fit_along_route`).

    Attributes
    ----------
    enabled
        With a CAN log (or the trace's ``speed_kmh``), place the fixes by dead
        reckoning; off: the monotone fit alone (the CAN log is ignored).
    rel
        Odometer noise relative to the distance driven (dimensionless: tyre radius).
    abs_m
        Odometer noise, absolute (m per √s: a random walk in time).
    turn_m
        Odometer noise per radian turned (m/rad: the car's path against the centre line).
    corner_sigma_m
        The route's corners are rounded by a Gaussian of this σ (m along the route).
    gps_odometer_max_dt_s, gps_odometer_rel, gps_odometer_abs_m
        A trace with neither CAN nor a GPS speed, sampled at least every
        ``gps_odometer_max_dt_s`` (s, median; 0: off), is placed by the same fit with
        its own along-route steps as the odometer, noise ``gps_odometer_rel`` of the
        step (dimensionless) plus ``gps_odometer_abs_m`` per step (m).
    gps_white_sigma_m, gps_bias_sigma_m, gps_bias_tau_s
        The GPS error model of the fit: white noise per axis (m), and a bias per axis
        (m) with its correlation time (s).
    yaw_sigma_rad, yaw_drift_rad_per_s
        Heading turned (from the steering) against the path's heading: its noise (rad)
        and the drift of its offset (rad/√s).
    steering_ratio, wheelbase_m
        Nominal vehicle for the steering's heading (dimensionless, m; the fit estimates
        the scale).

    The noise values describe a typical car and consumer GNSS receiver (the simulator's
    sensor model); the accuracy when a drive's sensors differ from them by up to ±50 %
    is in benchmarks/results/cv_match.md. They place the fixes along the route and do
    not change the route.
    """

    enabled: bool = True
    rel: float = 0.02
    abs_m: float = 0.2
    turn_m: float = 1.0
    corner_sigma_m: float = 5.0
    gps_odometer_max_dt_s: float = 0.5
    gps_odometer_rel: float = 0.05
    gps_odometer_abs_m: float = 0.5
    gps_white_sigma_m: float = 2.5
    gps_bias_sigma_m: float = 2.0
    gps_bias_tau_s: float = 60.0
    yaw_sigma_rad: float = 0.1
    yaw_drift_rad_per_s: float = 0.005
    steering_ratio: float = 15.0
    wheelbase_m: float = 2.7
    _bools = ("enabled",)
    _positive = (
        "abs_m",
        "gps_white_sigma_m",
        "gps_bias_sigma_m",
        "gps_bias_tau_s",
        "steering_ratio",
        "wheelbase_m",
    )

    def __post_init__(self) -> None:
        _check(self)


@dataclass(frozen=True)
class CanConfig:
    """Checks of a CAN log against the GPS before it is used.

    Attributes
    ----------
    offset_max_s
        The CAN clock's offset against the GPS's is searched within ± this many seconds
        (s; 0: the clocks are taken as they are).
    offset_prior_s
        Offsets tried first, each within ± ``offset_fine_s`` (s): the GPS-against-UTC
        leap seconds (18 s) either way, and none.
    offset_fine_s
        Half-width of the fine search around each candidate offset (s).
    max_fit_m
        With the CAN at its best offset, the RMS difference (m) between the odometer's
        and the GPS's distance driven over 20-s windows (each stretch's own scale and
        each window's level, the GPS bias, taken out); above this the CAN does not fit
        the drive and is dropped for it, with a warning. A log that fits gives 1.5–2.5
        m on simulated drives; another drive's log, or a wrong offset, 15–50 m.
    speed_ratio_min, speed_ratio_max
        The range (dimensionless) of the CAN log's whole distance against the matched
        route's for km/h: where 3.6 × the ratio lies in it instead, the speed was
        logged in m/s and is converted, with a warning. Any other wrong unit fails the
        fit (``max_fit_m``) and the log is dropped.
    """

    offset_max_s: float = 300.0
    offset_prior_s: tuple = (18.0, -18.0, 0.0)
    offset_fine_s: float = 2.0
    max_fit_m: float = 6.0
    speed_ratio_min: float = 0.8
    speed_ratio_max: float = 1.25

    def __post_init__(self) -> None:
        prior = self.offset_prior_s
        if not isinstance(prior, tuple | list) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in prior
        ):
            raise ConfigError(f"CanConfig.offset_prior_s must be a list of numbers, got {prior!r}")
        object.__setattr__(self, "offset_prior_s", tuple(float(v) for v in prior))
        for f in fields(self):
            if f.name == "offset_prior_s":
                continue
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(f"CanConfig.{f.name} must be a finite number, got {v!r}")
            if v < 0:
                raise ConfigError(f"CanConfig.{f.name} must be >= 0, got {v!r}")
        _ordered(self, "speed_ratio_min", "speed_ratio_max")


_GROUPS: dict[str, type] = {
    "candidates": CandidateConfig,
    "emission": EmissionConfig,
    "transition": TransitionConfig,
    "segments": SegmentConfig,
    "outliers": OutlierConfig,
    "stops": StopConfig,
    "placement": PlacementConfig,
    "odometry": OdometryConfig,
    "can": CanConfig,
}

# flat names (the matcher's earlier single-level configuration) -> (group, field)
_RENAMED = {
    "emission_floor_sigma": ("emission", "floor_sigma"),
    "emission_floor_max_dt_s": ("emission", "floor_max_dt_s"),
    "odometry_rel": ("odometry", "rel"),
    "odometry_abs_m": ("odometry", "abs_m"),
    "odometry_turn_m": ("odometry", "turn_m"),
    "can_offset_max_s": ("can", "offset_max_s"),
}


def _flat_names() -> dict[str, tuple[str, str]]:
    out = {}
    for g, cls in _GROUPS.items():
        for f in fields(cls):
            out.setdefault(f.name, (g, f.name))
    out.update(_RENAMED)
    return out


_FLAT = _flat_names()


@dataclass(frozen=True, init=False)
class MatchConfig:
    """Parameters of the HMM map matcher (Newson & Krumm 2009), grouped by phase.

    Every distance is in metres of the graph's local metric projection, every time in
    seconds. Each group is documented on its class.

    Parameters
    ----------
    candidates, emission, transition, segments, outliers, stops, placement, odometry, can
        The groups (default: their defaults). ``odometry`` may also be a bool (its
        ``enabled``).
    **flat
        Any field by its flat name (``sigma_z=3.0``, ``search_radius_m=30``,
        ``emission_floor_sigma=0``), applied on top of the groups.

    Raises
    ------
    ConfigError
        On an unknown name or a bad value.
    """

    candidates: CandidateConfig = field(default_factory=CandidateConfig)
    emission: EmissionConfig = field(default_factory=EmissionConfig)
    transition: TransitionConfig = field(default_factory=TransitionConfig)
    segments: SegmentConfig = field(default_factory=SegmentConfig)
    outliers: OutlierConfig = field(default_factory=OutlierConfig)
    stops: StopConfig = field(default_factory=StopConfig)
    placement: PlacementConfig = field(default_factory=PlacementConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    can: CanConfig = field(default_factory=CanConfig)

    def __init__(self, **kw) -> None:
        groups = {}
        flat = {}
        for key, v in kw.items():
            if key in _GROUPS:
                if key == "odometry" and isinstance(v, bool):
                    flat[key] = v
                elif not isinstance(v, _GROUPS[key]):
                    raise ConfigError(
                        f"MatchConfig.{key} must be a {_GROUPS[key].__name__}, got {v!r}"
                    )
                else:
                    groups[key] = v
            elif key in _FLAT:
                flat[key] = v
            else:
                raise ConfigError(f"MatchConfig: unknown parameter {key!r}")
        per: dict[str, dict] = {}
        for key, v in flat.items():
            g, name = ("odometry", "enabled") if key == "odometry" else _FLAT[key]
            per.setdefault(g, {})[name] = v
        for g, cls in _GROUPS.items():
            base = groups.get(g, cls())
            object.__setattr__(self, g, replace(base, **per[g]) if g in per else base)

    def __getattr__(self, name: str):
        # read access by the flat names (``config.search_radius_m``), for callers
        # written against the single-level configuration
        if name in _FLAT and name not in _GROUPS:
            g, f = _FLAT[name]
            return getattr(getattr(self, g), f)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def to_dict(self) -> dict:
        """Return the parameters as nested plain dicts, one per group (for fingerprints,
        manifests and TOML).

        Returns
        -------
        dict
            Group name to {field: value}.
        """
        return {
            g: {
                f.name: (
                    list(v) if isinstance(v := getattr(getattr(self, g), f.name), tuple) else v
                )
                for f in fields(cls)
            }
            for g, cls in _GROUPS.items()
        }

    @classmethod
    def from_dict(cls, data: dict, where: str = "config") -> MatchConfig:
        """Build a configuration from grouped tables (as :meth:`to_dict` writes them).

        Parameters
        ----------
        data
            ``{group: {field: value}}``; a group or field left out keeps its default.
        where
            Where the data came from, for error messages (a file name).

        Returns
        -------
        MatchConfig
            The configuration.

        Raises
        ------
        ConfigError
            On an unknown group or field, or a bad value (one line, naming it).
        """
        if not isinstance(data, dict):
            raise ConfigError(f"{where}: expected tables of settings")
        groups = {}
        for g, table in data.items():
            if g not in _GROUPS:
                raise ConfigError(f"{where}: unknown section [{g}] (known: {', '.join(_GROUPS)})")
            if not isinstance(table, dict):
                raise ConfigError(f"{where}: [{g}] must be a table of settings")
            known = {f.name for f in fields(_GROUPS[g])}
            for key in table:
                if key not in known:
                    raise ConfigError(
                        f"{where}: unknown setting {g}.{key} (known: {', '.join(sorted(known))})"
                    )
            try:
                groups[g] = _GROUPS[g](**table)
            except ConfigError as exc:
                raise ConfigError(f"{where}: {exc}") from None
        return cls(**groups)


@dataclass(frozen=True)
class MatchResult:
    """The outcome of matching one trace.

    Attributes
    ----------
    matched
        One row per input fix, in input order: ``ts``, ``edge_id`` (nullable Int64),
        ``offset_m``, ``snap_lat``, ``snap_lon``, ``dist_m``, ``segment`` (int32),
        ``prob``, ``break_reason`` (why the fix's segment starts where it does: one of
        :data:`BREAK_REASONS`; NULL in the first segment). Unmatched fixes have a NULL
        ``edge_id`` and NaN position columns.
    route
        ``segment``, ``seq``, ``edge_id``: every edge traversed, in driving order,
        including edges driven between fixes.
    stats
        Diagnostics: counts (fixes, kept, unmatched, segments), the σ_z and β used,
        seconds spent per phase, and ``warnings`` (one line each: inputs the matcher
        doubted, e.g. a CAN log it dropped).
    """

    matched: pd.DataFrame
    route: pd.DataFrame
    stats: dict
