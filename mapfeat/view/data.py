"""What a drive page shows, read from the store and the graph as plain arrays.

:func:`load_drive` reads one drive's partitions (``gps``, ``matched``, ``route``,
``features``, ``can``, ``frames``) and turns them into a :class:`DriveData`: positions in
the graph's local projection (metres), times in milliseconds since the Unix epoch (the
unit of plotly's date axes), the car's position on the 0.1 s grid along the matched
route, and the frames subsampled and re-encoded for embedding. :func:`store_summary` gives
the per-drive figures of the store index.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from mapfeat.errors import InputError
from mapfeat.extract.config import FEATURE_COLUMNS  # the 15 map features, in table order
from mapfeat.extract.route import build_route
from mapfeat.view.config import ViewConfig

__all__ = [
    "FEATURE_COLUMNS",
    "DriveData",
    "Frame",
    "load_drive",
    "nearby_edges",
    "select_frames",
    "store_summary",
]


@dataclass(frozen=True)
class Frame:
    """One embedded camera frame: capture time (epoch ms) and JPEG bytes."""

    t_ms: float
    jpeg: bytes


@dataclass(frozen=True)
class DriveData:
    """Everything a drive page draws, as arrays.

    Attributes
    ----------
    drive_id
        The drive.
    fix_t, fix_x, fix_y
        GPS fixes: epoch ms and projected position (m), one per ``gps`` row.
    fix_edge, fix_dist, fix_prob, fix_segment
        The matcher's result per fix (``edge_id`` −1 where unmatched; NaN / −1 where the
        drive has no ``matched`` partition).
    fix_break_reason
        The matcher's ``break_reason`` per fix where the store has that column, else None.
    route
        ``(segment, seq, edge_id)`` of every ``route`` row, int64[K, 3], in route order.
    grid_t, car_x, car_y
        The feature grid: epoch ms and the car's position along the route (m).
    features
        Column -> float array on the grid (NaN = NULL) for ``edge_id``, ``s_m`` and the
        15 features, except ``other_roads_heading_deg``: a list per step (None = NULL).
    can_t, can_steering, can_speed
        CAN samples (epoch ms, degrees, km/h); empty without CAN.
    frames
        Subsampled frames, in time order.
    frames_total
        Frames of the shown camera in the store (before subsampling).
    matched, extracted
        Whether the drive has ``matched`` / ``features`` partitions.
    """

    drive_id: str
    fix_t: np.ndarray
    fix_x: np.ndarray
    fix_y: np.ndarray
    fix_edge: np.ndarray
    fix_dist: np.ndarray
    fix_prob: np.ndarray
    fix_segment: np.ndarray
    fix_break_reason: np.ndarray | None
    route: np.ndarray
    grid_t: np.ndarray
    car_x: np.ndarray
    car_y: np.ndarray
    features: dict[str, np.ndarray | list]
    can_t: np.ndarray
    can_steering: np.ndarray
    can_speed: np.ndarray
    frames: list[Frame] = field(default_factory=list)
    frames_total: int = 0
    matched: bool = False
    extracted: bool = False


def _ms(ts: pd.Series) -> np.ndarray:
    """Timestamps -> float64 epoch milliseconds (exact for microsecond times)."""
    us = pd.DatetimeIndex(ts).tz_convert("UTC").as_unit("us").asi8
    return us.astype(np.float64) / 1000.0


def _floats(s: pd.Series) -> np.ndarray:
    return pd.to_numeric(s, errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)


def _has(store, table: str, drive_id: str) -> bool:
    return drive_id in set(store.drive_ids(table))


def load_drive(store, graph, drive_id: str, config: ViewConfig = ViewConfig()) -> DriveData:  # noqa: B008
    """Read one drive of ``store`` and lay it out on ``graph``.

    Parameters
    ----------
    store
        A :class:`mapfeat.store.Store`.
    graph
        The :class:`~mapfeat.graph.RoadGraph` the drive was matched on.
    drive_id
        The drive (must have a ``gps`` partition).
    config
        Frame subsampling and encoding.

    Returns
    -------
    DriveData
        The page's arrays.

    Raises
    ------
    InputError
        If the drive has no GPS partition, or its route names an edge the graph lacks.
    """
    if not _has(store, "gps", drive_id):
        raise InputError(f"drive {drive_id}: not in the store (no gps partition)")
    gps = store.read("gps", drive_id, columns=["ts", "lat", "lon"])
    fix_t = _ms(gps["ts"])
    fix_x, fix_y = graph.to_xy(_floats(gps["lon"]), _floats(gps["lat"]))
    n = len(gps)
    edge = np.full(n, -1, np.int64)
    dist = np.full(n, np.nan)
    prob = np.full(n, np.nan)
    seg = np.full(n, -1, np.int64)
    reason = None
    matched = _has(store, "matched", drive_id)
    if matched:
        m = _aligned(store.read("matched", drive_id), gps["ts"])
        edge = m["edge_id"].fillna(-1).to_numpy(dtype=np.int64)
        dist, prob = _floats(m["dist_m"]), _floats(m["prob"])
        seg = m["segment"].fillna(-1).to_numpy(dtype=np.int64)
        if "break_reason" in m.columns:
            reason = m["break_reason"].astype(object).where(m["break_reason"].notna(), None)
            reason = reason.to_numpy(dtype=object)
    route = np.zeros((0, 3), np.int64)
    if _has(store, "route", drive_id):
        r = store.read("route", drive_id).sort_values(["segment", "seq"], kind="stable")
        route = r[["segment", "seq", "edge_id"]].to_numpy(dtype=np.int64)
        unknown = graph.edge_index(route[:, 2]) < 0
        if unknown.any():
            raise InputError(
                f"drive {drive_id}: route edge_id {int(route[unknown][0, 2])} is not in the "
                "graph (was the drive matched on another graph?)"
            )
    grid_t, car_x, car_y, feats = _grid(store, graph, drive_id, route)
    can_t, steer, speed = (np.zeros(0),) * 3
    if _has(store, "can", drive_id):
        can = store.read("can", drive_id)
        can_t, steer, speed = (
            _ms(can["ts"]),
            _floats(can["steering_deg"]),
            _floats(can["speed_kmh"]),
        )
    frames, total = _frames(store, drive_id, config) if _has(store, "frames", drive_id) else ([], 0)
    return DriveData(
        drive_id=drive_id,
        fix_t=fix_t,
        fix_x=np.asarray(fix_x),
        fix_y=np.asarray(fix_y),
        fix_edge=edge,
        fix_dist=dist,
        fix_prob=prob,
        fix_segment=seg,
        fix_break_reason=reason,
        route=route,
        grid_t=grid_t,
        car_x=car_x,
        car_y=car_y,
        features=feats,
        can_t=can_t,
        can_steering=steer,
        can_speed=speed,
        frames=frames,
        frames_total=total,
        matched=matched,
        extracted=len(grid_t) > 0,
    )


def _aligned(m: pd.DataFrame, ts: pd.Series) -> pd.DataFrame:
    """``matched`` rows in the order of the ``gps`` rows (one matched row per fix)."""
    if len(m) == len(ts) and (m["ts"].to_numpy() == ts.to_numpy()).all():
        return m.reset_index(drop=True)
    # a fix without a matched row (an older matched partition) shows as unmatched
    one = m.drop_duplicates("ts", keep="last")
    return pd.DataFrame({"ts": ts}).merge(one, on="ts", how="left")


def _grid(store, graph, drive_id: str, route: np.ndarray):
    """The feature grid and the car's position on it (along the segment's route)."""
    empty = {c: np.zeros(0) for c in ("edge_id", "s_m", *FEATURE_COLUMNS)}
    empty["other_roads_heading_deg"] = []
    if not _has(store, "features", drive_id):
        return np.zeros(0), np.zeros(0), np.zeros(0), empty
    f = store.read("features", drive_id)
    t = _ms(f["ts"])
    x = np.full(len(f), np.nan)
    y = np.full(len(f), np.nan)
    s = _floats(f["s_m"])
    fseg = f["segment"].to_numpy(dtype=np.int64)
    for sg in np.unique(fseg):
        rows = route[route[:, 0] == sg]
        if len(rows) == 0:
            continue
        R = build_route(graph, graph.edge_index(rows[:, 2]))
        on = fseg == sg
        x[on] = np.interp(s[on], R.cum, R.xy[:, 0])
        y[on] = np.interp(s[on], R.cum, R.xy[:, 1])
    feats: dict[str, np.ndarray | list] = {"edge_id": _floats(f["edge_id"]), "s_m": s}
    for c in FEATURE_COLUMNS:
        if c == "other_roads_heading_deg":
            feats[c] = [None if v is None else [float(a) for a in v] for v in _lists(f[c])]
        else:
            feats[c] = _floats(f[c])
    return t, x, y, feats


def _lists(s: pd.Series) -> list:
    out = []
    for v in s.tolist():
        if v is None or (not isinstance(v, list | np.ndarray) and pd.isna(v)):
            out.append(None)
        else:
            out.append(list(v))
    return out


def select_frames(t_ms: np.ndarray, max_frames: int, min_interval_s: float) -> np.ndarray:
    """Indices of the frames a page embeds: evenly spread, at most ``max_frames``.

    Parameters
    ----------
    t_ms
        Frame times (epoch ms), sorted.
    max_frames
        Upper bound on the number of frames.
    min_interval_s
        Smallest time between two chosen frames (seconds).

    Returns
    -------
    numpy.ndarray
        Sorted int64 indices into ``t_ms``.
    """
    if len(t_ms) == 0 or max_frames <= 0:
        return np.zeros(0, np.int64)
    span = float(t_ms[-1] - t_ms[0])
    step = max(min_interval_s * 1000.0, span / max_frames)
    picked, next_t = [], -np.inf
    for i, t in enumerate(t_ms):
        if t >= next_t:
            picked.append(i)
            next_t = t + step
            if len(picked) == max_frames:
                break
    return np.asarray(picked, np.int64)


def _frames(store, drive_id: str, config: ViewConfig) -> tuple[list[Frame], int]:
    f = store.read("frames", drive_id, columns=["ts", "camera", "image"])
    f = f[f["image"].notna()]
    if f.empty:
        return [], 0
    cams = sorted(f["camera"].unique())
    cam = config.camera or ("front" if "front" in cams else cams[0])
    f = f[f["camera"] == cam]
    t = _ms(f["ts"])
    pick = select_frames(t, config.max_frames, config.min_frame_interval_s)
    images = f["image"].to_numpy(dtype=object)
    out = []
    for i in pick:
        jpeg = _thumbnail(images[i], config)
        if jpeg is not None:
            out.append(Frame(float(t[i]), jpeg))
    return out, len(f)


def _thumbnail(data: bytes, config: ViewConfig) -> bytes | None:
    """A JPEG at most ``frame_max_width`` wide; None for bytes PIL cannot decode."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(bytes(data))) as im:
            im = im.convert("RGB")
            if im.width > config.frame_max_width:
                h = max(1, round(im.height * config.frame_max_width / im.width))
                im = im.resize((config.frame_max_width, h), Image.Resampling.BILINEAR)
            buf = io.BytesIO()
            im.save(buf, format="JPEG", quality=config.jpeg_quality)
            return buf.getvalue()
    except (UnidentifiedImageError, OSError, ValueError):
        return None


