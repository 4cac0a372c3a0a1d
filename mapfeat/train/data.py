"""Drivelets from the feature store: reading, encoding, splitting, normalising.

A drive is read once through DuckDB into Arrow (``samples`` ordered by ``ts``, the
frames of one camera, the matched route) and turned into numpy arrays: encoded map
inputs, CAN targets, decoded frames (uint8, resized, cached per drive) and optionally the
rendered route maps. All drives of a split are concatenated into one set of arrays, so a
batch of drivelets is gathered with fancy indexing (``__getitems__``), never row by row.

Step ``j`` of a drive is a *prediction step* when the rows ``j-k+1 .. j`` (its camera
frames) and ``j + h`` for every horizon ``h`` (its targets) lie in the same *run* —
consecutive rows of one segment exactly one grid step apart — and the CAN values of
every target are present (and, with the camera on, every frame). A drivelet is ``O``
consecutive prediction steps of one run. Map history of categories 1–4 covers
``j-19 .. j``, clipped at the start of the run (the first row repeated).

Encodings (docs/train.md): categories 1–4 as 8 values per step (distances 1/d capped at
1, NULL → 0; speeds / 100 km/h; curvature × 20 m capped at 1; turn number / 4), and
categories 5–6 at the current step as 7 values (headings / 180°, NULL → 0, with
``other_roads_heading_deg`` reduced to one heading). Targets are z-scored with the
training split's mean and standard deviation.
"""

from __future__ import annotations

import hashlib
import io
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from mapfeat.errors import ConfigError, StoreError
from mapfeat.extract.config import FEATURE_COLUMNS
from mapfeat.train.config import DataConfig, SplitConfig, TrainConfig

__all__ = [
    "MAP14_COLUMNS",
    "MAP56_COLUMNS",
    "TARGET_COLUMNS",
    "DriveArrays",
    "DriveletDataset",
    "encode_map14",
    "encode_map56",
    "reduce_other_roads",
    "split_drives",
    "compute_norm",
    "load_drive",
    "connect",
    "check_store",
]

#: Feature categories 1–4 (docs/features.md), the LSTM inputs (8 per step): the first 8 feature columns.
MAP14_COLUMNS: tuple[str, ...] = FEATURE_COLUMNS[:8]
#: Feature categories 5–6 (docs/features.md), the FC inputs (7 values at the current step).
MAP56_COLUMNS: tuple[str, ...] = FEATURE_COLUMNS[8:]
TARGET_COLUMNS: tuple[str, ...] = ("steering_deg", "speed_kmh")

_SPEED_SCALE_KMH = 100.0
_CURVATURE_SCALE_M = 20.0
_TURN_SCALE = 4.0
_HEADING_SCALE_DEG = 180.0
#: Oldest frame (µs before the step) a step may use, as in the ``samples`` view.
_FRAME_TOLERANCE_US = 1_000_000


# --------------------------------------------------------------------------- encoding


def _f64(col: pa.ChunkedArray | pa.Array) -> np.ndarray:
    """Arrow numeric column → float64 with NULL as NaN."""
    arr = pc.cast(col, pa.float64())
    return np.asarray(arr.to_numpy(zero_copy_only=False), dtype=np.float64)


def encode_map14(table: pa.Table) -> np.ndarray:
    """Encode categories 1–4 per row as float32[T, 8] (see the module docstring).

    Parameters
    ----------
    table
        Arrow table with the :data:`MAP14_COLUMNS`.

    Returns
    -------
    numpy.ndarray
        float32[T, 8]: four inverse distances in [0, 1], speed limit and free-flow
        speed / 100 km/h, curvature × 20 m capped at 1, turn number / 4; NULL → 0.
    """
    out = np.zeros((table.num_rows, 8), dtype=np.float32)
    for i, name in enumerate(MAP14_COLUMNS[:4]):
        d = _f64(table[name])
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.minimum(1.0, 1.0 / np.maximum(d, 0.0))
        out[:, i] = np.where(np.isfinite(d), inv, 0.0)
    for i, name in ((4, "speed_limit_kmh"), (5, "free_flow_speed_kmh")):
        out[:, i] = np.nan_to_num(_f64(table[name]) / _SPEED_SCALE_KMH, nan=0.0)
    curv = _f64(table["curvature_1pm"])
    out[:, 6] = np.nan_to_num(np.minimum(np.abs(curv) * _CURVATURE_SCALE_M, 1.0), nan=0.0)
    out[:, 7] = np.nan_to_num(_f64(table["turn_number"]) / _TURN_SCALE, nan=0.0)
    return out


