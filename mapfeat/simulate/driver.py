"""The human-like driver: a reference path, speed control and pure-pursuit steering.

The route (OSM nodes) becomes a reference path: the centre line resampled every 0.5 m,
smoothed with a Gaussian (sigma 5 m, which rounds a right-angle turn to a radius of
about 8 m) and offset to the right-hand lane centre (``lane_offset_m`` on two-way roads
and on the right lane of the motorway; 0 on one-lane one-way roads). The car is a
kinematic bicycle model that follows this path with pure pursuit (Coulter 1992);
its speed comes from an IDM free-road term (Treiber et al. 2000) towards the local
target speed, a constant-deceleration anticipation of every lower target ahead (speed
limits, curve speeds ``sqrt(a_lat / kappa)``, give-way signs) and of dynamic stops
(red and amber lights, pedestrians on a crossing, cross traffic at a give-way sign),
all limited in jerk. See ``docs/simulate.md`` for the parameters and their sources.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.signal import lfilter

from mapfeat.simulate.town import Town

__all__ = [
    "DriverParams",
    "draw_driver",
    "RefPath",
    "build_path",
    "Events",
    "build_events",
    "Trajectory",
    "drive",
    "STOP_LINE_BEFORE_SIGNAL_M",
    "STOP_LINE_BEFORE_CROSSING_M",
    "STEER_LIMIT_RAD",
    "DL",
]

#: Sample spacing of the reference path (m).
DL = 0.5
#: Road-wheel angle limit (rad): the steering lock.
STEER_LIMIT_RAD = 0.6
#: Stop line of a signalised junction: this far (m along the route) before the node.
STOP_LINE_BEFORE_SIGNAL_M = 6.0
#: Where a car waits for pedestrians: this far before the crossing node.
STOP_LINE_BEFORE_CROSSING_M = 3.0
_SMOOTH_SIGMA_M = 5.0
_STOP_GAP_M = 0.8  # the car stops this far before a stop line
# pure pursuit re-localises by the nearest path point (within the next 30 m) when the car
# is farther than this from its projected point; normal driving stays well inside it
_LOST_M = 4.0
_RELOCATE_PTS = 60


@dataclass(frozen=True)
class DriverParams:
    """One driver's parameters (drawn per drive, see :func:`draw_driver`)."""

    speed_factor: float  # chosen speed / legal limit on a free straight road
    a_lat: float  # accepted lateral acceleration in curves, m/s^2
    a_max: float  # IDM maximum acceleration, m/s^2
    b_comf: float  # comfortable deceleration, m/s^2
    jerk: float  # comfortable jerk limit, m/s^3
    reaction_s: float  # perception-reaction lag to lights and pedestrians, s
    lookahead_s: float  # pure-pursuit look-ahead time, s
    steer_tau_s: float  # first-order lag of the steering, s
    lateral_sigma_m: float  # slow lateral wander (Ornstein-Uhlenbeck), m
    speed_noise: float  # slow relative speed wander below the target
    give_way_kmh: float  # speed at a give-way line when the road is clear, km/h
    give_way_stop_prob: float  # probability of cross traffic forcing a stop there

    def to_dict(self) -> dict:
        return asdict(self)


def draw_driver(rng: np.random.Generator) -> DriverParams:
    """Draw one driver's parameters (ranges documented in ``docs/simulate.md``)."""
    u = rng.uniform
    return DriverParams(
        speed_factor=round(float(u(0.9, 1.08)), 3),
        a_lat=round(float(u(2.0, 2.8)), 3),
        a_max=round(float(u(1.0, 1.6)), 3),
        b_comf=round(float(u(1.5, 2.2)), 3),
        jerk=round(float(u(1.5, 2.5)), 3),
        reaction_s=round(float(u(0.6, 1.2)), 3),
        lookahead_s=round(float(u(0.8, 1.2)), 3),
        steer_tau_s=round(float(u(0.12, 0.25)), 3),
        lateral_sigma_m=round(float(u(0.1, 0.25)), 3),
        speed_noise=round(float(u(0.01, 0.04)), 3),
        give_way_kmh=round(float(u(10.0, 18.0)), 3),
        give_way_stop_prob=0.35,
    )


