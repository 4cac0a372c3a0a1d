"""Configuration and result types of the map matcher."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import pandas as pd

from mapfeat.errors import ConfigError

__all__ = ["MatchConfig", "MatchResult", "MATCHED_COLUMNS", "ROUTE_COLUMNS"]

MATCHED_COLUMNS = ("ts", "edge_id", "offset_m", "snap_lat", "snap_lon", "dist_m", "segment", "prob")
ROUTE_COLUMNS = ("segment", "seq", "edge_id")


@dataclass(frozen=True)
class MatchConfig:
    """Parameters of the HMM map matcher (Newson & Krumm 2009).

    Every distance is in metres of the graph's local metric projection, every time in
    seconds. ``None`` for ``sigma_z`` or ``beta`` means "estimate from the trace". The
    defaults and their sources are listed in ``docs/match.md``.

    Attributes
    ----------
    sigma_z
        GPS noise σ of the Gaussian emission; ``None``: 1.4826 × the median distance of
        each fix to its nearest candidate (a MAD estimate), clipped to
        [``sigma_min``, ``sigma_max``].
    sigma_min, sigma_max
        Bounds of the estimated σ_z.
    emission_floor_sigma, emission_floor_max_dt_s
        The emission is a Gaussian in the distance with a floor: ``exp(-d²/2σ_z²) +
        exp(-k²/2)`` for ``k`` = ``emission_floor_sigma``, a mixture with outliers
        (multipath fixes, a road drawn metres off in the map), so that a candidate 8σ_z
        from the fix costs little more than one 3σ_z off and the route decides between
        them. Only for a fix with a neighbour at most ``emission_floor_max_dt_s`` away
        in time: in a sparse trace the route between fixes is free, and each fix is the
        only evidence of where the car went (0: the plain Gaussian).
    beta
        Scale of the exponential transition on |route − great-circle|; ``None``:
        estimated per trace (the median over steps of the best pair's deviation / ln 2),
        clipped to [``beta_min``, ``beta_max``].
    beta_min, beta_max
        Bounds of the estimated β.
    search_radius_m
        Candidate search radius where a fix has no ``accuracy_m``.
    accuracy_factor
        With ``accuracy_m``: radius = clip(accuracy_factor × accuracy_m,
        ``min_radius_m``, ``max_radius_m``).
    min_radius_m, max_radius_m
        Bounds of the per-fix radius.
    k
        At most this many candidates per fix (nearest first).
    max_speed_mps
        Route search bound by time: a transition's route may not exceed
        ``max_speed_mps`` × Δt + ``route_slack_m`` (not applied when Δt = 0).
    route_factor
        Route search bound by distance: route ≤ ``route_factor`` × great-circle +
        ``route_slack_m``.
    route_slack_m
        Additive slack of both bounds (GPS noise at both ends).
    uturn_penalty_m
        Route distance added for a U-turn (at an edge end or mid-edge on a two-way road).
    rescue_slack_m
        A step with no route within its bound is searched again with the bound widened
        by this much before it becomes a break (0 disables).
    outlier_skip
        A kept fix that no route reaches from its neighbour while the fixes either side
        of it reach each other is dropped from the HMM as an outlier (it is placed on
        the route afterwards, like a thinned fix) rather than breaking the segment.
    outlier_fix_max_dt_s
        With ``outlier_skip``: a fix more than 6σ_z from the position the fixes just
        before and after it give for its time, while those two are closer to each
        other than to it and at most this many seconds apart, is a lone GPS jump: left
        out of the HMM (and of thinning) and placed on the route afterwards, at every
        sampling rate. 0 disables.
    spike_max_dt_s
        A kept fix whose legs to both neighbouring steps exceed 4σ_z and point the same
        way (within 45°), with the neighbours at most this many seconds apart, is a GPS
        spike: left out of the HMM like an outlier (0, the default, disables; see
        docs/match-measurements.md for the measurement).
    max_gap_s
        A time gap longer than this starts a new segment.
    gap_still_factor
        Where the kept fixes either side of such a gap lie within ``gap_still_factor``
        × σ_z of each other (the car stood), the new segment starts where the last one
        ended: the HMM runs on across the gap, so the car keeps its edge and direction
        (0: every gap is a break of the HMM too).
    excursion_min_s, excursion_speed_mps, excursion_radius_m
        Parked, with the GPS elsewhere: a run of at least ``excursion_min_s`` seconds
        slower than ``excursion_speed_mps`` (the median step speed over 11 steps, or
        the displacement over 10 s; runs joined across fast blips of up to 10 s) that
        ends within ``excursion_radius_m`` of where it began, with at least a tenth of
        its fixes farther than that from the start and none farther than 10 × that, is
        the car standing while the logger was carried away on foot (or the GPS
        drifted): its inner fixes are left out of the HMM and placed at the stop (0
        disables).
    breakage_distance_m
        Consecutive kept fixes farther apart than this start a new segment.
    thin_factor
        Fixes within ``thin_factor`` × σ_z of the last kept fix are thinned before
        Viterbi (0 disables thinning); they get their position by interpolation.
    thin_centroid
        The HMM observes each kept fix's cluster (it and the fixes thinned after it)
        by its centroid at its mean time, instead of the kept fix itself.
    stop_radius_factor, stop_window_s, stop_min_fixes
        A fix where the mean positions of the fixes in the ``stop_window_s`` before and
        after it (each window holding at least ``stop_min_fixes`` fixes, so: dense
        traces; at 1 Hz with the defaults the model is off) lie within ``stop_radius_factor`` × σ_z of each other is standing; a
        run of standing fixes (within ``thin_factor`` × σ_z of its running centroid) is
        one stop, observed once by the HMM at its centroid and mean time, so that a
        stop's jitter never becomes HMM steps that "drive" onto a side road (0
        disables).
    interpolate_min_speed_mps
        A thinned fix between two kept fixes that moved at least this fast along the
        route is placed by constant-speed interpolation along the route; otherwise
        (standing still) at its nearest candidate on the route between them.
    smooth_along_route
        After decoding, place every fix (kept or thinned) by a monotone fit along the
        matched route: each fix's own nearest point on the route near its kept
        neighbours, then isotonic (non-decreasing in time) regression per segment, so
        a stop's fixes share the stop's averaged position and a fix never runs ahead
        of the next one. Off: the kept fixes keep their HMM candidate and thinned fixes
        are placed by ``interpolate_min_speed_mps`` (the older rule).
    smooth_accel_psd
        Before the monotone fit, the fixes' along-route distances are smoothed with a
        random-acceleration prior of this spectral density (m²/s³; smaller: smoother;
        0 disables), which averages the white part of the GPS noise along the road.
    stop_snap_m, stop_gap_m
        After the along-route fit, a stop (the fit slower than 0.6 m/s for 1 s or more)
        that lies less than ``stop_snap_m`` past a stop node (signal, give-way or stop
        sign, crossing) is placed ``stop_gap_m`` before it: cars wait before such nodes,
        and the GPS bias (metres, correlated over a minute) puts a stop at the line past
        it about half of the time (0 disables; the extractor's rule, see
        :func:`mapfeat.match.stops.stop_before_nodes`).
    smooth_window_m
        How far (m along the route) beyond its kept neighbours a fix's own projection
        may lie in the monotone fit.
    odometry
        With a CAN log (or the trace's own ``speed_kmh``), place the fixes along the
        route by dead reckoning (:func:`mapfeat.match.odometry.fit_along_route`): the
        wheel speed as an odometer, the steering as the heading turned, the GPS bias as
        a 2-D Gauss-Markov process. Off: the monotone fit alone.
    odometry_rel, odometry_abs_m, odometry_turn_m
        Odometer noise between two fixes: relative (tyre radius), absolute (m per √s:
        a random walk in time, so 0.2 m over a 1-s step, 0.063 m over a 0.1-s one), and
        m per radian turned (the car's path against the centre line at a turn).
    gps_odometer_max_dt_s, gps_odometer_rel, gps_odometer_abs_m
        A trace with neither CAN nor a GPS speed, sampled at least every
        ``gps_odometer_max_dt_s`` (median), is placed by the same fit with its own
        along-route steps (the monotone fit's) as the odometer, noise
        ``gps_odometer_rel`` of the step plus ``gps_odometer_abs_m`` per step (0: off; 1 Hz
        traces are off by default: a small gain there for a third more matching
        time, see docs/match.md).
    corner_sigma_m
        The route's corners are rounded by a Gaussian of this sigma (m along the route)
        for the dead-reckoning fit: cars do not drive a polyline's corners.
    gps_white_sigma_m, gps_bias_sigma_m, gps_bias_tau_s
        The GPS error model of that fit: white noise per axis (m), and the bias per axis
        (m) with its correlation time (s).
    yaw_sigma_rad, yaw_drift_rad_per_s
        Heading turned (from the steering) against the path's heading: its noise (rad)
        and the drift of its offset (rad/√s).
    steering_ratio, wheelbase_m
        Nominal vehicle for the steering's heading (the fit estimates the scale).
    can_offset_max_s
        The CAN clock's offset against the GPS's is estimated within ± this many
        seconds (:func:`mapfeat.match.odometry.can_clock_offset`) and the dead
        reckoning read at the shifted times (0: the clocks are taken as they are).
    along_sigma_gps, along_sigma_own_odometer, along_sigma_dead_reckoning
        The error of a fix's placement along the route, as a fraction of σ_z, for the
        confidence ``prob``: placed from the GPS alone, by the fit with the trace's own
        odometer, and by dead reckoning from a CAN log or the GPS's speed. ``prob`` is
        the posterior that the route is right at the fix times the probability that a
        Gaussian error of this size along the route keeps the fix between its edge's
        ends (calibrated on simulated drives: docs/match.md, step 9).
    window
        Number of HMM steps per batched shortest-path search (a tuning knob).
    """

    sigma_z: float | None = None
    sigma_min: float = 2.0
    sigma_max: float = 30.0
    emission_floor_sigma: float = 3.0
    emission_floor_max_dt_s: float = 3.0
    beta: float | None = 3.0
    beta_min: float = 1.0
    beta_max: float = 50.0
    search_radius_m: float = 50.0
    accuracy_factor: float = 3.0
    min_radius_m: float = 25.0
    max_radius_m: float = 200.0
    k: int = 16
    max_speed_mps: float = 55.0
    route_factor: float = 5.0
    route_slack_m: float = 60.0
    uturn_penalty_m: float = 80.0
    outlier_skip: bool = True
    outlier_fix_max_dt_s: float = 3.0
    max_gap_s: float = 180.0
    gap_still_factor: float = 3.0
    excursion_min_s: float = 60.0
    excursion_speed_mps: float = 2.5
    excursion_radius_m: float = 50.0
    breakage_distance_m: float = 2000.0
    thin_factor: float = 2.0
    stop_radius_factor: float = 1.5
    stop_window_s: float = 3.0
    stop_min_fixes: int = 6
    smooth_accel_psd: float = 10.0
    smooth_window_m: float = 15.0
    stop_snap_m: float = 5.0
    stop_gap_m: float = 1.0
    odometry: bool = True
    odometry_rel: float = 0.02
    odometry_abs_m: float = 0.2
    odometry_turn_m: float = 1.0
    corner_sigma_m: float = 5.0
    gps_odometer_max_dt_s: float = 0.5
    gps_odometer_rel: float = 0.05
    gps_odometer_abs_m: float = 0.5
    yaw_sigma_rad: float = 0.1
    yaw_drift_rad_per_s: float = 0.005
    steering_ratio: float = 15.0
    wheelbase_m: float = 2.7
    can_offset_max_s: float = 2.0
    gps_white_sigma_m: float = 2.5
    gps_bias_sigma_m: float = 2.0
    gps_bias_tau_s: float = 60.0
    along_sigma_gps: float = 0.7
    along_sigma_own_odometer: float = 0.4
    along_sigma_dead_reckoning: float = 0.27
    window: int = 48

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None:
                if f.name in ("sigma_z", "beta"):
                    continue
                raise ConfigError(f"MatchConfig.{f.name} must not be None")
            if f.name in ("outlier_skip", "odometry"):
                if not isinstance(v, bool):
                    raise ConfigError(f"MatchConfig.{f.name} must be a bool, got {v!r}")
                continue
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(f"MatchConfig.{f.name} must be a finite number, got {v!r}")
            if v < 0:
                raise ConfigError(f"MatchConfig.{f.name} must be >= 0, got {v!r}")
        for name in (
            "sigma_z",
            "beta",
            "k",
            "search_radius_m",
            "window",
            "max_speed_mps",
            "odometry_abs_m",
            "gps_white_sigma_m",
            "gps_bias_sigma_m",
            "gps_bias_tau_s",
            "steering_ratio",
            "wheelbase_m",
        ):
            v = getattr(self, name)
            if v is not None and v <= 0:
                raise ConfigError(f"MatchConfig.{name} must be > 0, got {v!r}")
        if self.sigma_min > self.sigma_max:
            raise ConfigError("MatchConfig.sigma_min must be <= sigma_max")
        if self.beta_min > self.beta_max:
            raise ConfigError("MatchConfig.beta_min must be <= beta_max")
        if self.min_radius_m > self.max_radius_m:
            raise ConfigError("MatchConfig.min_radius_m must be <= max_radius_m")

    def to_dict(self) -> dict:
        """Return the parameters as a plain dict (for fingerprints and manifests).

        Returns
        -------
        dict
            Field name to value.
        """
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class MatchResult:
    """The outcome of matching one trace.

    Attributes
    ----------
    matched
        One row per input fix, in input order: ``ts``, ``edge_id`` (nullable Int64),
        ``offset_m``, ``snap_lat``, ``snap_lon``, ``dist_m``, ``segment`` (int32),
        ``prob``. Unmatched fixes have a NULL ``edge_id`` and NaN position columns.
    route
        ``segment``, ``seq``, ``edge_id``: every edge traversed, in driving order,
        including edges driven between fixes.
    stats
        Diagnostics: counts (fixes, kept, unmatched, segments), the σ_z and β used,
        and seconds spent per phase.
    """

    matched: pd.DataFrame
    route: pd.DataFrame
    stats: dict