def reduce_other_roads(col: pa.ChunkedArray | pa.Array, how: str) -> np.ndarray:
    """One heading (deg) per row from the list column ``other_roads_heading_deg``.

    Parameters
    ----------
    col
        Arrow ``list<float>`` column (NULL or empty lists allowed).
    how
        ``"nearest_straight"``: the other road with the smallest absolute heading (the
        alternative closest to going straight; on a tie the left one, positive, wins);
        ``"circular_mean"``: the direction of the mean unit vector.

    Returns
    -------
    numpy.ndarray
        float64[T], NaN where the list is NULL or empty.
    """
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks() if col.num_chunks else pa.array([], col.type)
    n = len(col)
    out = np.full(n, np.nan)
    if n == 0:
        return out
    values = _f64(pc.list_flatten(col))
    parent = np.asarray(pc.list_parent_indices(col).to_numpy(zero_copy_only=False), np.int64)
    ok = np.isfinite(values)
    values, parent = values[ok], parent[ok]
    if len(values) == 0:
        return out
    if how == "nearest_straight":
        order = np.lexsort((-values, np.abs(values), parent))
        first = np.unique(parent[order], return_index=True)[1]
        pick = order[first]
        out[parent[pick]] = values[pick]
    elif how == "circular_mean":
        rad = np.deg2rad(values)
        sx = np.bincount(parent, np.cos(rad), minlength=n)
        sy = np.bincount(parent, np.sin(rad), minlength=n)
        has = np.bincount(parent, minlength=n) > 0
        out[has] = np.rad2deg(np.arctan2(sy[has], sx[has]))
    else:
        raise ConfigError(f"unknown other_roads_encoding {how!r}")
    return out


def encode_map56(table: pa.Table, other_roads: str = "nearest_straight") -> np.ndarray:
    """Encode categories 5–6 per row as float32[T, 7]: headings / 180°, NULL → 0.

    Parameters
    ----------
    table
        Arrow table with the :data:`MAP56_COLUMNS`.
    other_roads
        Reduction of the ``other_roads_heading_deg`` list (:func:`reduce_other_roads`).

    Returns
    -------
    numpy.ndarray
        float32[T, 7] in the column order of :data:`MAP56_COLUMNS`.
    """
    out = np.zeros((table.num_rows, 7), dtype=np.float32)
    for i, name in enumerate(MAP56_COLUMNS):
        if name == "other_roads_heading_deg":
            v = reduce_other_roads(table[name], other_roads)
        else:
            v = _f64(table[name])
        out[:, i] = np.nan_to_num(v / _HEADING_SCALE_DEG, nan=0.0)
    return out


# --------------------------------------------------------------------------- store access


def connect(store):
    """A DuckDB connection with the store views.

    Parameters
    ----------
    store
        A store directory, a ``mapfeat.store.Store`` or an open DuckDB connection
        (returned as is; tests build one over in-memory tables).

    Returns
    -------
    duckdb.DuckDBPyConnection
    """
    import duckdb

    if isinstance(store, duckdb.DuckDBPyConnection):
        return store
    from mapfeat.store import Store, open_store

    st = store if isinstance(store, Store) else Store(store)
    if not st.exists():
        raise StoreError(f"{st.root}: store not found")
    return open_store(st.root)


def _columns(con, view: str) -> list[str]:
    return [r[0] for r in con.execute(f"DESCRIBE SELECT * FROM {view}").fetchall()]