@dataclass(frozen=True)
class RefPath:
    """The reference path of a route, sampled every :data:`DL` metres of its own length.

    Attributes
    ----------
    route
        OSM node ids driven, int64[K].
    s_nodes
        Along-route distance of each route node on the raw centre line (m), float64[K].
    x, y, tx, ty
        Lane-centre points and unit tangents, float64[M].
    s
        Along-route (centre-line) distance of each sample, non-decreasing, float64[M].
    kappa
        Signed curvature of the lane-centre path (1/m, left positive), float64[M].
    limit
        Legal limit at each sample (m/s), float64[M].
    """

    route: np.ndarray
    s_nodes: np.ndarray
    x: np.ndarray
    y: np.ndarray
    tx: np.ndarray
    ty: np.ndarray
    s: np.ndarray
    kappa: np.ndarray
    limit: np.ndarray

    @property
    def length(self) -> float:
        return (len(self.x) - 1) * DL

    def ell_of_s(self, s: np.ndarray) -> np.ndarray:
        """Path length at centre-line distance ``s``."""
        return np.interp(s, self.s, np.arange(len(self.s)) * DL)


def build_path(town: Town, route: list[int], lane_offset_m: float) -> RefPath:
    """Turn a node route into the smoothed right-lane reference path.

    Parameters
    ----------
    town
        The network (positions, ways).
    route
        OSM node ids in driving order; consecutive ids must be a drivable way segment.
    lane_offset_m
        Offset of the right-hand lane centre on two-way roads and the motorway.

    Returns
    -------
    RefPath
        The path sampled every :data:`DL` metres of its own length.
    """
    route = np.asarray(route, dtype=np.int64)
    P = town.pos(route)
    seg = np.hypot(*np.diff(P, axis=0).T)
    s_nodes = np.r_[0.0, np.cumsum(seg)]
    way_of = _segment_ways(town, route)
    lim = np.array([town.ways[w].maxspeed / 3.6 for w in way_of])
    off = np.array(
        [lane_offset_m if (town.ways[w].direction == 0 or town.ways[w].highway == "motorway")
         else 0.0 for w in way_of]
    )  # fmt: skip
    S = s_nodes[-1]
    s_grid = np.r_[np.arange(0.0, S, DL), S]
    xr = np.interp(s_grid, s_nodes, P[:, 0])
    yr = np.interp(s_grid, s_nodes, P[:, 1])
    k = np.clip(np.searchsorted(s_nodes, s_grid, side="right") - 1, 0, len(seg) - 1)
    sig = _SMOOTH_SIGMA_M / DL
    xs = gaussian_filter1d(xr, sig, mode="nearest")
    ys = gaussian_filter1d(yr, sig, mode="nearest")
    tx, ty = _unit(np.gradient(xs), np.gradient(ys))
    o = gaussian_filter1d(off[k], sig, mode="nearest")
    px, py = xs + o * ty, ys - o * tx
    px, py, s_grid = _drop_reversals(px, py, tx, ty, s_grid)
    ell = np.r_[0.0, np.cumsum(np.hypot(np.diff(px), np.diff(py)))]
    ell_u = np.r_[np.arange(0.0, ell[-1], DL)]
    ux, uy = np.interp(ell_u, ell, px), np.interp(ell_u, ell, py)
    us = np.maximum.accumulate(np.interp(ell_u, ell, s_grid))
    utx, uty = _unit(np.gradient(ux), np.gradient(uy))
    psi = np.unwrap(np.arctan2(uty, utx))
    kappa = gaussian_filter1d(np.gradient(psi) / DL, 2.0, mode="nearest")
    ku = np.clip(np.searchsorted(s_nodes, us, side="right") - 1, 0, len(seg) - 1)
    return RefPath(route, s_nodes, ux, uy, utx, uty, us, kappa, lim[ku])


def _drop_reversals(px, py, tx, ty, s_grid):
    """Drop the points where the offset lane runs against the centre line.

    Offsetting a turn tighter than the lane offset (a hairpin at the route's start, where
    the smoothing has little room) folds the lane back on itself: a cusp whose tangent
    points backwards, where pure pursuit can chase a target inside its own turning
    circle. A point is kept when the step from the last kept point goes forward along
    the centre line; on a path without such folds nothing changes.
    """
    n = len(px)
    keep = np.ones(n, bool)
    dx, dy = np.diff(px), np.diff(py)
    if n < 3 or np.all(dx * tx[1:] + dy * ty[1:] > 0):
        return px, py, s_grid
    last = 0
    for j in range(1, n):
        fwd = (px[j] - px[last]) * tx[j] + (py[j] - py[last]) * ty[j]
        if fwd > 0 or j == n - 1:
            last = j
        else:
            keep[j] = False
    return px[keep], py[keep], s_grid[keep]


