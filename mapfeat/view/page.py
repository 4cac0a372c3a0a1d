"""Writing the viewer: one self-contained HTML page per drive and the store index.

Layout of the output folder::

    OUT/index.html              the store index (drives, figures, errors)
    OUT/plotly-basic-<version>.min.js  plotly.js, once for all pages
    OUT/drives/<drive_id>.html  one page per drive

Nothing is fetched from a network: the pages need only these files, opened from disk
(``file://``) or served by any static server. Every file is written under a temporary
name and renamed into place, so a failed run leaves earlier files as they were.
"""

from __future__ import annotations

import base64
import html
import json
import os
import re
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import quote

import numpy as np
import pandas as pd

from mapfeat._outdir import check_output_dir, read_marker, write_marker
from mapfeat.errors import InputError, MapfeatError, StoreError
from mapfeat.view._glue import GLUE_JS
from mapfeat.view.config import ViewConfig
from mapfeat.view.data import DriveData, load_drive, nearby_edges, store_summary
from mapfeat.view.figures import map_figure, time_figure

__all__ = [
    "ViewResult",
    "write_view",
    "drive_page",
    "index_page",
    "plotly_js",
    "READOUT",
    "BASIC_BUNDLE",
]

#: Read-out rows of a drive page: (label, series, decimals, unit).
READOUT: tuple[tuple[str, str, int, str], ...] = (
    ("edge_id", "f:edge_id", 0, ""),
    ("s_m", "f:s_m", 1, "m"),
    ("dist_intersection_m", "f:dist_intersection_m", 1, "m"),
    ("dist_traffic_light_m", "f:dist_traffic_light_m", 1, "m"),
    ("dist_pedestrian_crossing_m", "f:dist_pedestrian_crossing_m", 1, "m"),
    ("dist_yield_sign_m", "f:dist_yield_sign_m", 1, "m"),
    ("speed_limit_kmh", "f:speed_limit_kmh", 1, "km/h"),
    ("free_flow_speed_kmh", "f:free_flow_speed_kmh", 1, "km/h"),
    ("curvature_1pm", "f:curvature_1pm", 5, "1/m"),
    ("turn_number", "f:turn_number", 0, ""),
    ("our_road_heading_deg", "f:our_road_heading_deg", 1, "deg"),
    ("other_roads_heading_deg", "f:other_roads_heading_deg", 1, "deg"),
    ("future_heading_1m_deg", "f:future_heading_1m_deg", 1, "deg"),
    ("future_heading_5m_deg", "f:future_heading_5m_deg", 1, "deg"),
    ("future_heading_10m_deg", "f:future_heading_10m_deg", 1, "deg"),
    ("future_heading_20m_deg", "f:future_heading_20m_deg", 1, "deg"),
    ("future_heading_50m_deg", "f:future_heading_50m_deg", 1, "deg"),
    ("CAN steering_deg", "can:steering_deg", 1, "deg"),
    ("CAN speed_kmh", "can:speed_kmh", 1, "km/h"),
)

#: The cursor's step (ms): the feature grid's.
STEP_MS = 100

_CSS = """
body{font-family:system-ui,sans-serif;margin:0 12px;color:#222}
header{display:flex;gap:16px;align-items:baseline;flex-wrap:wrap}
h1{font-size:1.3em;margin:8px 0} .meta{color:#555;font-size:.9em}
#controls{position:sticky;top:0;z-index:10;background:#fff;padding:6px 0;
 display:flex;gap:10px;align-items:center;border-bottom:1px solid #ddd}
#cursor{flex:1} #cursor-time{font-variant-numeric:tabular-nums;min-width:16em}
.top{display:grid;grid-template-columns:minmax(0,3fr) minmax(280px,1fr);gap:12px;margin-top:8px}
#map{height:62vh;min-height:420px}
aside figure{margin:0} #frame{width:100%;image-rendering:auto;background:#eee;min-height:60px}
figcaption{font-size:.85em;color:#555}
table{border-collapse:collapse;font-size:.85em} td,th{padding:1px 6px;text-align:left}
td.v{text-align:right;font-variant-numeric:tabular-nums;min-width:6em}
tr:nth-child(even){background:#f6f6f6}
.wrap{position:relative}
#car{position:absolute;width:14px;height:14px;margin:-9px 0 0 -9px;border-radius:50%;
 background:#d62728;border:2px solid #fff;box-shadow:0 0 3px #000;pointer-events:none;display:none}
#time-cursor{position:absolute;width:2px;margin-left:-1px;background:#d62728;
 pointer-events:none;display:none}
"""