def check_store(con, cfg: TrainConfig, where: str = "store") -> list[str]:
    """Check the store can feed ``cfg``; return the drive ids that have samples.

    Raises
    ------
    StoreError
        No features / samples, missing columns, no frames for the camera branch, or no
        route for the route-map branch (one line, before any training).
    """
    need = ["drive_id", "ts", "segment", *MAP14_COLUMNS, *MAP56_COLUMNS, *TARGET_COLUMNS]
    if cfg.model.route_map:
        need.append("s_m")
    have = set(_columns(con, "samples"))
    missing = [c for c in need if c not in have]
    if missing:
        raise StoreError(f"{where}: samples lacks column(s) {', '.join(missing)}")
    ids = [
        r[0]
        for r in con.execute(
            "SELECT drive_id FROM samples GROUP BY drive_id HAVING count(*) > 0 ORDER BY drive_id"
        ).fetchall()
    ]
    if not ids:
        raise StoreError(f"{where}: no features in the store (run `mapfeat extract` first)")
    if cfg.model.camera:
        n = con.execute("SELECT count(*) FROM frames").fetchall()[0][0]
        if n == 0:
            raise StoreError(
                f"{where}: the camera branch is on but the store has no frames "
                "(set [model] camera = false or ingest drives with frames)"
            )
    if cfg.model.route_map:
        n = con.execute("SELECT count(*) FROM route").fetchall()[0][0]
        if n == 0:
            raise StoreError(f"{where}: the route-map branch needs the route table (run match)")
    return ids


def _arrow(con, sql: str, params: list) -> pa.Table:
    """Run ``sql`` with ``params`` and fetch the result as one Arrow table."""
    return con.sql(sql, params=params).to_arrow_table()


def _pick_camera(con, drive_id: str, wanted: str) -> str | None:
    cams = [
        r[0]
        for r in con.execute(
            "SELECT DISTINCT camera FROM frames WHERE drive_id = ? ORDER BY camera", [drive_id]
        ).fetchall()
    ]
    if wanted:
        return wanted if wanted in cams else None
    return cams[0] if cams else None


def _ts_us(col) -> np.ndarray:
    arr = pc.cast(col, pa.timestamp("us", tz="UTC")) if not pa.types.is_integer(col.type) else col
    return np.asarray(pc.cast(arr, pa.int64()).to_numpy(zero_copy_only=False), dtype=np.int64)


def _decode(images: list[bytes | None], cfg: DataConfig, where: str) -> np.ndarray:
    """Decode and resize frames into uint8[F, C, H, W] (Pillow, in a few threads)."""
    from concurrent.futures import ThreadPoolExecutor

    from PIL import Image, UnidentifiedImageError

    c = 1 if cfg.grayscale else 3
    out = np.zeros((len(images), c, cfg.image_height, cfg.image_width), dtype=np.uint8)
    mode = "L" if cfg.grayscale else "RGB"
    size = (cfg.image_width, cfg.image_height)

    def work(lo: int, hi: int) -> None:
        for i in range(lo, hi):
            blob = images[i]
            if blob is None:
                raise StoreError(f"{where}: frame {i} has no image bytes")
            try:
                with Image.open(io.BytesIO(blob)) as im:
                    im.draft(mode, size)
                    a = np.asarray(im.convert(mode).resize(size, Image.Resampling.BILINEAR))
            except (UnidentifiedImageError, OSError, ValueError) as exc:
                raise StoreError(f"{where}: frame {i} cannot be decoded: {exc}") from None
            out[i] = a[None] if a.ndim == 2 else a.transpose(2, 0, 1)

    chunk = 512
    bounds = [(lo, min(lo + chunk, len(images))) for lo in range(0, len(images), chunk)]
    workers = min(4, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)
    if workers <= 1 or len(bounds) <= 1:
        for lo, hi in bounds:
            work(lo, hi)
        return out
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for f in [pool.submit(work, lo, hi) for lo, hi in bounds]:
            f.result()  # Pillow releases the GIL while decoding and resizing
    return out


