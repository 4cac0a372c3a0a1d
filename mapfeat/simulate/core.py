"""``simulate(out_dir, config)``: the town file, the drives and their ground truth."""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from mapfeat._outdir import check_output_dir, replace_output_dir
from mapfeat.errors import InputError, MapfeatError, SimulationError
from mapfeat.simulate.config import SimConfig, vary_config
from mapfeat.simulate.driver import (
    DL,
    STEER_LIMIT_RAD,
    STOP_LINE_BEFORE_SIGNAL_M,
    build_events,
    build_path,
    draw_driver,
    drive,
)
from mapfeat.simulate.routes import plan_route, road_network
from mapfeat.simulate.sensors import can_samples, gps_fixes
from mapfeat.simulate.town import Town, build_town, write_osm

__all__ = ["simulate", "drive_is_degenerate", "MANIFEST_NAME"]

MANIFEST_NAME = "simulate.json"
_PED_RATE_S = 45.0  # mean time between pedestrians at one crossing


def simulate(out_dir: str | os.PathLike[str], config: SimConfig = SimConfig()) -> Path:  # noqa: B008
    """Write a synthetic town and ``config.drives`` drives with ground truth.

    Layout (see ``docs/simulate.md``): ``OUT/town.osm``; ``OUT/drives/<id>/gps.csv``,
    ``can.csv``, ``frames.parquet`` (unless ``config.frames`` is false);
    ``OUT/truth/<id>/route.csv``, ``positions.parquet``, ``controls.parquet`` (the CAN
    signals without sensor noise), ``lights.parquet``,
    ``pedestrians.parquet``, ``driver.json`` and ``features.parquet`` (when the graph and extract stages are
    installed); ``OUT/simulate.json`` (the configuration). Everything is written into a
    temporary folder beside ``OUT`` and renamed into place at the end, so a failure
    leaves nothing behind. An existing ``OUT`` is replaced only if it is empty or an
    earlier simulator output (marked by ``OUT/.mapfeat-output.json``, see :mod:`mapfeat._outdir`).

    Parameters
    ----------
    out_dir
        Output folder.
    config
        Parameters; the same configuration gives byte-identical files.

    Returns
    -------
    pathlib.Path
        ``out_dir``.

    Raises
    ------
    InputError
        ``out_dir`` cannot be written or holds something else.
    """
    out = Path(out_dir)
    # only an empty folder or an earlier output carrying our marker is ever replaced
    check_output_dir(out, "simulate", what="simulator output")
    parent = out.absolute().parent
    existing = next(p for p in (parent, *parent.parents) if p.exists())
    if not existing.is_dir():
        raise InputError(f"{out}: cannot write there: {existing} is not a folder")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=parent))
        os.chmod(tmp, 0o755)
    except OSError as exc:
        raise InputError(f"{out}: cannot write there: {exc.strerror or exc}") from None
    try:
        _simulate_into(tmp, config)
        replace_output_dir(tmp, out, "simulate", what="simulator output")
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise InputError(f"{out}: cannot write there: {exc.strerror or exc}") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _simulate_into(root: Path, config: SimConfig) -> None:
    from tqdm import tqdm

    from mapfeat.simulate.truth import truth_features_available

    town = build_town(config)
    osm_path = root / "town.osm"
    write_osm(town, osm_path)
    G = road_network(town)
    graph = None
    if config.truth_features and truth_features_available():
        from mapfeat.simulate.truth import load_truth_graph

        graph = load_truth_graph(osm_path)
    renderer = None
    if config.frames:
        from mapfeat.simulate.render import Renderer

        renderer = Renderer(town, config.image_width, config.image_height)
    ids = [f"drive_{d:03d}" for d in range(config.drives)]
    bar = tqdm(ids, desc="simulate", unit="drive", file=sys.stderr, disable=not config.progress)
    for d, drive_id in enumerate(bar):
        _one_drive(root, town, G, graph, renderer, config, d, drive_id)
    manifest = {
        "generator": "mapfeat simulate",
        "config": config.to_dict(),
        "drives": ids,
        "truth_features": graph is not None,
    }
    (root / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")


#: A drive is re-drawn when its steering stays near the lock (this fraction of the
#: road-wheel limit) for longer than ``_MAX_PINNED_S`` in a row (a U-turn at full lock
#: takes about 5 s; a car circling around an unreachable target stays there) ...
_PINNED_FRACTION_OF_LOCK = 0.95
_MAX_PINNED_S = 15.0
#: ... or when it gets less far along its route than this mean speed (m/s) over its
#: duration, and at most 100 m, would take it.
_MIN_MEAN_SPEED_MS = 0.5
_MAX_DRAWS = 20


def drive_is_degenerate(traj, duration_s: float, dt: float = 0.1) -> str | None:
    """Why a simulated drive is unusable (``None`` when it is fine).

    Parameters
    ----------
    traj
        The :class:`~mapfeat.simulate.driver.Trajectory`.
    duration_s
        The drive's planned duration.
    dt
        Time step of ``traj``.

    Returns
    -------
    str or None
        ``"steering pinned at the lock for N s"`` or ``"got only N m along its route"``.
    """
    pinned = np.abs(np.asarray(traj.delta)) >= _PINNED_FRACTION_OF_LOCK * STEER_LIMIT_RAD
    longest = 0
    if pinned.any():
        edges = np.diff(np.r_[0, pinned.astype(np.int8), 0])
        longest = int((np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)).max())
    if longest * dt > _MAX_PINNED_S:
        return f"steering pinned at the lock for {longest * dt:.0f} s in a row"
    need = min(100.0, _MIN_MEAN_SPEED_MS * duration_s)
    if float(traj.s[-1]) < need:
        return (
            f"got only {float(traj.s[-1]):.1f} m along its route (at least {need:.0f} m expected)"
        )
    return None