def nearby_edges(graph, x: np.ndarray, y: np.ndarray, margin_m: float) -> np.ndarray:
    """Edge indices whose geometry's bounding box meets the points' box grown by ``margin_m``.

    One edge of each two-way pair is returned (both draw the same line).

    Parameters
    ----------
    graph
        The road graph.
    x, y
        Projected positions (m) of the drive.
    margin_m
        How far around the drive to look (m).

    Returns
    -------
    numpy.ndarray
        Sorted int64 edge indices.
    """
    ok = np.isfinite(x) & np.isfinite(y)
    if not ok.any() or graph.n_edges == 0:
        return np.zeros(0, np.int64)
    x0, x1 = x[ok].min() - margin_m, x[ok].max() + margin_m
    y0, y1 = y[ok].min() - margin_m, y[ok].max() + margin_m
    starts = graph.geom_offsets[:-1]
    gx, gy = graph.geom_xy[:, 0], graph.geom_xy[:, 1]
    ex0, ex1 = np.minimum.reduceat(gx, starts), np.maximum.reduceat(gx, starts)
    ey0, ey1 = np.minimum.reduceat(gy, starts), np.maximum.reduceat(gy, starts)
    meets = (ex1 >= x0) & (ex0 <= x1) & (ey1 >= y0) & (ey0 <= y1)
    rev = graph.edge_reverse
    canon = (rev < 0) | (np.arange(graph.n_edges) < rev)
    return np.flatnonzero(meets & canon).astype(np.int64)