@dataclass(frozen=True)
class DriveArrays:
    """One drive, as arrays over its grid rows (sorted by ``ts``).

    Attributes
    ----------
    drive_id
        The drive.
    ts
        int64[T] grid time, µs since the epoch (UTC).
    segment
        int64[T] matched segment of each row.
    run
        int64[T] index of the run (see the module docstring) of each row.
    map14, map56
        float32[T, 8] and float32[T, 7] encoded map inputs.
    steering, speed
        float64[T] CAN steering (deg) and speed (km/h), NaN where missing.
    frame
        int64[T] index into ``frames`` of the latest frame at or before ``ts`` (−1: none).
    frames
        uint8[F, C, H, W] decoded frames (F = 0 without the camera branch).
    routemap
        uint8[T, 2, R, R] rendered route maps, or None.
    """

    drive_id: str
    ts: np.ndarray
    segment: np.ndarray
    run: np.ndarray
    map14: np.ndarray
    map56: np.ndarray
    steering: np.ndarray
    speed: np.ndarray
    frame: np.ndarray
    frames: np.ndarray
    routemap: np.ndarray | None


def load_drive(con, drive_id: str, cfg: TrainConfig, renderer=None) -> DriveArrays:
    """Read one drive from the store views into :class:`DriveArrays`.

    Parameters
    ----------
    con
        DuckDB connection with the store views.
    drive_id
        The drive.
    cfg
        Training config (what to load and how to encode it).
    renderer
        A :class:`~mapfeat.train.routemap.RouteMapRenderer` for the route-map branch.
    """
    d = cfg.data
    cols = ["ts", "segment", *MAP14_COLUMNS, *MAP56_COLUMNS, *TARGET_COLUMNS]
    if renderer is not None:
        cols.append("s_m")
    sql = ", ".join(f'"{c}"' for c in cols)
    tbl = _arrow(con, f"SELECT {sql} FROM samples WHERE drive_id = ? ORDER BY ts", [drive_id])
    where = f"drive {drive_id}"
    ts = _ts_us(tbl["ts"])
    seg = np.asarray(pc.fill_null(tbl["segment"], -1).to_numpy(zero_copy_only=False), np.int64)
    step_us = round(d.step_s * 1e6)
    brk = np.ones(len(ts), dtype=bool)
    if len(ts) > 1:
        dt = np.diff(ts)
        brk[1:] = (seg[1:] != seg[:-1]) | (np.abs(dt - step_us) > 0.25 * step_us)
    run = np.cumsum(brk) - 1
    frame = np.full(len(ts), -1, dtype=np.int64)
    frames = np.zeros((0, 1 if d.grayscale else 3, d.image_height, d.image_width), np.uint8)
    if cfg.model.camera and len(ts):
        cam = _pick_camera(con, drive_id, d.camera)
        if cam is not None:
            ftab = _arrow(
                con,
                "SELECT ts, image FROM frames WHERE drive_id = ? AND camera = ? ORDER BY ts",
                [drive_id, cam],
            )
            fts = _ts_us(ftab["ts"])
            latest = np.searchsorted(fts, ts, side="right") - 1
            stale = (latest >= 0) & (ts - fts[np.maximum(latest, 0)] > _FRAME_TOLERANCE_US)
            latest[stale] = -1
            used = np.unique(latest[latest >= 0])
            if len(used):
                images = ftab["image"].take(pa.array(used)).to_pylist()
                frames = _decode(images, d, f"{where} camera {cam}")
                frame = np.where(latest >= 0, np.searchsorted(used, np.maximum(latest, 0)), -1)
    routemap = None
    if renderer is not None:
        routemap = _render_drive(con, drive_id, tbl, seg, renderer, where)
    return DriveArrays(
        drive_id=drive_id,
        ts=ts,
        segment=seg,
        run=run,
        map14=encode_map14(tbl),
        map56=encode_map56(tbl, d.other_roads_encoding),
        steering=_f64(tbl["steering_deg"]),
        speed=_f64(tbl["speed_kmh"]),
        frame=frame,
        frames=frames,
        routemap=routemap,
    )