def _unit(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.hypot(x, y)
    n = np.where(n > 0, n, 1.0)
    return x / n, y / n


def _segment_ways(town: Town, route: np.ndarray) -> list[int]:
    seg_way = {(a, b): w for a, b, w in town.directed_segments()}
    return [seg_way[(int(a), int(b))] for a, b in zip(route[:-1], route[1:], strict=True)]


@dataclass(frozen=True)
class Events:
    """Dynamic stops along a path, sorted by ``ell`` (path length of the stop line).

    ``kind``: 0 traffic signal, 1 pedestrian crossing, 2 give-way sign. ``ref``: light
    index (signals), node id (crossings), wait time in s (give-way; 0 = road clear).
    ``group``: signal group of the approach (signals only). ``route_k``: index of the
    node in the route.
    """

    ell: np.ndarray
    kind: np.ndarray
    ref: np.ndarray
    group: np.ndarray
    route_k: np.ndarray


def build_events(
    town: Town, path: RefPath, params: DriverParams, rng: np.random.Generator
) -> tuple[Events, np.ndarray]:
    """The dynamic stops of a path and the static give-way speed caps.

    Parameters
    ----------
    town
        The network (node tags, give-way signs, light plans).
    path
        The reference path of the route.
    params
        The driver (give-way speed and the probability of cross traffic).
    rng
        Random source of the give-way waits.

    Returns
    -------
    (Events, numpy.ndarray)
        The events and the path-sample speed cap (m/s) the give-way signs impose.
    """
    light_k = {int(n): i for i, n in enumerate(town.lights.node_id)}
    route = path.route
    P = town.pos(route)
    rows = []
    cap = np.full(len(path.x), np.inf)
    for k in range(1, len(route)):
        n = int(route[k])
        tags = town.node_tags.get(n)
        if not tags:
            continue
        h = tags["highway"]
        if h == "traffic_signals":
            d = P[k] - P[k - 1]
            grp = 0 if abs(d[0]) >= abs(d[1]) else 1
            s_stop = path.s_nodes[k] - STOP_LINE_BEFORE_SIGNAL_M
            rows.append((s_stop, 0, light_k[n], grp, k))
        elif h == "crossing":
            rows.append((path.s_nodes[k] - STOP_LINE_BEFORE_CROSSING_M, 1, n, 0, k))
        elif h == "give_way" and k + 1 < len(route) and town.give_way.get(n) == int(route[k + 1]):
            wait = 0.0 if rng.random() >= params.give_way_stop_prob else float(rng.uniform(1, 4))
            rows.append((path.s_nodes[k], 2, wait, 0, k))
            e = float(path.ell_of_s(path.s_nodes[k]))
            i0, i1 = int(max(0, e - 1.0) / DL), int((e + 2.0) / DL) + 1
            cap[i0:i1] = np.minimum(cap[i0:i1], params.give_way_kmh / 3.6)
    if not rows:
        z = np.zeros(0)
        return Events(z, z.astype(np.int8), z, z.astype(np.int8), z.astype(np.int64)), cap
    a = np.array(rows, dtype=float)
    ell = path.ell_of_s(a[:, 0])
    order = np.argsort(ell, kind="stable")
    return (
        Events(
            ell[order],
            a[order, 1].astype(np.int8),
            a[order, 2],
            a[order, 3].astype(np.int8),
            a[order, 4].astype(np.int64),
        ),
        cap,
    )


@dataclass(frozen=True)
class Trajectory:
    """The true motion at 10 Hz (step ``dt``), arrays of equal length."""

    t: np.ndarray  # s since the drive's start
    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray  # heading, rad counter-clockwise from east
    v: np.ndarray  # m/s
    a: np.ndarray  # m/s^2
    delta: np.ndarray  # road-wheel angle, rad, left positive
    ell: np.ndarray  # path length
    s: np.ndarray  # along-route centre-line distance
    last_k: int  # index of the last route node reached


def _ou(rng: np.random.Generator, n: int, dt: float, tau: float, sigma: float) -> np.ndarray:
    """Stationary Ornstein-Uhlenbeck samples (exact AR(1) discretisation)."""
    phi = math.exp(-dt / tau)
    e = rng.normal(0.0, sigma * math.sqrt(1 - phi * phi), n)
    e[0] = rng.normal(0.0, sigma)
    return lfilter([1.0], [1.0, -phi], e)


def drive(
    path: RefPath,
    events: Events,
    give_way_cap: np.ndarray,
    params: DriverParams,
    town: Town,
    pedestrians: dict[int, np.ndarray],
    t_start: float,
    n_steps: int,
    rng: np.random.Generator,
    wheelbase: float = 2.7,
    dt: float = 0.1,
) -> Trajectory:
    """Simulate the car along ``path`` for at most ``n_steps`` steps of ``dt``.

    Parameters
    ----------
    path, events, give_way_cap
        From :func:`build_path` and :func:`build_events`.
    params
        The driver.
    town
        For the light plans.
    pedestrians
        ``{crossing node: (m, 2) [start, end] epoch s}``: when someone is on or at the
        crossing.
    t_start
        Epoch second of step 0.
    n_steps
        Number of steps; the drive ends earlier at the end of the path.
    rng
        Random source of the slow noises.
    wheelbase, dt
        Vehicle wheelbase (m) and time step (s).
    """
    p = params
    vcap = np.minimum(
        path.limit * p.speed_factor, np.sqrt(p.a_lat / np.maximum(np.abs(path.kappa), 1e-5))
    )
    vcap = np.minimum(vcap, give_way_cap)
    end_i = len(path.x) - 1
    vcap[max(0, end_i - 20) :] = 0.0  # stop at the end of the route
    vcap2 = vcap * vcap
    dist = np.arange(0, 600) * DL  # window offsets
    lat_noise = _ou(rng, n_steps, dt, 6.0, p.lateral_sigma_m)
    spd_noise = np.abs(_ou(rng, n_steps, dt, 20.0, p.speed_noise))
    X, Y = path.x.tolist(), path.y.tolist()
    TX, TY = path.tx.tolist(), path.ty.tolist()
    VC = vcap.tolist()
    ev_ell, ev_kind = events.ell.tolist(), events.kind.tolist()
    ev_ref, ev_grp = events.ref.tolist(), events.group.tolist()
    n_ev = len(ev_ell)
    ev_state = [0] * n_ev  # signals: 1 go-decided; crossings: 1 passing; give-way: 1 released
    ev_wait = [0.0] * n_ev
    lights = town.lights
    L_cyc, L_t0 = lights.cycle_s.tolist(), lights.t0.tolist()
    L_gs, L_g = lights.green_start_s.tolist(), lights.green_s.tolist()
    amber = lights.amber_s

    def light(k: int, g: int, t: float) -> tuple[int, float]:
        ph = (t - L_t0[k]) % L_cyc[k]
        rel = (ph - L_gs[k][g]) % L_cyc[k]
        if rel < L_g[k][g]:
            return 0, 0.0
        if rel < L_g[k][g] + amber:
            return 1, L_g[k][g] + amber - rel
        return 2, 0.0

    ped = {int(n): (iv[:, 0].tolist(), iv[:, 1].tolist()) for n, iv in pedestrians.items()}

    def occupied(n: int, t: float) -> bool:
        st, en = ped.get(n, ((), ()))
        j = np.searchsorted(st, t + 1.5)  # seen 1.5 s before stepping on
        return j > 0 and en[j - 1] >= t

    x, y = X[0], Y[0]
    psi = math.atan2(TY[0], TX[0])
    v = a = delta = 0.0
    ell = 0.0
    ev0 = 0
    out = np.empty((n_steps, 8))
    b_start = 0.6 * p.b_comf
    n = 0
    for step in range(n_steps):
        t = t_start + step * dt
        # --- where am I on the path
        i = min(int(ell / DL), end_i)
        for _ in range(2):
            e_new = i * DL + (x - X[i]) * TX[i] + (y - Y[i]) * TY[i]
            ell = max(ell, min(e_new, end_i * DL))
            i = min(int(ell / DL + 0.5), end_i)
        if (x - X[i]) ** 2 + (y - Y[i]) ** 2 > _LOST_M**2:
            # off the path (circling at full lock, say): projecting on the tangent of a
            # point it has left behind never advances, so take the nearest point ahead
            hi = min(i + _RELOCATE_PTS, end_i)
            d2 = (path.x[i : hi + 1] - x) ** 2 + (path.y[i : hi + 1] - y) ** 2
            i = i + int(np.argmin(d2))
            ell = max(ell, i * DL)
        out[step] = (t - t_start, x, y, psi, v, a, delta, ell)
        n = step + 1
        if i >= end_i - 2:
            break
        # --- longitudinal: free term towards the local target
        v0 = max(VC[i] * (1.0 - spd_noise[step]), 0.0)
        if v0 <= 0.05:
            a_free = -p.b_comf if v > 0 else 0.0
        elif v <= v0:
            a_free = p.a_max * (1.0 - (v / v0) ** 4)
        else:
            a_free = -p.b_comf * (1.0 - (v0 / v) ** (p.a_max * 4.0 / p.b_comf))
        a_cmd = a_free
        # anticipation of lower targets ahead (constant deceleration to reach each)
        win = min(600, int((v * v / 1.0 + 20.0) / DL), end_i - i)
        urgent = False
        if win > 2:
            c2 = vcap2[i + 1 : i + win]
            q = float(np.max((v * v - c2) / (2.0 * np.maximum(dist[1:win] - 2.0, 0.5))))
            if q >= 0.3 * p.b_comf:
                a_cmd = min(a_cmd, -q)
                urgent = q > 1.5 * p.b_comf
        # dynamic stops
        t_seen = t - p.reaction_s
        while ev0 < n_ev and ev_ell[ev0] < ell - 0.5:
            ev0 += 1
        j = ev0
        hold = False
        while j < n_ev and ev_ell[j] - ell < 150.0:
            gap = ev_ell[j] - ell
            kind = ev_kind[j]
            q_stop = v * v / (2.0 * max(gap - _STOP_GAP_M, 0.1))
            stop = False
            if kind == 0:  # traffic signal
                k, g = int(ev_ref[j]), ev_grp[j]
                st, _ = light(k, g, t_seen)
                if st == 0:
                    ev_state[j] = 0
                elif ev_state[j] == 0:  # first sight of amber or red: decide once
                    _, rem = light(k, g, t)
                    il = min(i + int(gap / DL), end_i)
                    v_line = min(v, VC[il])
                    t_line = gap / max(0.5 * (v + v_line), 0.5)
                    can_pass = st == 1 and gap > 0 and t_line < rem - 0.3
                    ev_state[j] = 1 if can_pass and q_stop > p.b_comf else 2
                elif ev_state[j] == 1 and st == 2 and gap > 0.5:
                    ev_state[j] = 2  # misjudged: stop after all
                stop = ev_state[j] == 2
            elif kind == 1:  # pedestrian crossing
                if ev_state[j] == 0 and occupied(int(ev_ref[j]), t_seen):
                    if q_stop <= 3.0 or v < 1.0:
                        stop = True
                    else:
                        ev_state[j] = 1  # too close to stop: the pedestrian lets it pass
            elif ev_state[j] == 0 and ev_ref[j] > 0:  # give-way with cross traffic
                stop = True
                if v < 0.2 and gap - _STOP_GAP_M < 3.0:
                    ev_wait[j] += dt
                    if ev_wait[j] >= ev_ref[j]:
                        ev_state[j] = 1
            if stop:
                rem_d = gap - _STOP_GAP_M
                if rem_d <= 0.02 or (v < 0.15 and rem_d < 3.0):
                    hold = True
                elif q_stop >= b_start or rem_d < 4.0:
                    a_cmd = min(a_cmd, -q_stop)
                    urgent = urgent or q_stop > 1.5 * p.b_comf
                elif v < 2.0:  # creep up to the line
                    a_cmd = min(a_cmd, 0.5 * (1.0 - v / 2.0))
                break
            j += 1
        # jerk limit
        jl = (8.0 if urgent else p.jerk) * dt
        a_new = min(max(a_cmd, a - jl), a + jl)
        if hold:
            a_new = -v / dt if v > 0 else 0.0
        v_new = v + a_new * dt
        if v_new < 0.0:
            v_new = 0.0
            a_new = -v / dt
        # --- lateral: pure pursuit on the lane centre (plus slow wander)
        Ld = max(5.0, p.lookahead_s * v + 2.0)
        jp = min(i + int(Ld / DL), end_i)
        wob = lat_noise[step]
        gx = X[jp] + wob * TY[jp]
        gy = Y[jp] - wob * TX[jp]
        ang = math.atan2(gy - y, gx - x) - psi
        ang = (ang + math.pi) % (2 * math.pi) - math.pi
        dist_g = max(math.hypot(gx - x, gy - y), 1.0)
        d_cmd = math.atan2(2.0 * wheelbase * math.sin(ang), dist_g)
        delta += (d_cmd - delta) * min(1.0, dt / p.steer_tau_s)
        delta = min(max(delta, -STEER_LIMIT_RAD), STEER_LIMIT_RAD)
        vm = 0.5 * (v + v_new)
        dpsi = vm * math.tan(delta) / wheelbase * dt
        pm = psi + 0.5 * dpsi
        x += vm * math.cos(pm) * dt
        y += vm * math.sin(pm) * dt
        psi += dpsi
        v, a = v_new, a_new
    out = out[:n]
    ells = out[:, 7]
    s = np.interp(ells, np.arange(len(path.s)) * DL, path.s)
    last_k = int(np.searchsorted(path.s_nodes, s[-1], side="right") - 1)
    return Trajectory(
        out[:, 0], out[:, 1], out[:, 2], out[:, 3], out[:, 4], out[:, 5], out[:, 6], ells, s,
        last_k,
    )  # fmt: skip