@dataclass(frozen=True)
class ViewResult:
    """What :func:`write_view` wrote.

    Attributes
    ----------
    index
        Path of ``index.html``.
    pages
        Drive id -> path of its page, for the pages written by this run.
    sizes
        Drive id -> page size in bytes.
    failed
        Drive id -> one-line reason, for drives whose page could not be made.
    plotly_js
        Path of the shared plotly.js file (its size is not counted in ``sizes``).
    """

    index: Path
    pages: dict[str, Path] = field(default_factory=dict)
    sizes: dict[str, int] = field(default_factory=dict)
    failed: dict[str, str] = field(default_factory=dict)
    plotly_js: Path | None = None


#: plotly.js's "basic" bundle (scatter, bar, pie and the core: everything a page uses),
#: shipped beside this module: a quarter of the full bundle's size, and it loads in about
#: half the time (benchmarks/results/view.md).
BASIC_BUNDLE = Path(__file__).with_name("plotly-basic.min.js")


def _bundle_version(path: Path) -> str | None:
    """The version in a plotly.js bundle's licence header (``... v4.1.1``), or None."""
    try:
        with open(path, encoding="utf-8") as fh:
            head = fh.read(300)
    except OSError:
        return None
    m = re.search(r"plotly\.js \(basic - minified\) v(\S+)", head)
    return m.group(1) if m else None


def plotly_js() -> tuple[str, str]:
    """The shared plotly.js: ``(file name, source)``.

    The basic bundle where it is present and of the same plotly.js version as the
    installed plotly's full bundle (whose figure JSON the pages hold); otherwise the
    full bundle that comes with plotly.

    Returns
    -------
    (str, str)
        ``plotly-basic-<version>.min.js`` or ``plotly-<version>.min.js``, and its text.
    """
    from plotly.offline import get_plotlyjs, get_plotlyjs_version

    version = get_plotlyjs_version()
    if _bundle_version(BASIC_BUNDLE) == version:
        return f"plotly-basic-{version}.min.js", BASIC_BUNDLE.read_text(encoding="utf-8")
    return f"plotly-{version}.min.js", get_plotlyjs()


