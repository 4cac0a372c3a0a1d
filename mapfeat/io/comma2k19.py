"""Import one comma2k19 segment into the ingest layout (``mapfeat import comma2k19``).

A comma2k19 segment folder (``<chunk>/<dongle>|<YYYY-MM-DD--HH-MM-SS>/<n>/``) holds numpy
arrays written without a file extension:

- ``processed_log/GNSS/live_gnss_ublox/{t, value}`` (or ``live_gnss_qcom``): ``t`` on the
  device's boot clock (s); ``value`` rows of latitude, longitude, speed (m/s),
  ``utc_timestamp`` (**milliseconds** since the epoch), altitude (m), bearing (deg);
- ``processed_log/CAN/speed/{t, value}`` (m/s) and ``processed_log/CAN/steering_angle/{t,
  value}`` (steering-wheel angle, deg), boot clock;
- ``global_pose/frame_times`` (boot clock, one per video frame) and ``video.hevc`` (20 fps).

The boot clock is put on UTC by the median of ``utc_timestamp / 1000 − t`` over the GNSS
rows (its spread is reported). GPS fixes keep their own ``utc_timestamp``; CAN samples and
frames get ``t + offset``. CAN rows are the speed samples, with the steering angle
interpolated linearly to their times. Frames are decoded from ``video.hevc`` with PyAV (the
``mapfeat[video]`` extra), one per 0.1 s step by default, as JPEG; without the video, the
frame times alone are written (``image`` NULL), which ``ingest`` keeps.
"""

from __future__ import annotations

import dataclasses
import io
import os
from pathlib import Path

import numpy as np
import pandas as pd

from mapfeat.errors import DriveLogError, InputError

__all__ = [
    "Comma2k19Config",
    "import_comma2k19",
    "read_segment",
    "boot_to_utc",
    "frame_steps",
    "segment_dirs",
    "default_drive_id",
    "GNSS_SOURCES",
]

#: GNSS logs tried in order (the u-blox receiver runs at 10 Hz, the Qualcomm one at ~0.5 Hz).
GNSS_SOURCES: tuple[str, ...] = ("live_gnss_ublox", "live_gnss_qcom")
#: How far (s) past the ends of the steering log its end value is held for a speed sample.
CAN_HOLD_S = 0.1
#: Largest spread (s) of the boot-clock → UTC pairs accepted before the import refuses.
MAX_OFFSET_SPREAD_S = 1.0


@dataclasses.dataclass(frozen=True)
class Comma2k19Config:
    """How a segment is imported.

    Parameters
    ----------
    fps
        Frames kept per second (the first frame of each ``1 / fps`` step); the store's
        features are on a 0.1 s grid, hence 10.
    video
        Decode ``video.hevc`` when present (``False``: frame times only).
    image_size
        ``(width, height)`` to resize frames to, or ``None`` to keep the camera's size.
    jpeg_quality
        JPEG quality of the stored frames (1..95).
    """

    fps: float = 10.0
    video: bool = True
    image_size: tuple[int, int] | None = None
    jpeg_quality: int = 90

    def __post_init__(self) -> None:
        if not (self.fps > 0 and np.isfinite(self.fps)):
            raise InputError(f"fps must be a positive number, got {self.fps!r}")
        if not 1 <= int(self.jpeg_quality) <= 95:
            raise InputError(f"jpeg_quality must be in 1..95, got {self.jpeg_quality!r}")
        if self.image_size is not None and min(self.image_size) < 1:
            raise InputError(f"image_size must be positive, got {self.image_size!r}")


def _load(path: Path, ncols: int | None) -> np.ndarray:
    if not path.is_file():
        raise DriveLogError(f"{path}: missing (comma2k19 segment layout)")
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise DriveLogError(f"{path}: not a numpy array: {' '.join(str(exc).split())}") from None
    try:
        arr = np.asarray(arr, dtype="float64")
    except (TypeError, ValueError):
        raise DriveLogError(f"{path}: not numbers (dtype {arr.dtype})") from None
    if ncols is not None:
        if arr.ndim == 1 and ncols == 1:
            arr = arr[:, None]
        if arr.ndim != 2 or arr.shape[1] < ncols:
            raise DriveLogError(f"{path}: shape {arr.shape}, expected (n, {ncols})")
    elif arr.ndim != 1:
        raise DriveLogError(f"{path}: shape {arr.shape}, expected (n,)")
    return arr


