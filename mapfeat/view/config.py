"""The viewer's one frozen configuration, :class:`ViewConfig`."""

from __future__ import annotations

from dataclasses import dataclass

from mapfeat.errors import ConfigError

__all__ = ["ViewConfig"]


@dataclass(frozen=True)
class ViewConfig:
    """What a drive page holds.

    Parameters
    ----------
    margin_m
        Graph edges within this distance (metres) of the drive's bounding box are drawn.
    max_frames
        At most this many camera frames per page (evenly spaced in time).
    min_frame_interval_s
        Frames on a page are at least this far apart in time (seconds).
    frame_max_width
        Frames wider than this (pixels) are scaled down before they are embedded.
    jpeg_quality
        JPEG quality (1-95) of the embedded frames.
    camera
        Camera whose frames are shown; ``None`` takes ``front`` where present, else the
        first camera in name order.
    max_points
        A time-panel line with more steps than this is drawn min/max-decimated to about
        this many points (the read-out always shows the full 0.1 s series).
    gap_s
        A feature or CAN value older than this (seconds) at the cursor is shown as
        missing (a gap in the grid: an unmatched stretch, a CAN outage).
    """

    margin_m: float = 150.0
    max_frames: int = 360
    min_frame_interval_s: float = 1.0
    frame_max_width: int = 320
    jpeg_quality: int = 70
    camera: str | None = None
    max_points: int = 2400
    gap_s: float = 0.2

    def __post_init__(self) -> None:
        checks = {
            "margin_m": self.margin_m >= 0,
            "max_frames": self.max_frames >= 0,
            "min_frame_interval_s": self.min_frame_interval_s >= 0,
            "frame_max_width": self.frame_max_width >= 16,
            "jpeg_quality": 1 <= self.jpeg_quality <= 95,
            "max_points": self.max_points >= 100,
            "gap_s": self.gap_s > 0,
        }
        for name, ok in checks.items():
            if not ok:
                raise ConfigError(f"view config: {name}={getattr(self, name)!r} is out of range")