def _render_drive(con, drive_id: str, tbl: pa.Table, seg: np.ndarray, renderer, where: str):
    route = _arrow(
        con,
        "SELECT segment, seq, edge_id FROM route WHERE drive_id = ? ORDER BY segment, seq",
        [drive_id],
    )
    r_seg = np.asarray(route["segment"].to_numpy(zero_copy_only=False), np.int64)
    r_edge = np.asarray(pc.fill_null(route["edge_id"], -1).to_numpy(zero_copy_only=False))
    r_idx = np.asarray(renderer.graph.edge_index(r_edge), dtype=np.int64)
    s_m = _f64(tbl["s_m"])
    size = renderer.size
    out = np.zeros((tbl.num_rows, 2, size, size), dtype=np.uint8)
    for sg in np.unique(seg):
        rows = np.flatnonzero(seg == sg)
        edges = r_idx[r_seg == sg]
        if len(edges) == 0:
            continue
        if (edges < 0).any():
            raise StoreError(
                f"{where}: segment {sg}: route edge_id not in the graph "
                "(is --graph the graph the store was matched on?)"
            )
        out[rows] = renderer.render(edges, s_m[rows])
    return out


# --------------------------------------------------------------------------- split / norm


def split_drives(drive_ids: Sequence[str], cfg: SplitConfig) -> dict[str, list[str]]:
    """Deterministic split by drive.

    Drives are ordered by ``sha256(f"{seed}:{drive_id}")``; the first
    ``round(test_fraction · n)`` are test, the next ``round(val_fraction · n)`` val, the
    rest train (each held-out share at least one drive when n ≥ 3; with two drives one is
    held out as test, else val; train is never empty).

    Returns
    -------
    dict
        ``{"train": [...], "val": [...], "test": [...]}``, each sorted.
    """
    ids = sorted(set(map(str, drive_ids)))
    n = len(ids)
    order = sorted(ids, key=lambda i: hashlib.sha256(f"{cfg.seed}:{i}".encode()).hexdigest())

    def share(frac: float) -> int:
        return max(1, round(frac * n)) if frac > 0 and n >= 3 else 0

    n_test = share(cfg.test_fraction)
    n_val = share(cfg.val_fraction)
    if n == 2 and (cfg.test_fraction > 0 or cfg.val_fraction > 0):
        # two drives: one trains, the other is held out (test if any, else val)
        n_test, n_val = (1, 0) if cfg.test_fraction > 0 else (0, 1)
    while n_test + n_val >= n and (n_test or n_val):
        if n_val >= n_test and n_val:
            n_val -= 1
        else:
            n_test -= 1
    test, val, train = order[:n_test], order[n_test : n_test + n_val], order[n_test + n_val :]
    return {"train": sorted(train), "val": sorted(val), "test": sorted(test)}


def compute_norm(steering: np.ndarray, speed: np.ndarray) -> dict[str, dict[str, float]]:
    """Mean and standard deviation of the targets (NaN ignored; std floored at 1e-3)."""
    out: dict[str, dict[str, float]] = {}
    for name, v in (("steering_deg", steering), ("speed_kmh", speed)):
        v = np.asarray(v, dtype=np.float64)
        v = v[np.isfinite(v)]
        if len(v) == 0:
            raise StoreError(f"no CAN {name} values in the training drives")
        out[name] = {"mean": float(v.mean()), "std": float(max(v.std(), 1e-3))}
    return out


# --------------------------------------------------------------------------- dataset


