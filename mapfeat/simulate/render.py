"""Front-camera frames rendered from the town geometry with numpy only.

A pinhole camera (height 1.3 m, pitched down 4 degrees, 60 degrees horizontal field of
view) looks along the car's heading. Every pixel below the horizon is a fixed ground
point in the car's frame, so each frame only rotates and shifts those points into the
world and tests them against the nearby road segments (a vectorised point-segment
distance): inside a road's half-width is asphalt, with lane markings, zebra stripes and
stop lines from the along/across coordinates of the nearest segment; everything else is
grass; far ground fades into haze; above the horizon is sky. The next traffic light on
the route is drawn as a housing on a pole with its current lamp lit, and pedestrians on
a crossing ahead as small upright figures. Frames are PNG bytes.
"""

from __future__ import annotations

import io
import math

import numpy as np

from mapfeat.simulate.town import ROAD_WIDTH_M, Town

__all__ = ["Renderer", "encode_png", "CAMERA_HEIGHT_M", "CAMERA_PITCH_DEG", "CAMERA_HFOV_DEG"]

CAMERA_HEIGHT_M = 1.3
CAMERA_PITCH_DEG = 4.0
CAMERA_HFOV_DEG = 60.0
_MAX_RANGE_M = 90.0
_CELL_M = 50.0
_BANDS_M = (0.0, 10.0, 30.0, _MAX_RANGE_M + 1.0)

_SKY_TOP = np.array([95, 145, 215], np.float32)
_SKY_HORIZON = np.array([190, 210, 230], np.float32)
_GRASS = np.array([72, 112, 52], np.float32)
_ROAD = np.array([88, 88, 92], np.float32)
_WHITE = np.array([235, 235, 235], np.float32)
_YELLOW = np.array([235, 200, 40], np.float32)
_HAZE = np.array([165, 178, 182], np.float32)
_LAMP = {0: (40, 230, 90), 1: (250, 170, 20), 2: (245, 40, 30)}