def _series(folder: Path, ncols: int) -> tuple[np.ndarray, np.ndarray]:
    t = _load(folder / "t", None)
    v = _load(folder / "value", ncols)
    if len(t) != len(v):
        raise DriveLogError(f"{folder}: t has {len(t)} rows, value {len(v)}")
    if not len(t):
        raise DriveLogError(f"{folder}: no rows")
    return t, v


def read_segment(segment_dir: str | os.PathLike[str]) -> dict[str, np.ndarray | str | None]:
    """Load a segment's arrays, checked for layout and shape.

    Returns
    -------
    dict
        ``gnss_t``, ``gnss`` (n × 6), ``gnss_source``, ``speed_t``, ``speed``,
        ``steer_t``, ``steer``, ``frame_times`` (or ``None``), ``video`` (path or
        ``None``).

    Raises
    ------
    DriveLogError
        A required array is missing, unreadable or of the wrong shape.
    """
    seg = Path(segment_dir)
    if not seg.is_dir():
        raise DriveLogError(f"{seg}: not a comma2k19 segment folder")
    log = seg / "processed_log"
    src = next((s for s in GNSS_SOURCES if (log / "GNSS" / s / "t").is_file()), None)
    if src is None:
        raise DriveLogError(
            f"{seg}: no GNSS log ({' or '.join(f'processed_log/GNSS/{s}/t' for s in GNSS_SOURCES)})"
        )
    gnss_t, gnss = _series(log / "GNSS" / src, 6)
    speed_t, speed = _series(log / "CAN" / "speed", 1)
    steer_t, steer = _series(log / "CAN" / "steering_angle", 1)
    ft_path = seg / "global_pose" / "frame_times"
    frame_times = _load(ft_path, None) if ft_path.is_file() else None
    video = seg / "video.hevc"
    return {
        "gnss_t": gnss_t,
        "gnss": gnss,
        "gnss_source": src,
        "speed_t": speed_t,
        "speed": speed[:, 0],
        "steer_t": steer_t,
        "steer": steer[:, 0],
        "frame_times": frame_times,
        "video": video if video.is_file() else None,
    }


def boot_to_utc(boot_t: np.ndarray, utc_ms: np.ndarray) -> tuple[float, float, int]:
    """Offset (s) from the boot clock to UTC: median of ``utc_ms / 1000 − boot_t``.

    Returns
    -------
    tuple
        ``(offset_s, spread_s, n)``: the median, the 5–95 % range of the pairs, and how
        many finite pairs there were.
    """
    d = np.asarray(utc_ms, dtype="float64") / 1000.0 - np.asarray(boot_t, dtype="float64")
    d = d[np.isfinite(d)]
    if not len(d):
        raise DriveLogError("GNSS: no finite (t, utc_timestamp) pair to put the boot clock on UTC")
    lo, hi = np.percentile(d, [5, 95])
    return float(np.median(d)), float(hi - lo), len(d)


def frame_steps(frame_times: np.ndarray, fps: float) -> np.ndarray:
    """Indices of the first frame in each ``1 / fps`` step (sorted, increasing times)."""
    ft = np.asarray(frame_times, dtype="float64")
    ok = np.isfinite(ft)
    if not ok.any():
        return np.zeros(0, dtype="int64")
    step = np.floor((ft - ft[ok].min()) * fps + 1e-6)
    step[~ok] = -1
    idx = np.flatnonzero(ok)
    _, first = np.unique(step[idx], return_index=True)
    return idx[first]


