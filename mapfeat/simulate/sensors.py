"""Sensor models: GPS (noise, Gauss-Markov bias, outages, multipath) and CAN."""

from __future__ import annotations

import math

import numpy as np

from mapfeat.simulate.config import SimConfig
from mapfeat.simulate.driver import Trajectory

__all__ = ["gps_fixes", "can_samples"]


def gps_fixes(
    traj: Trajectory, config: SimConfig, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """GPS fixes at ``config.gps_hz`` from the true trajectory.

    Error model per axis: white Gaussian noise (``gps_sigma_m``) plus a first-order
    Gauss-Markov bias (stationary sigma ``gps_bias_sigma_m``, correlation time
    ``gps_bias_tau_s``); outages (Poisson, ``gps_outages_per_hour``, each lasting
    ``gps_outage_min_s``..``gps_outage_max_s``) drop fixes; a fraction
    ``gps_outlier_prob`` of the fixes is displaced by a multipath error of
    ``gps_outlier_min_m``..``gps_outlier_max_m`` in a random direction. ``accuracy_m``
    is the receiver's estimate: the nominal error sigma times a random factor in
    [0.8, 1.25] (outliers are not flagged: real receivers rarely notice multipath).

    Returns
    -------
    dict
        ``t`` (s since the drive's start), ``x``, ``y`` (m, local projection) and
        ``accuracy_m`` of the fixes kept.
    """
    T = traj.t[-1]
    n = int(math.floor(T * config.gps_hz + 1e-9)) + 1
    t = np.arange(n) / config.gps_hz
    x = np.interp(t, traj.t, traj.x)
    y = np.interp(t, traj.t, traj.y)
    dt = 1.0 / config.gps_hz
    phi = math.exp(-dt / config.gps_bias_tau_s)
    sb = config.gps_bias_sigma_m
    bias = np.empty((n, 2))
    drive = rng.normal(0.0, sb * math.sqrt(1 - phi * phi), (n, 2))
    bias[0] = rng.normal(0.0, sb, 2)
    for k in range(1, n):  # n is small (1 Hz): a plain AR(1) recursion
        bias[k] = phi * bias[k - 1] + drive[k]
    white = rng.normal(0.0, config.gps_sigma_m, (n, 2))
    ex, ey = bias[:, 0] + white[:, 0], bias[:, 1] + white[:, 1]
    outlier = rng.random(n) < config.gps_outlier_prob
    mag = rng.uniform(config.gps_outlier_min_m, config.gps_outlier_max_m, n)
    ang = rng.uniform(0.0, 2 * np.pi, n)
    ex = np.where(outlier, ex + mag * np.cos(ang), ex)
    ey = np.where(outlier, ey + mag * np.sin(ang), ey)
    keep = np.ones(n, bool)
    n_out = rng.poisson(config.gps_outages_per_hour * T / 3600.0)
    starts = rng.uniform(0.0, T, n_out)
    durs = rng.uniform(config.gps_outage_min_s, config.gps_outage_max_s, n_out)
    for s0, d in zip(starts, durs, strict=True):
        keep &= ~((t >= s0) & (t < s0 + d))
    keep[0] = True  # every drive has a first fix
    sigma = math.hypot(config.gps_sigma_m, sb)
    acc = np.round(sigma * rng.uniform(0.8, 1.25, n), 1)
    return {"t": t[keep], "x": (x + ex)[keep], "y": (y + ey)[keep], "accuracy_m": acc[keep]}


def can_samples(
    traj: Trajectory, config: SimConfig, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """CAN samples at 10 Hz: steering-wheel angle (deg, left positive) and wheel speed.

    ``steering_deg`` is the road-wheel angle times ``steering_ratio`` plus sensor noise
    (sigma 0.2 deg), quantised to 0.1 deg and clipped to [-720, 720]; ``speed_kmh`` the
    true speed plus noise (sigma 0.1 km/h), quantised to 0.01 km/h, never negative.
    """
    n = len(traj.t)
    steer = np.degrees(traj.delta) * config.steering_ratio + rng.normal(0.0, 0.2, n)
    steer = np.clip(np.round(steer, 1), -720.0, 720.0)
    speed = traj.v * 3.6 + rng.normal(0.0, 0.1, n)
    speed = np.where(traj.v > 0, np.clip(np.round(speed, 2), 0.0, 180.0), 0.0)
    return {"steering_deg": steer + 0.0, "speed_kmh": speed + 0.0}