class DriveletDataset:
    """Drivelets of ``O`` prediction steps over the drives of one split.

    Parameters
    ----------
    store
        Store directory, ``Store`` or DuckDB connection with the store views.
    drive_ids
        Drives to read (all their rows are loaded and encoded once).
    config
        Training configuration.
    norm
        Target normalisation ``{"steering_deg": {"mean", "std"}, "speed_kmh": {...}}``;
        ``None`` computes it from these drives (do this for the training split only).
    renderer
        A `RouteMapRenderer` (required when the route-map branch is on).
    progress
        Show a tqdm bar on stderr while drives load.

    Notes
    -----
    ``ds[i]`` is one drivelet and ``ds.__getitems__(idx)`` a batch (what the DataLoader
    calls), a dict of tensors: ``frames`` uint8[B, O+k−1, C, H, W] (camera),
    ``routemap`` uint8[B, O, 2, R, R] (route map), ``map14`` float32[B, O, 20, 8] and
    ``map56`` float32[B, O, 7] (map features), ``target`` float32[B, O, n_h, 2]
    (normalised steering, speed at each horizon) and ``index`` int64[B, O] (global row).
    """

    def __init__(
        self,
        store,
        drive_ids: Sequence[str],
        config: TrainConfig,
        *,
        norm: dict | None = None,
        renderer=None,
        progress: bool = True,
    ) -> None:
        from tqdm import tqdm

        self.config = config
        d, m = config.data, config.model
        if m.route_map and renderer is None:
            raise ConfigError("the route-map branch is on but no road graph was given (--graph)")
        con = connect(store)
        drives = []
        for did in tqdm(
            list(drive_ids), desc="load drives", unit="drive", disable=not progress, leave=False
        ):
            drives.append(load_drive(con, did, config, renderer if m.route_map else None))
        self.drive_ids = [a.drive_id for a in drives]
        self._concat(drives)
        self.norm = norm if norm is not None else compute_norm(self.steering, self.speed)
        self._targets()
        self.step_valid = self._valid_steps()
        self.starts = self._drivelet_starts(self.step_valid, d.drivelet_steps, d.stride)
        if d.max_drivelets and len(self.starts) > d.max_drivelets:
            pick = np.unique(np.linspace(0, len(self.starts) - 1, d.max_drivelets).round())
            self.starts = self.starts[pick.astype(np.int64)]

    # ------------------------------------------------------------------ construction
    def _concat(self, drives: list[DriveArrays]) -> None:
        d = self.config.data
        sizes = np.array([len(a.ts) for a in drives], dtype=np.int64)
        self.row_offsets = np.concatenate([[0], np.cumsum(sizes)])
        cat = np.concatenate
        self.ts = cat([a.ts for a in drives]) if drives else np.empty(0, np.int64)
        self.drive_index = np.repeat(np.arange(len(drives)), sizes)
        self.segment = cat([a.segment for a in drives]) if drives else np.empty(0, np.int64)
        run_off = np.concatenate(
            [[0], np.cumsum([a.run[-1] + 1 if len(a.run) else 0 for a in drives])]
        )
        self.run = (
            cat([a.run + run_off[i] for i, a in enumerate(drives)])
            if drives
            else np.empty(0, np.int64)
        )
        self.map14 = cat([a.map14 for a in drives]) if drives else np.empty((0, 8), np.float32)
        self.map56 = cat([a.map56 for a in drives]) if drives else np.empty((0, 7), np.float32)
        self.steering = cat([a.steering for a in drives]) if drives else np.empty(0)
        self.speed = cat([a.speed for a in drives]) if drives else np.empty(0)
        f_sizes = [len(a.frames) for a in drives]
        f_off = np.concatenate([[0], np.cumsum(f_sizes)]).astype(np.int64)
        c = 1 if d.grayscale else 3
        self.frames = (
            cat([a.frames for a in drives])
            if drives
            else np.zeros((0, c, d.image_height, d.image_width), np.uint8)
        )
        self.frame = (
            cat([np.where(a.frame >= 0, a.frame + f_off[i], -1) for i, a in enumerate(drives)])
            if drives
            else np.empty(0, np.int64)
        )
        self.routemap = (
            cat([a.routemap for a in drives]) if self.config.model.route_map and drives else None
        )
        n = len(self.ts)
        # first row of each row's run
        first = np.ones(n, dtype=bool)
        first[1:] = self.run[1:] != self.run[:-1]
        self.run_start = (
            np.maximum.accumulate(np.where(first, np.arange(n), 0)) if n else first.astype(np.int64)
        )

    def _targets(self) -> None:
        """Normalised targets per row and horizon: float32[N, n_h, 2] (NaN where missing)."""
        n = len(self.ts)
        hs = self.config.data.horizons
        s_n = (self.steering - self.norm["steering_deg"]["mean"]) / self.norm["steering_deg"]["std"]
        v_n = (self.speed - self.norm["speed_kmh"]["mean"]) / self.norm["speed_kmh"]["std"]
        tgt = np.full((n, len(hs), 2), np.nan, dtype=np.float32)
        for i, h in enumerate(hs):
            if h < n:
                same = self.run[h:] == self.run[:-h]
                tgt[:-h, i, 0] = np.where(same, s_n[h:], np.nan)
                tgt[:-h, i, 1] = np.where(same, v_n[h:], np.nan)
        self.target = tgt

    def _valid_steps(self) -> np.ndarray:
        n = len(self.ts)
        k = self.config.data.frames_per_step
        idx = np.arange(n)
        ok = np.isfinite(self.target).all(axis=(1, 2))
        ok &= idx - self.run_start >= k - 1
        if self.config.model.camera:
            has = (self.frame >= 0).astype(np.int64)
            csum = np.concatenate([[0], np.cumsum(has)])
            lo = np.maximum(idx - k + 1, 0)
            ok &= (csum[idx + 1] - csum[lo]) == k
        return ok

    def _drivelet_starts(self, valid: np.ndarray, o: int, stride: int) -> np.ndarray:
        n = len(valid)
        if n < o:
            return np.empty(0, dtype=np.int64)
        csum = np.concatenate([[0], np.cumsum(valid.astype(np.int64))])
        t = np.arange(n - o + 1)
        full = (csum[t + o] - csum[t]) == o
        full &= self.run[t] == self.run[t + o - 1]
        starts = t[full]
        if stride > 1 and len(starts):
            # stride within each run, counted from the run's first start
            first = np.ones(len(starts), dtype=bool)
            first[1:] = self.run[starts[1:]] != self.run[starts[:-1]]
            run_first = np.maximum.accumulate(np.where(first, starts, 0))
            starts = starts[(starts - run_first) % stride == 0]
        return starts.astype(np.int64)

    # ------------------------------------------------------------------ access
    def __len__(self) -> int:
        return len(self.starts)

    def __getitem__(self, i: int) -> dict:
        batch = self.__getitems__([i])
        return {k: v[0] for k, v in batch.items()}

    def __getitems__(self, indices: Sequence[int]) -> dict:
        starts = self.starts[np.asarray(indices, dtype=np.int64)]
        return self.gather(starts, self.config.data.drivelet_steps)

    def gather(self, starts: np.ndarray, length: int) -> dict:
        """Batch of drivelets of ``length`` steps starting at global rows ``starts``."""
        import torch

        d, m = self.config.data, self.config.model
        starts = np.asarray(starts, dtype=np.int64)
        rows = starts[:, None] + np.arange(length)[None, :]
        out = {"index": torch.from_numpy(rows), "target": torch.from_numpy(self.target[rows])}
        if m.camera:
            frows = starts[:, None] + np.arange(-(d.frames_per_step - 1), length)[None, :]
            out["frames"] = torch.from_numpy(self.frames[self.frame[frows]])
        if m.route_map:
            out["routemap"] = torch.from_numpy(self.routemap[rows])
        if m.map_features:
            hist = rows[:, :, None] + np.arange(-(d.history_steps - 1), 1)[None, None, :]
            hist = np.maximum(hist, self.run_start[rows][:, :, None])
            out["map14"] = torch.from_numpy(self.map14[hist])
            out["map56"] = torch.from_numpy(self.map56[rows])
        return out

    def prediction_rows(self) -> np.ndarray:
        """Global rows of every prediction step (what :func:`predict` scores)."""
        return np.flatnonzero(self.step_valid)

    def drive_of(self, rows: np.ndarray) -> list[str]:
        """Drive id of each global row."""
        ids = np.asarray(self.drive_ids, dtype=object)
        return list(ids[self.drive_index[rows]])


def default_workers() -> int:
    """DataLoader workers suggested for this machine (0 on small machines)."""
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
    return 0 if n <= 2 else min(4, n // 2)
