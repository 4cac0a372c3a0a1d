"""PNG figures of the report: error diagnosis bars (paper Fig. 4) and qualitative
frames with steering and speed gauges (paper Fig. 5). matplotlib, Agg backend."""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from mapfeat.evaluate.diagnosis import ATTRIBUTES

__all__ = ["GaugeValues", "QualitativeMoment", "diagnosis_figure", "qualitative_figure"]

_ATTR_COLOURS = {
    "speed_limit": ["#bcc1f5", "#9098ee", "#646fe8", "#3746e1"],
    "traffic_light": ["#ffc680", "#ff981a"],
    "crossing": ["#99e699", "#47d247"],
    "road": ["#ff8080", "#ff4d4d", "#ff1a1a"],
    "intersection": ["#dbbef4", "#c392ec", "#aa67e5", "#923cdd"],
}
_SOURCE_COLOURS = ("tab:blue", "tab:orange", "tab:red", "tab:green")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def diagnosis_figure(table: pd.DataFrame, path: str | Path, title: str = "") -> None:
    """Bar chart of the relative error rates, one panel for steering and one for speed.

    Parameters
    ----------
    table
        Output of :func:`mapfeat.evaluate.diagnosis.diagnose`.
    path
        PNG file to write.
    title
        Figure title (e.g. the run name).
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), sharey=True)
    for ax, key, label in ((axes[0], "steer", "steering"), (axes[1], "speed", "speed")):
        x0 = 0.0
        ticks, tick_labels = [], []
        for attr, subsets in ATTRIBUTES.items():
            block = table[table["attribute"] == attr].set_index("subset")
            xs = x0 + np.arange(len(subsets))
            vals = [
                float(block.loc[s, f"{key}_rel_pct"]) if s in block.index else np.nan
                for s in subsets
            ]
            vals = np.nan_to_num(np.asarray(vals), nan=0.0)
            ax.bar(xs, vals, color=_ATTR_COLOURS[attr], width=0.85, edgecolor="k", linewidth=0.3)
            for xi, s in zip(xs, subsets, strict=True):
                ax.text(xi, 1.0, s, rotation=90, ha="center", va="bottom", fontsize=7)
            ticks.append(float(xs.mean()))
            tick_labels.append(attr.replace("_", " "))
            x0 += len(subsets) + 1.0
        ax.set_xticks(ticks, tick_labels, fontsize=8)
        ax.set_ylim(0, 100)
        ax.set_title(f"{label} errors", fontsize=9)
    axes[0].set_ylabel("relative error rate (%)")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


@dataclass(frozen=True)
class GaugeValues:
    """Steering (deg) and speed (km/h) of one source at one frame."""

    steering: float
    speed: float


@dataclass(frozen=True)
class QualitativeMoment:
    """One row of the qualitative figure.

    Attributes
    ----------
    drive_id
        Drive.
    times
        Labels of the columns (seconds after the moment).
    frames
        Encoded image bytes (or ``None``) per column.
    values
        Per column, the gauge values per source (same order as the sources).
    """

    drive_id: str
    times: tuple[float, ...]
    frames: tuple[bytes | None, ...]
    values: tuple[tuple[GaugeValues, ...], ...]


def _decode(img: bytes | None) -> np.ndarray | None:
    if img is None:
        return None
    from PIL import Image

    try:
        return np.asarray(Image.open(io.BytesIO(img)).convert("RGB"))
    except Exception:  # an undecodable frame is shown as a blank panel
        return None


def _gauges(ax, values: tuple[GaugeValues, ...], colours: tuple[str, ...]) -> None:
    """Steering dial (needle turned by the wheel angle) and speed dial (0–130 km/h)."""
    t = np.linspace(0, 2 * np.pi, 100)
    ax.plot(-1.2 + np.cos(t), np.sin(t), color="0.6", lw=1)
    a = np.linspace(np.radians(210), np.radians(-30), 100)
    ax.plot(1.2 + np.cos(a), np.sin(a), color="0.6", lw=1)
    for i, (v, c) in enumerate(zip(values, colours, strict=False)):
        lw = max(4.0 - 1.2 * i, 1.2)  # the human needle widest, underneath
        if np.isfinite(v.steering):
            th = np.radians(90.0 + v.steering)
            ax.plot([-1.2, -1.2 + 0.9 * np.cos(th)], [0, 0.9 * np.sin(th)], color=c, lw=lw)
        if np.isfinite(v.speed):
            th = np.radians(210.0 - 240.0 * np.clip(v.speed, 0, 130) / 130.0)
            ax.plot([1.2, 1.2 + 0.9 * np.cos(th)], [0, 0.9 * np.sin(th)], color=c, lw=lw)
    ax.set_xlim(-2.3, 2.3)
    ax.set_ylim(-1.1, 1.1)
    ax.set_aspect("equal")
    ax.axis("off")


def qualitative_figure(
    moments: list[QualitativeMoment], sources: tuple[str, ...], path: str | Path
) -> None:
    """Frames at t, t + 1 s, t + 2 s with steering and speed gauges per source.

    Parameters
    ----------
    moments
        Rows of the figure.
    sources
        Names of the sources (the human first, then the runs), for the legend.
    path
        PNG file to write.
    """
    plt = _pyplot()
    ncol = max(len(m.times) for m in moments)
    fig = plt.figure(figsize=(3.2 * ncol, 3.3 * len(moments)))
    grid = fig.add_gridspec(2 * len(moments), ncol, height_ratios=[3, 1.4] * len(moments))
    colours = _SOURCE_COLOURS[: len(sources)]
    for i, m in enumerate(moments):
        for j, (t, img, vals) in enumerate(zip(m.times, m.frames, m.values, strict=True)):
            ax = fig.add_subplot(grid[2 * i, j])
            arr = _decode(img)
            if arr is not None:
                ax.imshow(arr, interpolation="nearest")
            else:
                ax.text(0.5, 0.5, "no frame", ha="center", va="center", transform=ax.transAxes)
            ax.set_title(f"{m.drive_id}, t + {t:g} s", fontsize=8)
            ax.axis("off")
            _gauges(fig.add_subplot(grid[2 * i + 1, j]), vals, colours)
    handles = [plt.Line2D([0], [0], color=c, lw=2) for c in colours]
    fig.legend(handles, sources, loc="lower center", ncol=len(sources), fontsize=8)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    fig.savefig(path, dpi=90)
    plt.close(fig)