def _draw_drive(town: Town, G, config: SimConfig, d: int, t_start: int, n_steps: int):
    """Route, driver, events, pedestrians and trajectory of drive ``d``, re-drawn until usable.

    The first draw uses the seed sequence the simulator always used, so a usable drive
    is the same as before the guard existed; a re-draw ``r`` seeds ``[seed, 2, d, r]``.
    """
    t_end = t_start + config.minutes * 60
    why = ""
    for r in range(_MAX_DRAWS):
        key = [config.seed, 2, d] if r == 0 else [config.seed, 2, d, r]
        rng = np.random.default_rng(np.random.SeedSequence(key))
        params = draw_driver(rng)
        route = plan_route(town, G, rng, config.minutes * 60 * 30.0 + 1000.0)
        path = build_path(town, route, config.lane_offset_m)
        events, cap = build_events(town, path, params, rng)
        peds = {}
        for n in sorted({int(e) for k, e in zip(events.kind, events.ref, strict=True) if k == 1}):
            m = int((t_end - t_start) / _PED_RATE_S * 2 + 10)
            st = t_start - 30 + np.cumsum(rng.exponential(_PED_RATE_S, m))
            peds[n] = np.column_stack([st, st + rng.uniform(6.0, 14.0, m)])
        traj = drive(
            path, events, cap, params, town, peds, float(t_start), n_steps, rng, config.wheelbase_m
        )
        why = drive_is_degenerate(traj, n_steps * 0.1)
        if why is None:
            return params, route, path, events, peds, traj, r
    raise SimulationError(
        f"drive_{d:03d}: no usable drive in {_MAX_DRAWS} draws (last: {why}); try another seed"
    )