class Renderer:
    """Renders frames of one town at one image size.

    Parameters
    ----------
    town
        The road network.
    width, height
        Image size in pixels.
    """

    def __init__(self, town: Town, width: int, height: int) -> None:
        self.W, self.H = int(width), int(height)
        self._build_segments(town)
        self._build_rays()

    # ---------------------------------------------------------------- setup
    def _build_segments(self, town: Town) -> None:
        nb: dict[int, set[int]] = {}
        for w in town.ways:
            for a, b in zip(w.nodes[:-1], w.nodes[1:], strict=True):
                nb.setdefault(a, set()).add(b)
                nb.setdefault(b, set()).add(a)
        junction = {n for n, s in nb.items() if len(s) >= 3}
        tag = town.node_tags
        rows = []
        for w in town.ways:
            hw = ROAD_WIDTH_M[w.highway] / 2
            two_way = w.direction == 0
            style = (
                2
                if w.highway == "motorway"
                else 1
                if w.maxspeed >= 80 and w.highway != "motorway_link"
                else 0
            )
            P = town.pos(w.nodes)
            s0 = 0.0
            for k in range(len(w.nodes) - 1):
                a, b = w.nodes[k], w.nodes[k + 1]
                L = float(np.hypot(*(P[k + 1] - P[k])))
                ta, tb = tag.get(a, {}), tag.get(b, {})
                rows.append(
                    (
                        *P[k], *P[k + 1], L, hw, s0,
                        a in junction, b in junction,
                        ta.get("highway") == "crossing", tb.get("highway") == "crossing",
                        ta.get("highway") == "traffic_signals",
                        tb.get("highway") == "traffic_signals",
                        two_way, style,
                    )
                )  # fmt: skip
                s0 += L
        A = np.array(rows, dtype=np.float64)
        self.ax, self.ay, self.bx, self.by = (A[:, i].astype(np.float32) for i in range(4))
        self.len = A[:, 4].astype(np.float32)
        L = np.maximum(self.len, 1e-3)
        self.ux = ((self.bx - self.ax) / L).astype(np.float32)
        self.uy = ((self.by - self.ay) / L).astype(np.float32)
        self.hw = A[:, 5].astype(np.float32)
        self.s0 = A[:, 6].astype(np.float32)
        (self.ja, self.jb, self.ca, self.cb, self.sa, self.sb, self.two_way) = (
            A[:, i].astype(bool) for i in range(7, 14)
        )
        self.style = A[:, 14].astype(np.int8)
        # uniform grid of segment ids, by the cells their padded bbox touches
        pad = self.hw + 1.0
        x0 = np.minimum(self.ax, self.bx) - pad
        x1 = np.maximum(self.ax, self.bx) + pad
        y0 = np.minimum(self.ay, self.by) - pad
        y1 = np.maximum(self.ay, self.by) + pad
        self._bbox = np.column_stack([x0, y0, x1, y1])
        cells: dict[tuple[int, int], list[int]] = {}
        for s in range(len(x0)):
            for cx in range(int(math.floor(x0[s] / _CELL_M)), int(math.floor(x1[s] / _CELL_M)) + 1):
                for cy in range(
                    int(math.floor(y0[s] / _CELL_M)), int(math.floor(y1[s] / _CELL_M)) + 1
                ):
                    cells.setdefault((cx, cy), []).append(s)
        self._cells = {k: np.array(v, np.int64) for k, v in cells.items()}

    def _build_rays(self) -> None:
        W, H = self.W, self.H
        self.f = (W / 2) / math.tan(math.radians(CAMERA_HFOV_DEG) / 2)
        th = math.radians(CAMERA_PITCH_DEG)
        self._sin, self._cos = math.sin(th), math.cos(th)
        u = (np.arange(W) + 0.5 - W / 2) / self.f
        v = (np.arange(H) + 0.5 - H / 2) / self.f
        xc, yc = np.meshgrid(u, v)
        den = self._sin + yc * self._cos
        ground = den > 1e-6
        t = np.where(ground, CAMERA_HEIGHT_M / np.where(ground, den, 1.0), np.inf)
        F = t * (self._cos - yc * self._sin)
        Lf = -t * xc
        near = ground & (F < _MAX_RANGE_M)
        self._near = np.flatnonzero(near.ravel())
        self._F = F.ravel()[self._near].astype(np.float32)
        self._L = Lf.ravel()[self._near].astype(np.float32)
        # distance bands: near pixels only need near segments
        tan_h = math.tan(math.radians(CAMERA_HFOV_DEG) / 2) * 1.05
        self._bands = []
        for f0, f1 in zip(_BANDS_M[:-1], _BANDS_M[1:], strict=True):
            idx = np.flatnonzero((self._F >= f0) & (self._F < f1))
            if len(idx):
                self._bands.append((f0, f1, f1 * tan_h + 1.0, idx))
        dist = np.hypot(F, Lf).ravel()
        self._fog = (1.0 - np.exp(-dist[self._near] / 140.0)).astype(np.float32)[:, None]
        # background: sky gradient and far haze
        bg = np.empty((H * W, 3), np.float32)
        rows = np.repeat(np.arange(H), W)
        sky = ~ground.ravel()
        horizon_row = H / 2 - self.f * math.tan(th)
        w_sky = np.clip(rows / max(horizon_row, 1.0), 0.0, 1.0)[:, None]
        bg[:] = _HAZE
        bg[sky] = (_SKY_TOP * (1 - w_sky) + _SKY_HORIZON * w_sky)[sky]
        self._bg = bg
        half = math.tan(math.radians(CAMERA_HFOV_DEG) / 2) * 1.1
        self._frustum = np.array(
            [[0.0, -2.0], [0.0, 2.0], [_MAX_RANGE_M, -half * _MAX_RANGE_M],
             [_MAX_RANGE_M, half * _MAX_RANGE_M]], np.float32
        )  # fmt: skip

    # ---------------------------------------------------------------- frames
    def _candidates(self, x: float, y: float, c: float, s: float) -> np.ndarray:
        fx = x + self._frustum[:, 0] * c - self._frustum[:, 1] * s
        fy = y + self._frustum[:, 0] * s + self._frustum[:, 1] * c
        x0, x1, y0, y1 = fx.min(), fx.max(), fy.min(), fy.max()
        ids = [
            self._cells[k]
            for cx in range(int(math.floor(x0 / _CELL_M)), int(math.floor(x1 / _CELL_M)) + 1)
            for cy in range(int(math.floor(y0 / _CELL_M)), int(math.floor(y1 / _CELL_M)) + 1)
            if (k := (cx, cy)) in self._cells
        ]
        if not ids:
            return np.zeros(0, np.int64)
        seg = np.unique(np.concatenate(ids))
        bb = self._bbox[seg]
        keep = (bb[:, 0] <= x1) & (bb[:, 2] >= x0) & (bb[:, 1] <= y1) & (bb[:, 3] >= y0)
        return seg[keep]

    def render(
        self,
        x: float,
        y: float,
        psi: float,
        light: tuple[float, float, float, int] | None = None,
        pedestrians: list[tuple[float, float]] | None = None,
    ) -> np.ndarray:
        """One RGB frame (uint8, H x W x 3) from pose ``(x, y, psi)``.

        Parameters
        ----------
        x, y, psi
            Camera position (m) and heading (rad, counter-clockwise from east).
        light
            ``(X, Y, Z, state)`` of a traffic light housing centre (world m, state 0
            green, 1 amber, 2 red), or ``None``.
        pedestrians
            World ``(X, Y)`` of pedestrians to draw.
        """
        c, s = math.cos(psi), math.sin(psi)
        gx = (x + self._F * c - self._L * s).astype(np.float32)
        gy = (y + self._F * s + self._L * c).astype(np.float32)
        img = self._bg.copy()
        col = np.broadcast_to(_GRASS, (len(gx), 3)).copy()
        tex = np.sin(gx * 12.9898 + gy * 78.233) * 43758.5453
        tex = (tex - np.floor(tex) - 0.5).astype(np.float32)[:, None]
        seg = self._candidates(x, y, c, s)
        if len(seg):
            # segment endpoints and directions in the car frame (F ahead, L left)
            ex, ey = self.ax[seg] - x, self.ay[seg] - y
            fa, la_ = ex * c + ey * s, ey * c - ex * s
            ex, ey = self.bx[seg] - x, self.by[seg] - y
            fb, lb = ex * c + ey * s, ey * c - ex * s
            uf = self.ux[seg] * c + self.uy[seg] * s
            ul = self.uy[seg] * c - self.ux[seg] * s
            hws = self.hw[seg]
            fmin, fmax = np.minimum(fa, fb) - hws, np.maximum(fa, fb) + hws
            lmin, lmax = np.minimum(la_, lb) - hws, np.maximum(la_, lb) + hws
            n = len(gx)
            best_m = np.full(n, np.inf, np.float32)
            best_j = np.zeros(n, np.int64)
            best_al = np.zeros(n, np.float32)
            best_la = np.zeros(n, np.float32)
            for f0, f1, lh, idx in self._bands:
                k = np.flatnonzero((fmax >= f0) & (fmin <= f1) & (lmax >= -lh) & (lmin <= lh))
                if len(k) == 0:
                    continue
                dx = self._F[idx, None] - fa[k]
                dy = self._L[idx, None] - la_[k]
                along = dx * uf[k] + dy * ul[k]
                lat = dy * uf[k] - dx * ul[k]
                over = along - np.clip(along, 0.0, self.len[seg[k]])
                m = np.sqrt(over * over + lat * lat) - hws[k]
                jj = np.argmin(m, axis=1)
                r = np.arange(len(idx))
                best_m[idx] = m[r, jj]
                best_j[idx] = seg[k[jj]]
                best_al[idx] = along[r, jj]
                best_la[idx] = lat[r, jj]
            on = best_m < 0
            sj = best_j[on]
            al, la = best_al[on], best_la[on]
            L, hw = self.len[sj], self.hw[sj]
            rc = np.broadcast_to(_ROAD, (len(sj), 3)).copy()
            free = ~((self.ja[sj] & (al < 7.0)) | (self.jb[sj] & (al > L - 7.0)))
            pos = al + self.s0[sj]
            st = self.style[sj]
            white = (
                free & self.two_way[sj] & (st != 2) & (np.abs(la) < 0.07) & (np.mod(pos, 9.0) < 3.0)
            )
            white |= (st == 2) & (np.abs(la) < 0.08) & (np.mod(pos, 18.0) < 6.0) & free
            white |= (st >= 1) & free & (np.abs(np.abs(la) - (hw - 0.35)) < 0.08)
            white |= self.sb[sj] & (la < 0) & (al > L - 6.4) & (al < L - 6.0)
            white |= self.sa[sj] & (la > 0) & (al > 6.0) & (al < 6.4)
            zebra = ((self.ca[sj] & (al < 2.0)) | (self.cb[sj] & (al > L - 2.0))) & (
                np.mod(la + 10.0, 1.0) < 0.5
            )
            rc[white] = _WHITE
            rc[zebra] = _YELLOW
            col[on] = rc
        col = col * (1.0 + 0.12 * tex)
        col = col * (1.0 - self._fog) + _HAZE * self._fog
        img[self._near] = col
        out = np.clip(img, 0, 255).astype(np.uint8).reshape(self.H, self.W, 3)
        if light is not None:
            self._draw_light(out, x, y, c, s, light)
        for px, py in pedestrians or ():
            self._draw_box(out, x, y, c, s, px, py, 0.0, 1.7, 0.5, (200, 60, 140))
        return out

    def _project(self, x, y, c, s, X, Y, Z):
        dxw, dyw = X - x, Y - y
        F = dxw * c + dyw * s
        Lw = -dxw * s + dyw * c
        U = Z - CAMERA_HEIGHT_M
        zc = F * self._cos - U * self._sin
        if zc < 1.0:
            return None
        upc = F * self._sin + U * self._cos
        return self.W / 2 - self.f * Lw / zc, self.H / 2 - self.f * upc / zc, zc

    def _draw_box(self, img, x, y, c, s, X, Y, z0, z1, width, color) -> None:
        top = self._project(x, y, c, s, X, Y, z1)
        bot = self._project(x, y, c, s, X, Y, z0)
        if top is None or bot is None:
            return
        half = max(0.5, self.f * width / 2 / top[2])
        u0, u1 = int(round(top[0] - half)), int(round(top[0] + half)) + 1
        v0, v1 = int(round(top[1])), int(round(bot[1])) + 1
        u0, u1 = max(u0, 0), min(u1, self.W)
        v0, v1 = max(v0, 0), min(v1, self.H)
        if u0 < u1 and v0 < v1:
            img[v0:v1, u0:u1] = color

    def _draw_light(self, img, x, y, c, s, light) -> None:
        X, Y, Z, state = light
        self._draw_box(img, x, y, c, s, X, Y, 0.0, Z - 0.45, 0.12, (70, 70, 70))  # pole
        self._draw_box(img, x, y, c, s, X, Y, Z - 0.45, Z + 0.45, 0.35, (25, 25, 25))
        zc = {2: Z + 0.28, 1: Z, 0: Z - 0.28}[int(state)]
        self._draw_box(img, x, y, c, s, X, Y, zc - 0.12, zc + 0.12, 0.25, _LAMP[int(state)])


def encode_png(img: np.ndarray) -> bytes:
    """PNG bytes of an RGB uint8 image (deterministic)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img, "RGB").save(buf, format="PNG", compress_level=1)
    return buf.getvalue()