def _per_drive(con, sql: str) -> dict[str, tuple]:
    return {str(r[0]): tuple(r[1:]) for r in con.execute(sql).fetchall()}


def store_summary(con) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Per-drive figures of the store index, and the ``errors`` table.

    Parameters
    ----------
    con
        A connection from :func:`mapfeat.store.open_store`.

    Returns
    -------
    (pandas.DataFrame, pandas.DataFrame)
        One row per drive (every drive with GPS or an error): ``drive_id``, ``fixes``,
        ``start`` (timestamp), ``duration_s``, ``length_km`` (along the matched route on
        the feature grid; NaN before extraction), ``coverage`` (share of fixes matched;
        NaN before matching), ``mean_prob``, ``steps`` (feature rows), ``scenario_a|b|c``
        (0.1 s steps in each scenario view); and ``errors`` (``stage``, ``drive_id``,
        ``reason``, ``ts``), sorted by drive and stage.
    """
    gps = _per_drive(
        con,
        "SELECT drive_id, count(*), min(ts), epoch(max(ts)) - epoch(min(ts)) FROM gps GROUP BY 1",
    )
    mat = _per_drive(
        con, "SELECT drive_id, count(edge_id) / count(*), avg(prob) FROM matched GROUP BY 1"
    )
    feat = _per_drive(
        con,
        """SELECT drive_id, sum(n), sum(len) / 1000 FROM (
               SELECT drive_id, segment, count(*) AS n, max(s_m) - min(s_m) AS len
               FROM features GROUP BY 1, 2) GROUP BY 1""",
    )
    scen = {
        v: _per_drive(con, f"SELECT drive_id, count(*) FROM {v} GROUP BY 1")
        for v in ("scenario_a", "scenario_b", "scenario_c")
    }
    errors = con.execute(
        "SELECT stage, drive_id, reason, ts FROM errors ORDER BY drive_id, stage"
    ).df()
    ids = sorted(set(gps) | set(errors["drive_id"].astype(str)))
    rows = []
    for d in ids:
        g, m, f = gps.get(d), mat.get(d), feat.get(d)
        rows.append(
            {
                "drive_id": d,
                "fixes": g[0] if g else 0,
                "start": g[1] if g else None,
                "duration_s": float(g[2]) if g else np.nan,
                "length_km": float(f[1]) if f else np.nan,
                "coverage": float(m[0]) if m else np.nan,
                "mean_prob": float(m[1]) if m and m[1] is not None else np.nan,
                "steps": int(f[0]) if f else 0,
                **{v: int(scen[v].get(d, (0,))[0]) for v in scen},
            }
        )
    return pd.DataFrame(rows), errors