def _one_drive(root, town: Town, G, graph, renderer, config: SimConfig, d: int, drive_id: str):
    t_start = int(config.start_epoch_s + d * int(math.ceil(config.minutes + 5)) * 60)
    config, sensor_draw = vary_config(config, d)
    n_steps = int(round(config.minutes * 600))
    params, route, path, events, peds, traj, redraws = _draw_drive(
        town, G, config, d, t_start, n_steps
    )
    n = len(traj.t)
    ts_us = np.int64(t_start) * 1_000_000 + np.arange(n, dtype=np.int64) * 100_000
    ddir = root / "drives" / drive_id
    tdir = root / "truth" / drive_id
    ddir.mkdir(parents=True)
    tdir.mkdir(parents=True)
    proj = town.proj

    # --- sensors
    sens_rng = np.random.default_rng(np.random.SeedSequence([config.seed, 3, d]))
    g = gps_fixes(traj, config, sens_rng)
    glon, glat = proj.to_lonlat(g["x"], g["y"])
    g_us = np.int64(t_start) * 1_000_000 + np.round(g["t"] * 1e6).astype(np.int64)
    _write_csv(
        ddir / "gps.csv",
        ["ts", "lat", "lon", "accuracy_m"],
        [_epoch_str(g_us), _f(glat, 7), _f(glon, 7), _f(g["accuracy_m"], 1)],
    )
    c = can_samples(traj, config, sens_rng)
    _write_csv(
        ddir / "can.csv",
        ["ts", "steering_deg", "speed_kmh"],
        [_epoch_str(ts_us), _f(c["steering_deg"], 1), _f(c["speed_kmh"], 2)],
    )

    # --- truth
    lon, lat = proj.to_lonlat(traj.x, traj.y)
    heading = np.round((90.0 - np.degrees(traj.psi)) % 360.0, 3) % 360.0
    route_arr = np.asarray(route, np.int64)
    k_end = min(traj.last_k + 1, len(route_arr) - 1)
    driven = route_arr[: k_end + 1]
    _write_csv(
        tdir / "route.csv",
        ["seq", "node_id"],
        [np.arange(len(driven)).astype(str), driven.astype(str)],
    )
    _write_parquet(
        tdir / "positions.parquet",
        {
            "ts": _ts_array(ts_us),
            "lat": np.round(lat, 8),
            "lon": np.round(lon, 8),
            "heading_deg": heading,
            "speed_kmh": np.round(traj.v * 3.6, 3),
            "s_m": np.round(traj.s, 3),
        },
    )
    _write_parquet(
        tdir / "controls.parquet",
        {
            "ts": _ts_array(ts_us),
            "steering_deg": np.degrees(traj.delta) * config.steering_ratio,
            "speed_kmh": traj.v * 3.6,
        },
    )
    _write_parquet(tdir / "lights.parquet", town.lights.table())
    pn = sorted(peds)
    iv = np.vstack([peds[n] for n in pn]) if pn else np.zeros((0, 2))
    _write_parquet(
        tdir / "pedestrians.parquet",
        {
            "node_id": np.repeat(np.asarray(pn, np.int64), [len(peds[n]) for n in pn]),
            "start": _ts_array(np.round(iv[:, 0] * 1e6).astype(np.int64)),
            "end": _ts_array(np.round(iv[:, 1] * 1e6).astype(np.int64)),
        },
    )
    info = {
        "drive_id": drive_id,
        "start_epoch_s": t_start,
        "steps": n,
        "route_nodes": int(len(driven)),
        "route_length_m": round(float(path.s_nodes[k_end]), 3),
        "driven_m": round(float(traj.s[-1]), 3),
        "driver": params.to_dict(),
        "stop_line_before_signal_m": STOP_LINE_BEFORE_SIGNAL_M,
        "sample_spacing_m": DL,
    }
    # only when they apply, so that the files of a plain drive stay as they were
    if redraws:
        info["redraws"] = redraws
    if sensor_draw:
        info["sensors"] = sensor_draw
    (tdir / "driver.json").write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")
    if graph is not None:
        _write_truth_features(
            tdir / "features.parquet",
            graph,
            town,
            driven,
            path.s_nodes[: k_end + 1],
            traj.s,
            ts_us,
        )

    # --- frames
    if renderer is not None:
        _write_frames(
            ddir / "frames.parquet", renderer, town, path, events, peds, traj, ts_us, config
        )