def _atomic_write(path: Path, data: bytes) -> None:
    # NAME.tmp: the output-folder check knows it as a write of ours cut short
    tmp = path.with_name(f"{path.name}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _b64(a, dtype: str) -> dict:
    """A typed array in plotly's own encoding (``{"dtype", "bdata"}``, little-endian)."""
    arr = np.ascontiguousarray(np.asarray(a, dtype={"f4": "<f4", "f8": "<f8", "i4": "<i4"}[dtype]))
    return {"dtype": dtype, "bdata": base64.b64encode(arr.tobytes()).decode("ascii")}


def _times(t: np.ndarray, t0: float) -> dict:
    """Epoch-ms times as int32 ms after ``t0`` where that is exact (half the bytes)."""
    rel = np.asarray(t, np.float64) - t0
    if len(rel) and (np.any(rel != np.round(rel)) or rel.max() >= 2**31 or rel.min() < -(2**31)):
        return _b64(t, "f8")
    return {**_b64(rel, "i4"), "add": t0}


def _ids(v: np.ndarray) -> dict:
    """Edge ids (NaN = NULL) as int32 with -1 for NULL where they fit, else float64."""
    ok = np.isfinite(v)
    if ok.any() and (v[ok].min() < 0 or v[ok].max() >= 2**31):
        return _b64(v, "f8")
    return {**_b64(np.where(ok, v, -1), "i4"), "nan": -1}


def _series(d: DriveData) -> tuple[dict, list]:
    t0 = float(d.fix_t[0]) if len(d.fix_t) else 0.0
    s = {
        "fix_t": _times(d.fix_t, t0),
        "grid_t": _times(d.grid_t, t0),
        "car_x": _b64(d.car_x if d.extracted else d.fix_x, "f4"),
        "car_y": _b64(d.car_y if d.extracted else d.fix_y, "f4"),
        "can_t": _times(d.can_t, t0),
        "can:steering_deg": _b64(d.can_steering, "f4"),
        "can:speed_kmh": _b64(d.can_speed, "f4"),
    }
    for col, v in d.features.items():
        if col != "other_roads_heading_deg":
            s[f"f:{col}"] = _ids(v) if col == "edge_id" else _b64(v, "f4")
    # other roads: each distinct list once (they change only at intersections)
    lists = d.features["other_roads_heading_deg"]
    uniq: dict[str, int] = {}
    values: list = []
    idx = np.empty(len(lists), np.int32)
    for i, v in enumerate(lists):
        key = json.dumps(v)
        if key not in uniq:
            uniq[key] = len(values)
            values.append(v)
        idx[i] = uniq[key]
    s["other_roads_idx"] = _b64(idx, "i4")
    return s, values


def _json_for_script(text: str) -> str:
    # JSON inside <script>: "</" would end the element; "<\/" is the same JSON string
    return text.replace("</", "<\\/")


def drive_page(d: DriveData, graph, config: ViewConfig, plotly_src: str, index_href: str) -> str:
    """The HTML of one drive page.

    Parameters
    ----------
    d
        The drive's data (:func:`~mapfeat.view.data.load_drive`).
    graph
        The road graph.
    config
        Viewer configuration (map margin, gap tolerance).
    plotly_src
        Relative URL of the shared plotly.js.
    index_href
        Relative URL of the store index.

    Returns
    -------
    str
        A complete HTML document.
    """
    import plotly.io as pio

    near = nearby_edges(graph, d.fix_x, d.fix_y, config.margin_m)
    t_all = np.concatenate([d.fix_t, d.grid_t])
    t_min, t_max = float(t_all.min()), float(t_all.max())
    series, other_roads = _series(d)
    frames = [base64.b64encode(f.jpeg).decode("ascii") for f in d.frames]
    rest = {
        "series": series,
        "other_roads": other_roads,
        "frames": frames,
        "frame_t": [f.t_ms for f in d.frames],
        "t_min": t_min,
        "t_max": t_max,
        "step_ms": STEP_MS,
        "max_points": config.max_points,
        "gap_ms": config.gap_s * 1000.0,
        "car_time": "grid_t" if d.extracted else "fix_t",
    }
    payload = (
        '{"map":' + pio.to_json(map_figure(d, graph, near), validate=False)
        + ',"time":' + pio.to_json(time_figure(t_min, t_max), validate=False)
        + "," + json.dumps(rest, separators=(",", ":"), allow_nan=False)[1:]
    )  # fmt: skip
    rows = "\n".join(
        f'<tr><td>{html.escape(label)}</td><td class="v" id="v-{html.escape(ref)}" '
        f'data-series="{html.escape(ref)}" data-digits="{digits}"></td><td>{unit}</td></tr>'
        for label, ref, digits, unit in READOUT
    )
    meta = _drive_meta(d)
    frame_block = (
        '<figure><img id="frame" alt="camera frame nearest the cursor">'
        '<figcaption id="frame-time"></figcaption></figure>'
        if d.frames
        else '<p class="meta" id="frame-time">no camera frames in the store for this drive</p>'
        '<img id="frame" alt="" hidden>'
    )
    title = html.escape(d.drive_id)
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<title>drive {title} · mapfeat view</title>
<link rel="icon" href="data:,">
<style>{_CSS}</style>
<script src="{plotly_src}"></script>
</head><body>
<header><a href="{index_href}">&larr; store index</a><h1>drive {title}</h1>
<span class="meta">{meta}</span></header>
<div id="controls"><button id="play" type="button">▶ play</button>
<label>speed <select id="rate"><option value="1">1×</option><option value="5">5×</option>
<option value="20" selected>20×</option><option value="60">60×</option></select></label>
<input type="range" id="cursor" aria-label="time cursor"><span id="cursor-time"></span></div>
<div class="top"><div class="wrap"><div id="map"></div><div id="car"></div></div>
<aside>{frame_block}
<table id="readout"><tr><th>at the cursor</th><th></th><th></th></tr>
{rows}</table></aside></div>
<div class="wrap"><div id="time"></div><div id="time-cursor"></div></div>
<script type="application/json" id="mapfeat-data">{_json_for_script(payload)}</script>
<script>{GLUE_JS}</script>
</body></html>
"""


def _drive_meta(d: DriveData) -> str:
    n = len(d.fix_t)
    dur = (d.fix_t[-1] - d.fix_t[0]) / 1000.0 if n else 0.0
    start = pd.Timestamp(d.fix_t[0], unit="ms", tz="UTC").strftime("%Y-%m-%d %H:%M:%S UTC")
    parts = [start, f"{dur / 60:.1f} min", f"{n} fixes"]
    if d.matched:
        parts.append(f"{(d.fix_edge >= 0).mean():.1%} matched")
        parts.append(f"{len(d.route)} route edges")
    else:
        parts.append("not matched yet")
    if not d.extracted:
        parts.append("no features yet")
    parts.append(f"{len(d.frames)} of {d.frames_total} frames shown")
    return html.escape(" · ".join(parts))


def _fmt(v, spec: str, empty: str = "–") -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return empty
    return format(v, spec)


def index_page(store_label: str, summary: pd.DataFrame, errors: pd.DataFrame, links: dict) -> str:
    """The HTML of the store index.

    Parameters
    ----------
    store_label
        How the store is named on the page.
    summary, errors
        From :func:`~mapfeat.view.data.store_summary`.
    links
        Drive id -> relative URL of its page (drives without a page are listed unlinked).

    Returns
    -------
    str
        A complete HTML document.
    """
    body = []
    for r in summary.itertuples(index=False):
        d = html.escape(r.drive_id)
        name = f'<a href="{links[r.drive_id]}">{d}</a>' if r.drive_id in links else d
        start = "–" if pd.isna(r.start) else pd.Timestamp(r.start).strftime("%Y-%m-%d %H:%M:%S")
        scen = "".join(
            f'<td class="v">{n}<span class="meta"> ({n / 10:.0f} s)</span></td>'
            for n in (r.scenario_a, r.scenario_b, r.scenario_c)
        )
        body.append(
            f"<tr><td>{name}</td><td>{start}</td>"
            f'<td class="v">{_fmt(r.duration_s / 60, ".1f")}</td>'
            f'<td class="v">{_fmt(r.length_km, ".2f")}</td><td class="v">{r.fixes}</td>'
            f'<td class="v">{_fmt(r.coverage * 100, ".1f")}</td>'
            f'<td class="v">{_fmt(r.mean_prob, ".3f")}</td><td class="v">{r.steps}</td>'
            f"{scen}</tr>"
        )
    err = "".join(
        f"<tr><td>{html.escape(str(e.drive_id))}</td><td>{html.escape(str(e.stage))}</td>"
        f"<td>{html.escape(str(e.reason))}</td>"
        f"<td>{pd.Timestamp(e.ts).strftime('%Y-%m-%d %H:%M:%S')}</td></tr>"
        for e in errors.itertuples(index=False)
    )
    err_table = (
        '<table id="errors"><tr><th>drive</th><th>stage</th><th>reason</th>'
        f"<th>recorded (UTC)</th></tr>{err}</table>"
        if len(errors)
        else '<p id="errors">No errors recorded.</p>'
    )
    made = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>mapfeat view · {html.escape(store_label)}</title>
<link rel="icon" href="data:,"><style>{_CSS}</style></head><body>
<h1>Store <code>{html.escape(store_label)}</code></h1>
<p class="meta">{len(summary)} drives · written {made} by <code>mapfeat view</code>.
Length is along the matched route on the feature grid; coverage is the share of GPS fixes
matched; scenario columns count 0.1 s steps of the store's scenario views
(A: traffic light or crossing &lt; 40 m at ≤ 50 km/h; B: curvature &gt; 0.01 1/m at
80 km/h, no intersection within 100 m; C: intersection &lt; 20 m).</p>
<table id="drives"><tr><th>drive</th><th>start (UTC)</th><th>duration (min)</th>
<th>length (km)</th><th>fixes</th><th>match coverage (%)</th><th>mean prob</th>
<th>feature steps</th><th>scenario A</th><th>scenario B</th><th>scenario C</th></tr>
{"".join(body)}</table>
<h2>Errors</h2>
{err_table}
</body></html>
"""


def _progress(items: Sequence[str]):
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        return items
    return tqdm(items, desc="view", unit="drive", file=sys.stderr, leave=False)


def write_view(
    store: str | os.PathLike[str],
    graph: str | os.PathLike[str],
    out: str | os.PathLike[str],
    drives: Sequence[str] | None = None,
    config: ViewConfig = ViewConfig(),  # noqa: B008
    *,
    progress: bool = True,
) -> ViewResult:
    """Write the store index and the pages of ``drives`` (all drives with GPS by default).

    Parameters
    ----------
    store
        Feature store folder or URI.
    graph
        Graph folder the drives were matched on.
    out
        Output folder: new, empty, or written by an earlier ``write_view`` (its files
        are replaced one by one; pages of drives not named this time stay).
    drives
        Drive ids to write pages for; every id must have GPS in the store.
    config
        What a page holds.
    progress
        Show a progress bar on stderr.

    Returns
    -------
    ViewResult
        The files written and the drives that failed.

    Raises
    ------
    StoreError
        If the store does not exist.
    InputError
        If a requested drive has no GPS in the store.
    OutputDirError
        If ``out`` holds anything ``write_view`` did not write.
    """
    from mapfeat.graph import RoadGraph
    from mapfeat.store import Store, open_store

    st = Store(store)
    if not st.exists():
        raise StoreError(f"{store}: no such store")
    with_gps = st.drive_ids("gps")
    ids = list(dict.fromkeys(drives)) if drives else with_gps
    missing = [d for d in ids if d not in set(with_gps)]
    if missing:
        raise InputError(f"drive {missing[0]}: not in the store {store} (no gps partition)")
    out = Path(out)
    # before any work: only a new or empty folder, or one an earlier `mapfeat view` wrote
    check_output_dir(out, "view", what="mapfeat view folder")
    g = RoadGraph.load(graph)
    con = open_store(store)
    try:
        summary, errors = store_summary(con)
    finally:
        con.close()
    (out / "drives").mkdir(parents=True, exist_ok=True)
    name, source = plotly_js()
    js = out / name
    earlier = read_marker(out)
    entries = {"index.html", "drives", js.name, *(earlier["entries"] if earlier else ())}
    write_marker(out, "view", entries=entries)
    if not js.is_file():
        _atomic_write(js, source.encode("utf-8"))
    res = ViewResult(index=out / "index.html", plotly_js=js)
    for d in _progress(ids) if progress else ids:
        try:
            page = drive_page(
                load_drive(st, g, d, config), g, config, f"../{js.name}", "../index.html"
            )
        except MapfeatError as exc:
            res.failed[d] = " ".join(str(exc).split())
            continue
        data = page.encode("utf-8")
        path = out / "drives" / f"{d}.html"
        _atomic_write(path, data)
        res.pages[d], res.sizes[d] = path, len(data)
    links = {
        d: "drives/" + quote(f"{d}.html")
        for d in summary["drive_id"]
        if (out / "drives" / f"{d}.html").is_file()
    }
    _atomic_write(res.index, index_page(str(store), summary, errors, links).encode("utf-8"))
    return res
