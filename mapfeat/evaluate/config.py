"""Configuration of the evaluation (one frozen dataclass, passed explicitly)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["EvalConfig", "DEFAULT_CONFIG"]


@dataclass(frozen=True)
class EvalConfig:
    """Every threshold and parameter the evaluation uses (see ``docs/evaluate.md``).

    Parameters
    ----------
    step_s
        Grid step of the predictions (0.1 s, the feature grid).
    gap_tol_s
        Two rows are consecutive when their time difference is ``step_s`` within this
        tolerance; any other difference (a gap, a new segment) breaks the sequence.
    h_window
        Samples per human-likeness window (5 samples at 0.1 s: a 0.5 s manoeuvre).
    h_clusters
        KMeans clusters fitted on the human windows (75 as in the paper).
    h_seed
        KMeans random state, so that a report is reproducible.
    h_n_init
        KMeans restarts; the best inertia wins.
    steer_err_deg, speed_err_kmh
        Error-diagnosis thresholds: an error when steering is off by more than
        ``steer_err_deg`` or speed by more than ``speed_err_kmh``.
    near_m
        Traffic light / pedestrian crossing counts as *near* below this distance.
    bend_curvature_1pm
        Road counts as a bend when ``curvature_1pm`` is at least this (radius 200 m) ...
    bend_heading_deg
        ... or when the route 20 m ahead turns by at least this many degrees.
    inside_m
        Intersection attribute *inside*: next intersection closer than this, or passed
        less than ``inside_after_s`` ago.
    inside_after_s
        See ``inside_m``.
    approach_m
        *Approaching*: next intersection within this distance (and not inside).
    depart_s
        *Departing*: an intersection was passed at most this many seconds ago.
    pass_m
        An intersection counts as passed when ``dist_intersection_m`` was at most this
        and then jumps up (or becomes NULL) at the next step.
    pid_tolerance
        Relative comfort tolerance of the PID search: gains whose comfort is within this
        fraction of the target all qualify and the most accurate of them wins.
    qual_moments
        Moments (rows of frames) of the qualitative figure.
    qual_offsets_s
        Frame offsets of each moment (t, t + 1 s, t + 2 s).
    boot_block_s
        Block length (s) of the block bootstrap of the differences' intervals (at
        least 10 s: steps closer than that are strongly correlated).
    boot_n
        Bootstrap replicates.
    boot_seed
        Seed of the block resamples, so that a report is reproducible.
    boot_level
        Coverage of the intervals (0.95).
    """

    step_s: float = 0.1
    gap_tol_s: float = 0.02
    h_window: int = 5
    h_clusters: int = 75
    h_seed: int = 0
    h_n_init: int = 1
    steer_err_deg: float = 10.0
    speed_err_kmh: float = 5.0
    near_m: float = 40.0
    bend_curvature_1pm: float = 0.005
    bend_heading_deg: float = 15.0
    inside_m: float = 5.0
    inside_after_s: float = 1.0
    approach_m: float = 50.0
    depart_s: float = 5.0
    pass_m: float = 10.0
    pid_tolerance: float = 0.05
    qual_moments: int = 3
    qual_offsets_s: tuple[float, ...] = (0.0, 1.0, 2.0)
    boot_block_s: float = 10.0
    boot_n: int = 2000
    boot_seed: int = 0
    boot_level: float = 0.95

    def __post_init__(self) -> None:
        from mapfeat.errors import ConfigError

        if self.step_s <= 0 or self.gap_tol_s < 0 or self.gap_tol_s >= self.step_s / 2:
            raise ConfigError(
                f"EvalConfig: step_s={self.step_s} and gap_tol_s={self.gap_tol_s} must satisfy "
                "step_s > 0 and 0 <= gap_tol_s < step_s / 2"
            )
        if self.h_window < 2:
            raise ConfigError(f"EvalConfig: h_window must be >= 2, got {self.h_window}")
        if not self.boot_block_s >= 10.0 or self.boot_n < 100 or not 0 < self.boot_level < 1:
            raise ConfigError(
                f"EvalConfig: boot_block_s={self.boot_block_s} must be >= 10 s, boot_n="
                f"{self.boot_n} >= 100 and boot_level={self.boot_level} in (0, 1)"
            )
        if self.h_clusters < 1:
            raise ConfigError(f"EvalConfig: h_clusters must be >= 1, got {self.h_clusters}")


#: The default evaluation configuration (a shared immutable instance).
DEFAULT_CONFIG = EvalConfig()