def _write_truth_features(path, graph, town, route_nodes, s_nodes, s_true, ts_us) -> None:
    """Write ``features.parquet`` (``ts`` plus the truth features) for one drive."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from mapfeat.simulate.truth import truth_features

    lonlat = town.lonlat[[town.index[int(n)] for n in route_nodes]]
    try:
        df = truth_features(graph, route_nodes, s_nodes, lonlat, np.asarray(s_true))
    except MapfeatError as exc:
        raise MapfeatError(f"{path}: truth features: {exc}") from None
    table = pa.Table.from_pandas(df, preserve_index=False).replace_schema_metadata(None)
    table = table.add_column(0, "ts", _ts_array(ts_us))
    pq.write_table(table, path)


def _write_frames(path, renderer, town, path_ref, events, peds, traj, ts_us, config) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq
    from tqdm import tqdm

    from mapfeat.simulate.render import encode_png

    sig = np.flatnonzero(events.kind == 0)
    crs = np.flatnonzero(events.kind == 1)
    ev_ell = events.ell
    lights = town.lights
    X, Y, TX, TY = path_ref.x, path_ref.y, path_ref.tx, path_ref.ty
    end_i = len(X) - 1
    images = []
    for k in tqdm(
        range(len(traj.t)),
        desc="frames",
        unit="frame",
        file=sys.stderr,
        leave=False,
        disable=not config.progress,
    ):
        ell, t = traj.ell[k], ts_us[k] / 1e6
        light = None
        j = np.searchsorted(ev_ell[sig], ell - 0.5) if len(sig) else 0
        if len(sig) and j < len(sig) and ev_ell[sig[j]] - ell < 80.0:
            e = sig[j]
            i = min(int(ev_ell[e] / DL), end_i)
            st = int(lights.state(int(events.ref[e]), int(events.group[e]), t))
            light = (X[i] + 3.5 * TY[i], Y[i] - 3.5 * TX[i], 3.0, st)
        walkers = []
        if len(crs):
            j = np.searchsorted(ev_ell[crs], ell - 0.5)
            while j < len(crs) and ev_ell[crs[j]] - ell < 60.0:
                e = crs[j]
                iv = peds.get(int(events.ref[e]))
                if iv is not None:
                    m = np.flatnonzero((iv[:, 0] <= t) & (iv[:, 1] >= t))
                    if len(m):
                        frac = (t - iv[m[0], 0]) / (iv[m[0], 1] - iv[m[0], 0])
                        i = min(int((ev_ell[e] + 3.0) / DL), end_i)
                        off = -5.0 + 10.0 * frac
                        walkers.append((X[i] + off * TY[i], Y[i] - off * TX[i]))
                j += 1
        img = renderer.render(traj.x[k], traj.y[k], traj.psi[k], light, walkers)
        images.append(encode_png(img))
    table = pa.table(
        {
            "ts": _ts_array(ts_us),
            "camera": pa.array(["front"] * len(images), pa.string()),
            "image": pa.array(images, pa.binary()),
        }
    )
    pq.write_table(table, path, compression="none")


def _ts_array(ts_us: np.ndarray):
    import pyarrow as pa

    return pa.array(ts_us.astype(np.int64), pa.timestamp("us", tz="UTC"))


def _write_parquet(path, cols: dict) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table(cols), path)


def _epoch_str(us: np.ndarray) -> np.ndarray:
    us = np.asarray(us, np.int64)
    sec, frac = np.divmod(us, 1_000_000)
    return np.char.add(
        np.char.add(sec.astype(str), "."), np.char.zfill((frac // 1000).astype(str), 3)
    )


def _f(a: np.ndarray, nd: int) -> np.ndarray:
    return np.char.mod(f"%.{nd}f", np.asarray(a, float) + 0.0)


def _write_csv(path, header: list[str], cols: list[np.ndarray]) -> None:
    lines = [",".join(header)]
    if cols and len(cols[0]):
        body = cols[0].astype(object)
        for c in cols[1:]:
            body = body + "," + c.astype(object)
        lines.extend(body.tolist())
    with open(path, "w", encoding="ascii", newline="\n") as f:
        f.write("\n".join(lines) + "\n")