def _utc(seconds: np.ndarray) -> pd.Series:
    """Epoch seconds -> UTC microseconds; NaN and times outside 1970..2100 become NaT (the
    readers then drop and count them)."""
    from mapfeat.io._clean import EPOCH_MAX_S

    sec = np.asarray(seconds, dtype="float64")
    ok = np.isfinite(sec) & (sec >= 0) & (sec <= EPOCH_MAX_S)
    us = np.where(ok, np.round(np.where(ok, sec, 0.0) * 1e6), 0).astype("int64")
    arr = us.astype("datetime64[us]")
    arr[~ok] = np.datetime64("NaT")
    return pd.Series(arr).dt.tz_localize("UTC")


def _gps(seg: dict) -> pd.DataFrame:
    v = seg["gnss"]
    return pd.DataFrame(
        {
            "ts": _utc(v[:, 3] / 1000.0),  # utc_timestamp is in milliseconds
            "lat": v[:, 0],
            "lon": v[:, 1],
            "speed_kmh": v[:, 2] * 3.6,
            "heading_deg": np.mod(v[:, 5], 360.0),
        }
    )


def _can(seg: dict, offset: float) -> pd.DataFrame:
    t, st_t, st = seg["speed_t"], seg["steer_t"], seg["steer"]
    order = np.argsort(st_t, kind="stable")
    steer = np.interp(t, st_t[order], st[order])
    # beyond the steering log's ends, hold its end value for one CAN period at most
    far = (t < st_t[order[0]] - CAN_HOLD_S) | (t > st_t[order[-1]] + CAN_HOLD_S)
    steer[far] = np.nan
    return pd.DataFrame(
        {"ts": _utc(t + offset), "steering_deg": steer, "speed_kmh": seg["speed"] * 3.6}
    )


def _encode(frame, cfg: Comma2k19Config) -> bytes:
    img = frame.to_image()
    if cfg.image_size is not None:
        img = img.resize(tuple(int(x) for x in cfg.image_size))
    buf = io.BytesIO()
    img.convert("RGB").save(buf, format="JPEG", quality=int(cfg.jpeg_quality))
    return buf.getvalue()


