"""Plane geometry of the synthetic town: projection, rounded polylines, winding roads."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "LocalProjection",
    "densify",
    "fillet_pieces",
    "road_polyline",
    "bezier",
    "wrap_deg",
]


@dataclass(frozen=True)
class LocalProjection:
    """Transverse Mercator centred on the town: metres east/north of ``(lat0, lon0)``.

    Parameters
    ----------
    lat0, lon0
        WGS84 degrees of the origin.
    """

    lat0: float
    lon0: float

    @property
    def crs(self) -> str:
        """The PROJ string of the projection."""
        return (
            f"+proj=tmerc +lat_0={self.lat0} +lon_0={self.lon0} +k=1 +x_0=0 +y_0=0 "
            "+ellps=WGS84 +units=m +no_defs"
        )

    def _transformer(self, inverse: bool):
        from pyproj import Transformer

        if inverse:
            return Transformer.from_crs(self.crs, "EPSG:4326", always_xy=True)
        return Transformer.from_crs("EPSG:4326", self.crs, always_xy=True)

    def to_lonlat(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Metres to WGS84 ``(lon, lat)`` degrees, vectorised."""
        lon, lat = self._transformer(True).transform(np.asarray(x, float), np.asarray(y, float))
        return np.asarray(lon), np.asarray(lat)

    def to_xy(self, lon: np.ndarray, lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """WGS84 degrees to metres ``(x, y)``, vectorised."""
        x, y = self._transformer(False).transform(np.asarray(lon, float), np.asarray(lat, float))
        return np.asarray(x), np.asarray(y)


def wrap_deg(a: np.ndarray) -> np.ndarray:
    """Wrap angles in degrees to [-180, 180)."""
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def densify(a: np.ndarray, b: np.ndarray, step: float) -> np.ndarray:
    """Points from ``a`` to ``b`` (both included) at most ``step`` apart, shape (n, 2)."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    n = max(1, int(np.ceil(np.hypot(*(b - a)) / step)))
    u = np.linspace(0.0, 1.0, n + 1)[:, None]
    return a + u * (b - a)


def bezier(p0, t0, p3, t3, step: float) -> np.ndarray:
    """Cubic Bézier from ``p0`` (unit tangent ``t0``) to ``p3`` (unit tangent ``t3``)."""
    p0, t0, p3, t3 = (np.asarray(v, float) for v in (p0, t0, p3, t3))
    L = np.hypot(*(p3 - p0))
    p1 = p0 + t0 * L / 3.0
    p2 = p3 - t3 * L / 3.0
    n = max(2, int(np.ceil(L / step)))
    u = np.linspace(0.0, 1.0, n + 1)[:, None]
    return (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * p1 + 3 * (1 - u) * u**2 * p2 + u**3 * p3


def fillet_pieces(waypoints: np.ndarray, radius: float) -> list[tuple[str, np.ndarray, int]]:
    """Round every corner of a polyline with a circular arc.

    Parameters
    ----------
    waypoints
        (n, 2) corner points.
    radius
        Arc radius in metres (shrunk where a leg is too short for it).

    Returns
    -------
    list of (kind, points, leg)
        ``("line", [a, b], leg)`` for the straight part of leg ``leg`` (from waypoint
        ``leg`` to ``leg + 1``) and ``("arc", (m, 2) points, leg)`` for the arc at the
        corner after that leg, in order.
    """
    P = np.asarray(waypoints, float)
    n = len(P)
    starts = [P[0]]
    ends = []
    arcs = []
    for i in range(1, n - 1):
        d0 = P[i] - P[i - 1]
        d1 = P[i + 1] - P[i]
        l0, l1 = np.hypot(*d0), np.hypot(*d1)
        u0, u1 = d0 / l0, d1 / l1
        turn = np.arctan2(u0[0] * u1[1] - u0[1] * u1[0], u0 @ u1)
        if abs(turn) < 1e-6:
            ends.append(P[i])
            starts.append(P[i])
            arcs.append(None)
            continue
        t = min(radius * np.tan(abs(turn) / 2), 0.45 * l0, 0.45 * l1)
        r = t / np.tan(abs(turn) / 2)
        a = P[i] - u0 * t
        b = P[i] + u1 * t
        normal = np.array([-u0[1], u0[0]]) * np.sign(turn)  # towards the centre
        c = a + normal * r
        ang0 = np.arctan2(*(a - c)[::-1])
        m = max(2, int(np.ceil(abs(turn) * r / 8.0)))
        angs = ang0 + np.sign(turn) * np.linspace(0, abs(turn), m + 1)
        arcs.append(c + r * np.column_stack([np.cos(angs), np.sin(angs)]))
        ends.append(a)
        starts.append(b)
    ends.append(P[-1])
    out: list[tuple[str, np.ndarray, int]] = []
    for leg in range(n - 1):
        out.append(("line", np.array([starts[leg], ends[leg]]), leg))
        if leg < n - 2 and arcs[leg] is not None:
            out.append(("arc", arcs[leg], leg))
    return out


def road_polyline(
    waypoints: np.ndarray,
    radius: float,
    winding: dict[int, tuple[float, float]] | None = None,
    step_straight: float = 60.0,
    step_curve: float = 8.0,
) -> np.ndarray:
    """A rural road: corners rounded by arcs, chosen legs winding.

    Parameters
    ----------
    waypoints
        (n, 2) corner points.
    radius
        Arc radius at the corners.
    winding
        ``{leg: (wavelength_m, amplitude_m)}``: on that leg's straight part (length L)
        the road swings sideways by ``amplitude * (1 - cos(2 pi waves u)) / 2`` (u in
        [0, 1], ``waves = max(1, ceil(L / wavelength))``), a curve with zero offset and
        slope at both ends and peak curvature ``amplitude / 2 * (2 pi waves / L)^2``.
    step_straight, step_curve
        Vertex spacing on straight and curved parts.

    Returns
    -------
    numpy.ndarray
        (m, 2) vertices, no two consecutive ones equal.
    """
    winding = winding or {}
    pts = []
    for kind, p, leg in fillet_pieces(waypoints, radius):
        if kind == "arc":
            pts.append(p[1:-1])
            continue
        a, b = p
        L = np.hypot(*(b - a))
        if L < 1e-6:
            continue
        if leg in winding:
            wavelength, amp = winding[leg]
            waves = max(1, int(np.ceil(L / wavelength)))
            n = max(2, int(np.ceil(L / step_curve)))
            u = np.linspace(0.0, 1.0, n + 1)[:, None]
            d = (b - a) / L
            nrm = np.array([-d[1], d[0]])
            seg = a + u * (b - a) + nrm * (amp * (1 - np.cos(2 * np.pi * waves * u)) / 2)
        else:
            seg = densify(a, b, step_straight)
        pts.append(seg)
    out = np.vstack(pts)
    keep = np.r_[True, np.hypot(*np.diff(out, axis=0).T) > 0.5]
    return out[keep]
