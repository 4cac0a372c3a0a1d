"""The simulator's one frozen configuration, :class:`SimConfig`."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from mapfeat.errors import ConfigError

__all__ = ["SimConfig", "START_EPOCH_S", "VARIED_PARAMETERS", "vary_config"]

#: What ``vary_sensors`` draws per drive: the sensor noise and the vehicle parameters that
#: the matcher's dead reckoning assumes (its priors are the defaults below).
VARIED_PARAMETERS: tuple[str, ...] = (
    "gps_sigma_m",
    "gps_bias_sigma_m",
    "gps_bias_tau_s",
    "steering_ratio",
    "wheelbase_m",
)

#: 2019-06-01T08:00:00Z: the first drive starts here, so a seed gives byte-identical output.
START_EPOCH_S = 1_559_376_000


@dataclass(frozen=True)
class SimConfig:
    """Parameters of one simulator run.

    Parameters
    ----------
    seed
        Seed of every random draw (town, drivers, pedestrians, sensor noise).
    minutes
        Simulated driving time of **each** drive, in minutes (> 0).
    drives
        Number of drives (named ``drive_000``, ``drive_001``, ...).
    gps_hz
        GPS fix rate in Hz, (0, 10].
    frames
        Render front-camera frames (``frames.parquet``); ``False`` is ``--no-frames``.
    image_width, image_height
        Frame size in pixels.
    origin_lat, origin_lon
        WGS84 position of the town centre (default: Zürich).
    start_epoch_s
        UTC epoch second at which ``drive_000`` starts; drive k starts
        ``k * (minutes + 5)`` minutes later.
    gps_sigma_m
        Standard deviation of the white GPS noise per axis (m).
    gps_bias_sigma_m, gps_bias_tau_s
        Stationary standard deviation (m, per axis) and correlation time (s) of the
        first-order Gauss-Markov GPS bias.
    gps_outages_per_hour, gps_outage_min_s, gps_outage_max_s
        Mean rate of GPS outages and the range of their durations.
    gps_outlier_prob, gps_outlier_min_m, gps_outlier_max_m
        Probability that a fix is a multipath outlier and the range of its offset.
    steering_ratio
        Steering-wheel angle / road-wheel angle.
    wheelbase_m
        Wheelbase of the kinematic bicycle model.
    lane_offset_m
        Offset of the right-hand lane centre from a two-way road's centre line.
    vary_sensors
        0 (the default): every drive has the parameters above. ``v`` in (0, 1): each
        drive draws each of :data:`VARIED_PARAMETERS` uniformly within ±``v`` × its
        value here (``v`` = 0.5: ±50 %), recorded in ``truth/<drive>/driver.json`` under
        ``sensors``, so the matcher can be measured away from its priors.
    truth_features
        Write ``truth/<drive>/features.parquet`` (needs ``mapfeat.graph`` and
        ``mapfeat.extract``).
    progress
        Show tqdm progress bars on stderr.
    """

    seed: int = 0
    minutes: float = 10.0
    drives: int = 2
    gps_hz: float = 1.0
    frames: bool = True
    image_width: int = 128
    image_height: int = 64
    origin_lat: float = 47.37
    origin_lon: float = 8.54
    start_epoch_s: int = START_EPOCH_S
    gps_sigma_m: float = 2.5
    gps_bias_sigma_m: float = 2.0
    gps_bias_tau_s: float = 60.0
    gps_outages_per_hour: float = 6.0
    gps_outage_min_s: float = 4.0
    gps_outage_max_s: float = 25.0
    gps_outlier_prob: float = 0.005
    gps_outlier_min_m: float = 15.0
    gps_outlier_max_m: float = 40.0
    steering_ratio: float = 15.0
    wheelbase_m: float = 2.7
    lane_offset_m: float = 1.75
    vary_sensors: float = 0.0
    truth_features: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ConfigError:
            return ConfigError(f"SimConfig {name}={getattr(self, name)!r}: {why}")

        for name in ("minutes", "gps_hz", "steering_ratio", "wheelbase_m", "gps_bias_tau_s"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise bad(name, "must be a finite number > 0")
        if self.minutes > 24 * 60:
            raise bad("minutes", "must be at most 1440 (one day per drive)")
        if self.gps_hz > 10:
            raise bad("gps_hz", "must be at most 10 (the truth is sampled at 10 Hz)")
        if not isinstance(self.drives, int) or not 1 <= self.drives <= 1000:
            raise bad("drives", "must be an integer in [1, 1000]")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise bad("seed", "must be an integer >= 0")
        for name in ("image_width", "image_height"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 8 <= v <= 1024:
                raise bad(name, "must be an integer in [8, 1024]")
        if not -80 <= self.origin_lat <= 80 or not -180 <= self.origin_lon <= 180:
            raise ConfigError(
                f"SimConfig origin ({self.origin_lat}, {self.origin_lon}) out of range"
            )
        for name in (
            "gps_sigma_m",
            "gps_bias_sigma_m",
            "gps_outages_per_hour",
            "gps_outlier_prob",
            "lane_offset_m",
        ):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                raise bad(name, "must be a finite number >= 0")
        v = self.vary_sensors
        if not isinstance(v, int | float) or not math.isfinite(v) or not 0 <= v < 1:
            raise bad("vary_sensors", "must be a number in [0, 1) (0.5: each drive ±50 %)")
        if self.gps_outlier_prob > 1:
            raise bad("gps_outlier_prob", "must be a probability in [0, 1]")
        if not 0 < self.gps_outage_min_s <= self.gps_outage_max_s:
            raise bad("gps_outage_min_s", "need 0 < gps_outage_min_s <= gps_outage_max_s")
        if not 0 <= self.gps_outlier_min_m <= self.gps_outlier_max_m:
            raise bad("gps_outlier_min_m", "need 0 <= gps_outlier_min_m <= gps_outlier_max_m")

    def to_dict(self) -> dict:
        """The configuration as a JSON-able dict."""
        return asdict(self)


def vary_config(config: SimConfig, drive: int) -> tuple[SimConfig, dict[str, float]]:
    """The configuration of drive number ``drive`` under ``config.vary_sensors``.

    Parameters
    ----------
    config
        The run's configuration.
    drive
        Drive number (0 for ``drive_000``).

    Returns
    -------
    SimConfig
        ``config`` itself when ``vary_sensors`` is 0, else a copy with every parameter
        of :data:`VARIED_PARAMETERS` multiplied by a factor drawn uniformly in
        [1 − v, 1 + v] (its own seed sequence ``[seed, 4, drive]``, so the other draws
        of the drive are unchanged).
    dict
        The drawn values (empty when ``vary_sensors`` is 0).
    """
    v = config.vary_sensors
    if v == 0:
        return config, {}
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, 4, drive]))
    factors = rng.uniform(1.0 - v, 1.0 + v, len(VARIED_PARAMETERS))
    drawn = {
        name: round(float(getattr(config, name) * f), 4)
        for name, f in zip(VARIED_PARAMETERS, factors, strict=True)
    }
    return replace(config, **drawn), drawn