def decode_frames(
    video: Path, wanted: np.ndarray, cfg: Comma2k19Config
) -> tuple[dict[int, bytes], int | None]:
    """JPEG bytes of the wanted frame indices of ``video`` (frame index -> bytes), and the
    number of frames in the video when it ended before the last wanted one (else ``None``)."""
    try:
        import av
    except ImportError:
        raise InputError(
            f"{video}: decoding needs PyAV: pip install 'mapfeat[video]' "
            "(or import frame times only with --no-video)"
        ) from None
    want = set(int(i) for i in wanted)
    last = max(want, default=-1)
    out: dict[int, bytes] = {}
    n: int | None = 0
    try:
        with av.open(str(video)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            for i, frame in enumerate(container.decode(stream)):
                n = i + 1
                if i in want:
                    out[i] = _encode(frame, cfg)
                if i >= last:
                    n = None  # stopped early: the video's length is not known
                    break
    except (av.error.FFmpegError, IndexError) as exc:
        if not out:
            raise DriveLogError(f"{video}: cannot decode: {' '.join(str(exc).split())}") from None
    return out, n


def _frames(seg: dict, offset: float, cfg: Comma2k19Config) -> tuple[pd.DataFrame, str]:
    ft = seg["frame_times"]
    idx = frame_steps(ft, cfg.fps)
    images: dict[int, bytes] = {}
    video = seg["video"] if cfg.video else None
    if video is not None:
        images, n = decode_frames(video, idx, cfg)
        missing = len(idx) - len(images)
        note = f"{video.name}: {len(images)} frames kept at {cfg.fps:g} Hz"
        if n is not None and n < len(ft):
            note += f" (the video holds {n} frames, frame_times {len(ft)}: the rest have no image)"
        elif missing:
            note += f" ({missing} without an image)"
    elif seg["video"] is not None:
        note = f"{len(idx)} frame times at {cfg.fps:g} Hz without images (--no-video)"
    else:
        note = f"no video.hevc: {len(idx)} frame times at {cfg.fps:g} Hz without images"
    df = pd.DataFrame(
        {
            "ts": _utc(ft[idx] + offset),
            "camera": "front",
            "image": pd.Series([images.get(int(i)) for i in idx], dtype=object),
            "path": pd.Series([None] * len(idx), dtype=object),
        }
    )
    return df, note


def segment_dirs(path: str | os.PathLike[str]) -> list[Path]:
    """The segment folders of ``path``: itself when it holds ``processed_log/``, else its
    numbered sub-folders that do (a route folder ``<dongle>|<time>/`` holds ``0/``, ``1/``…).

    Raises
    ------
    DriveLogError
        Neither a segment nor a route folder.
    """
    p = Path(path)
    if (p / "processed_log").is_dir():
        return [p]
    if p.is_dir():
        subs = [d for d in p.iterdir() if d.name.isdigit() and (d / "processed_log").is_dir()]
        if subs:
            return sorted(subs, key=lambda d: int(d.name))
    raise DriveLogError(
        f"{p}: not a comma2k19 segment folder (no processed_log/) nor a route folder of them"
    )


def default_drive_id(segment_dir: str | os.PathLike[str]) -> str:
    """``<route>--<n>`` of a segment folder ``…/<route>/<n>``, made safe.

    ``b0c9d2329ad1606b|2018-08-02--08-34-47/40`` → ``b0c9d2329ad1606b_2018-08-02--08-34-47--40``.
    """
    from mapfeat.io.ids import safe_drive_id

    seg = Path(os.path.abspath(segment_dir))
    name = f"{seg.parent.name}--{seg.name}" if seg.name.isdigit() and seg.parent.name else seg.name
    return safe_drive_id(name)


def import_comma2k19(
    segment_dir: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    drive_id: str | None = None,
    config: Comma2k19Config | None = None,
    force: bool = False,
) -> dict:
    """Write one comma2k19 segment as ``OUT/drives/<drive_id>/`` (gps, can, frames).

    Parameters
    ----------
    segment_dir
        The segment folder (holding ``processed_log/`` and ``global_pose/``).
    out
        Source folder to write (the ingest layout).
    drive_id
        Drive id (default: :func:`default_drive_id`).
    config
        Frame rate, video decoding, image size.
    force
        Replace the drive folder if it exists.

    Returns
    -------
    dict
        ``drive_id``, ``path``, ``rows`` (per table), ``offset_s``, ``spread_s`` and
        ``notes`` (one line per choice made: units, clock offset, frames).

    Raises
    ------
    DriveLogError
        The segment's layout is incomplete or its clocks cannot be matched.
    """
    from mapfeat.io._srcwrite import write_drive

    cfg = config or Comma2k19Config()
    seg_dir = Path(segment_dir)
    seg = read_segment(seg_dir)
    did = drive_id or default_drive_id(seg_dir)
    offset, spread, n = boot_to_utc(seg["gnss_t"], seg["gnss"][:, 3])
    if spread > MAX_OFFSET_SPREAD_S:
        raise DriveLogError(
            f"{seg_dir}: GNSS boot-clock/UTC pairs disagree by {spread:.2f} s (5-95 %): "
            "the CAN and frame times cannot be put on UTC"
        )
    gnss = f"processed_log/GNSS/{seg['gnss_source']}"
    notes = [
        f"{gnss}: utc_timestamp read as epoch milliseconds; speed m/s -> km/h",
        f"boot clock -> UTC offset {offset:.3f} s (median over {n} GNSS fixes, "
        f"spread {spread:.3f} s); CAN speed m/s -> km/h, steering interpolated to its times",
    ]
    tables = {"gps": _gps(seg), "can": _can(seg, offset)}
    if seg["frame_times"] is not None and len(seg["frame_times"]):
        tables["frames"], note = _frames(seg, offset, cfg)
        notes.append(note)
    else:
        notes.append("no global_pose/frame_times: no frames")
    path = write_drive(out, did, tables, force=force)
    return {
        "drive_id": did,
        "path": path,
        "rows": {k: len(v) for k, v in tables.items()},
        "offset_s": offset,
        "spread_s": spread,
        "notes": notes,
    }
