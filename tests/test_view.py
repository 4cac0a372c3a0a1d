"""``mapfeat view``: the offline pages, checked in a real browser (headless Chromium).

The store is a one-minute simulated drive run through the real pipeline (simulate →
graph → ingest → match → extract), plus an edited copy of it (``00000042``: five fixes
made unmatched and a segment break with a recorded reason) and a recorded error. The
browser tests open the written files from disk and compare what the page draws and shows
with the store's own rows.
"""

from __future__ import annotations

import html
import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mapfeat.cli import main
from mapfeat.store import Store

CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
EDITED = "00000042"  # a numeric-looking id must stay a string in file names and links
GPS_ONLY = "drive_gps_only"
ERROR_REASON = "gps.csv: row 3: lat 123.4 out of range [-90, 90]"


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """Store, graph and the written viewer for a one-minute simulated drive (+ an edit)."""
    from mapfeat.simulate import SimConfig, simulate

    root = tmp_path_factory.mktemp("view")
    sim = simulate(
        root / "sim",
        SimConfig(seed=4, minutes=1, drives=1, truth_features=False, progress=False),
    )
    graph, store = root / "graph", root / "store"
    for argv in (
        ["graph", "--osm", str(sim / "town.osm"), "--out", str(graph)],
        ["ingest", "--src", str(sim), "--store", str(store)],
        ["match", "--graph", str(graph), "--store", str(store)],
        ["extract", "--graph", str(graph), "--store", str(store)],
    ):
        assert main(argv) == 0, argv
    _edited_copy(Store(store), "drive_000", EDITED)
    gps = Store(store).read("gps", "drive_000").drop(columns="drive_id")
    Store(store).write("gps", GPS_ONLY, gps, {"fingerprint": "t"})  # ingested, not matched
    Store(store).record_error("ingest", "drive_bad", ERROR_REASON)
    return {"root": root, "store": store, "graph": graph, "out": root / "view"}


def _edited_copy(st: Store, src: str, dst: str) -> None:
    """``dst``: ``src`` with fixes 10-14 unmatched and a new segment from fix 15 on
    (``break_reason`` ``no_candidate``)."""
    for table in ("gps", "can", "frames", "features"):
        st.write(table, dst, st.read(table, src).drop(columns="drive_id"), {"fingerprint": "t"})
    m = st.read("matched", src).drop(columns="drive_id")
    for c in ("edge_id", "offset_m", "snap_lat", "snap_lon", "dist_m", "prob"):
        m.loc[10:14, c] = None
    m.loc[15:, "segment"] = 1
    m["break_reason"] = None
    m.loc[15:, "break_reason"] = "no_candidate"  # as the matcher writes it: per segment
    st.write("matched", dst, m, {"fingerprint": "t"})
    r = st.read("route", src).drop(columns="drive_id")
    st.write("route", dst, pd.concat([r, r.assign(segment=1)]), {"fingerprint": "t"})


@pytest.fixture(scope="module")
def written(site):
    """Exit status of ``mapfeat view`` over the whole store."""
    return main(["view", "--store", str(site["store"]), "--graph", str(site["graph"]),
                 "--out", str(site["out"])])  # fmt: skip


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} not found: install Debian's chromium package to run browser tests")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


def _open(browser, path: Path):
    """A tab with ``path`` loaded and ready; console errors collected in ``tab.errors``."""
    tab = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    tab.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    tab.on("pageerror", lambda exc: errors.append(str(exc)))
    tab.on("requestfailed", lambda r: errors.append(f"request failed: {r.url}"))
    tab.goto(path.as_uri())
    tab.errors = errors
    return tab


def _ready(tab):
    tab.wait_for_selector("body[data-ready='1']", timeout=60_000)
    return tab


def _page(site, drive: str) -> Path:
    return site["out"] / "drives" / f"{drive}.html"


def _ms(ts) -> float:
    return pd.Timestamp(ts).value / 1e6


# JS: per map trace name, the drawn markers and the drawn line pieces (subpaths).
DRAWN = """() => {
  const out = {};
  document.querySelectorAll('#map .scatterlayer .trace').forEach(g => {
    const name = g.__data__[0].trace.name;
    const pieces = Array.from(g.querySelectorAll('path.js-line'))
      .map(p => (p.getAttribute('d').match(/M/g) || []).length).reduce((a, b) => a + b, 0);
    out[name] = {points: g.querySelectorAll('path.point').length, pieces: pieces};
  });
  return out;
}"""


# ------------------------------------------------------------------- without a browser
def test_cli_writes_self_contained_pages_and_index(site, written, capsys):
    assert written == 0
    out = site["out"]
    js = list(out.glob("plotly-*.min.js"))
    assert len(js) == 1 and js[0].stat().st_size > 1_000_000
    for page in [out / "index.html", *(out / "drives").glob("*.html")]:
        text = page.read_text(encoding="utf-8")
        # nothing loaded from a network: every src/href is relative or a data: URI
        refs = re.findall(r'(?:src|href)="([^"]*)"', text)
        assert refs and all(not re.match(r"[a-z]+://", r) for r in refs), (page, refs)
    page = _page(site, "drive_000").read_text(encoding="utf-8")
    assert f'src="../{js[0].name}"' in page
    assert sorted(p.name for p in (out / "drives").iterdir()) == [
        f"{EDITED}.html",
        "drive_000.html",
        f"{GPS_ONLY}.html",
    ]


def test_index_lists_drives_with_figures_from_the_store(site, written):
    st = Store(site["store"])
    text = (site["out"] / "index.html").read_text(encoding="utf-8")
    rows = {}
    for tr in re.findall(r"<tr>(.*?)</tr>", text.split('id="drives"')[1].split("</table>")[0]):
        cells = [re.sub(r"<[^>]+>", "", c) for c in re.findall(r"<td[^>]*>(.*?)</td>", tr)]
        if cells:
            rows[cells[0]] = cells
    assert set(rows) == {"drive_000", EDITED, "drive_bad", GPS_ONLY}
    assert rows[GPS_ONLY][3] == "–" and rows[GPS_ONLY][5] == "–"  # not matched, no features
    assert f'href="drives/{EDITED}.html"' in text and 'href="drives/drive_bad' not in text
    for d in ("drive_000", EDITED):
        gps, m, f = st.read("gps", d), st.read("matched", d), st.read("features", d)
        cells = rows[d]
        dur = (gps.ts.iloc[-1] - gps.ts.iloc[0]).total_seconds() / 60
        length = sum(g.s_m.max() - g.s_m.min() for _, g in f.groupby("segment")) / 1000
        assert cells[2] == f"{dur:.1f}"
        assert cells[3] == f"{length:.2f}"
        assert cells[4] == str(len(gps))
        assert cells[5] == f"{m.edge_id.notna().mean() * 100:.1f}"
        assert cells[6] == f"{m.prob.mean():.3f}"
        assert cells[7] == str(len(f))
        # scenario definitions applied by hand to the feature rows
        a = ((f.dist_traffic_light_m < 40) | (f.dist_pedestrian_crossing_m < 40)) & (
            f.speed_limit_kmh <= 50
        )
        c = f.dist_intersection_m < 20
        assert cells[8].startswith(str(int(a.sum()))) and cells[10].startswith(str(int(c.sum())))
    assert rows[EDITED][5] == f"{55 / 60 * 100:.1f}"
    assert rows["drive_bad"][4] == "0"
    assert html.escape(ERROR_REASON) in text.split('id="errors"')[1]


def test_unknown_drive_and_missing_store_are_one_line_errors(site, tmp_path, capsys):
    out = tmp_path / "v"
    base = ["view", "--graph", str(site["graph"]), "--out", str(out)]
    assert main([*base, "--store", str(site["store"]), "--drive", "nope"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "drive nope" in err and "not in the store" in err
    assert main([*base, "--store", str(tmp_path / "absent")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no such store" in err
    assert not out.exists()  # nothing written
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "index.html").write_text("a user's own page")
    assert main([*base[:-1], str(mine), "--store", str(site["store"])]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "refusing to overwrite" in err
    assert (mine / "index.html").read_text() == "a user's own page"


def test_one_drive_only_and_page_size(site, tmp_path, capsys):
    out = tmp_path / "one"
    argv = ["view", "--store", str(site["store"]), "--graph", str(site["graph"]),
            "--out", str(out), "--drive", EDITED]  # fmt: skip
    assert main(argv) == 0
    assert capsys.readouterr().out.strip() == str(out / "index.html")
    assert [p.name for p in (out / "drives").iterdir()] == [f"{EDITED}.html"]
    size = (out / "drives" / f"{EDITED}.html").stat().st_size
    assert 20_000 < size < 1_000_000  # a one-minute drive: data and 60 frames, no plotly.js


def test_break_reason_column_is_shown_where_present():
    from mapfeat.view.data import DriveData
    from mapfeat.view.figures import _breaks

    n = 6
    d = DriveData(
        drive_id="x", fix_t=np.arange(n) * 1000.0, fix_x=np.zeros(n), fix_y=np.zeros(n),
        fix_edge=np.array([1, 1, -1, 2, 2, 3]), fix_dist=np.zeros(n), fix_prob=np.ones(n),
        fix_segment=np.array([0, 0, 0, 1, 1, 2]),
        fix_break_reason=np.array([None, None, None, "gap of 31 s", None, None], dtype=object),
        route=np.zeros((0, 3), np.int64), grid_t=np.zeros(0), car_x=np.zeros(0),
        car_y=np.zeros(0), features={}, can_t=np.zeros(0), can_steering=np.zeros(0),
        can_speed=np.zeros(0),
    )  # fmt: skip
    idx, text = _breaks(d)
    assert idx.tolist() == [3, 5]
    assert "reason: gap of 31 s" in text[0] and "reason: not recorded" in text[1]


def test_frames_are_subsampled_evenly():
    from mapfeat.view.data import select_frames

    t = np.arange(36_000) * 100.0  # one hour at 10 Hz
    pick = select_frames(t, 360, 1.0)
    assert len(pick) == 360 and np.all(np.diff(t[pick]) == 10_000.0)
    assert select_frames(t[:100], 360, 1.0).tolist() == list(range(0, 100, 10))  # >= 1 s apart


# ---------------------------------------------------------------------- in the browser
def test_drive_page_draws_every_fix_and_route_edge(site, written, browser, tmp_path):
    st = Store(site["store"])
    for d, unmatched, breaks in (("drive_000", 0, 0), (EDITED, 5, 1)):
        tab = _ready(_open(browser, _page(site, d)))
        drawn = tab.evaluate(DRAWN)
        n_gps, n_route = len(st.read("gps", d)), len(st.read("route", d))
        fixes = drawn["GPS fix (colour: prob)"]["points"]
        got_unmatched = drawn.get("unmatched fix", {"points": 0})["points"]
        assert fixes + got_unmatched == n_gps and got_unmatched == unmatched
        assert drawn["matched route"]["pieces"] == n_route
        assert drawn.get("segment break", {"points": 0})["points"] == breaks
        assert drawn["graph"]["pieces"] > 10  # edges around the drive
        if breaks:
            text = tab.evaluate(
                "document.getElementById('map').data.find(t => t.name === 'segment break').text"
            )
            assert text == ["segment break → segment 1<br>reason: no_candidate"]
        assert tab.errors == []
        if d == "drive_000":
            shot = tmp_path / "view_drive.png"
            tab.screenshot(path=str(shot), full_page=True)
            assert shot.stat().st_size > 50_000
            print(f"screenshot: {shot}")
        tab.close()


def test_a_drive_not_yet_matched_shows_its_fixes(site, written, browser):
    tab = _ready(_open(browser, _page(site, GPS_ONLY)))
    drawn = tab.evaluate(DRAWN)
    assert drawn["GPS fix (not matched)"]["points"] == len(
        Store(site["store"]).read("gps", GPS_ONLY)
    )
    assert drawn.get("matched route", {"pieces": 0})["pieces"] == 0
    assert tab.locator('[id="v-f:dist_intersection_m"]').inner_text() == "NULL"
    assert "not matched yet" in tab.inner_text("header")
    assert tab.errors == []
    tab.close()


def test_cursor_shows_the_store_values_at_that_time(site, written, browser):
    st = Store(site["store"])
    f, can = st.read("features", "drive_000"), st.read("can", "drive_000")
    m, frames = st.read("matched", "drive_000"), st.read("frames", "drive_000", columns=["ts"])
    tab = _ready(_open(browser, _page(site, "drive_000")))
    seen = set()
    for row in (f.iloc[len(f) // 5], f.iloc[len(f) // 2], f.iloc[-1]):
        t = _ms(row.ts)
        tab.locator("#cursor").fill(str(t))  # the slider, as a user moves it
        assert float(tab.get_attribute("body", "data-cursor")) == t
        vals = {}
        for col in ("dist_intersection_m", "dist_yield_sign_m", "speed_limit_kmh",
                    "curvature_1pm", "turn_number", "future_heading_50m_deg"):  # fmt: skip
            cell = tab.locator(f'[id="v-f:{col}"]')
            want = row[col]
            if pd.isna(want):
                assert cell.inner_text() == "NULL"
                continue
            # the page holds the store's float32 value exactly
            assert float(cell.get_attribute("data-value")) == float(np.float32(want)), col
            digits = int(cell.get_attribute("data-digits"))
            assert cell.inner_text() == (
                str(int(round(want))) if digits == 0 else f"{float(np.float32(want)):.{digits}f}"
            )
            vals[col] = cell.inner_text()
        other = tab.locator('[id="v-f:other_roads_heading_deg"]').get_attribute("data-value")
        want = row.other_roads_heading_deg
        assert (other == "") if want is None else np.allclose(json.loads(other), want)
        seen.add(tuple(sorted(vals.items())))
        # CAN: the latest sample at or before the cursor, NULL when older than 0.2 s
        c = can[can.ts <= row.ts].iloc[-1]
        steer = tab.locator('[id="v-can:steering_deg"]').inner_text()
        fresh = (row.ts - c.ts).total_seconds() <= 0.2
        assert steer == (f"{float(np.float32(c.steering_deg)):.1f}" if fresh else "NULL")
        # the car sits on the route near the matched fix of that second
        car = tab.evaluate("window.mapfeatView.car")
        assert tab.locator("#car").is_visible() and tab.locator("#time-cursor").is_visible()
        fix = m.iloc[np.argmin(np.abs((m.ts - row.ts).dt.total_seconds()))]
        from mapfeat.graph import RoadGraph

        gx, gy = RoadGraph.load(site["graph"]).to_xy(fix.snap_lon, fix.snap_lat)
        assert np.hypot(car["x"] - gx, car["y"] - gy) < 25.0
        # a frame of the store, the nearest one (frames are 1 s apart on the page)
        cap = tab.inner_text("#frame-time")
        shown = re.search(r"frame (\S+) UTC", cap).group(1)
        lag = float(re.search(r"\(([+-]?[\d.]+) s\)", cap).group(1))
        assert shown in set(frames.ts.dt.strftime("%H:%M:%S.%f").str[:12])
        assert abs(lag) <= 0.5 or row.ts > frames.ts.iloc[-1]
    assert len(seen) == 3  # the read-out changed with the cursor
    assert tab.errors == []
    tab.close()


def test_hover_on_a_fix_shows_time_edge_distance_and_prob(site, written, browser):
    st = Store(site["store"])
    m = st.read("matched", "drive_000")
    tab = _ready(_open(browser, _page(site, "drive_000")))
    k = 30
    pt = tab.evaluate_handle(
        f"""() => Array.from(document.querySelectorAll('#map .scatterlayer .trace'))
              .find(g => g.__data__[0].trace.name.startsWith('GPS fix'))
              .querySelectorAll('path.point')[{k}]"""
    ).as_element()
    tab.evaluate("() => window.scrollTo(0, 0)")
    pt.hover(force=True)
    tab.wait_for_selector("#map .hoverlayer .hovertext", timeout=5000)
    text = tab.evaluate(
        """() => Array.from(document.querySelectorAll('#map .hoverlayer .hovertext tspan.line'))
              .map(t => t.textContent).join('\\n')"""
    )
    row = m.iloc[k]
    assert row.ts.strftime("%H:%M:%S") in text
    assert f"edge {row.edge_id}" in text
    assert f"dist {row.dist_m:.1f} m" in text and f"prob {row.prob:.3f}" in text
    tab.close()


def test_play_moves_the_cursor_and_index_links_to_pages(site, written, browser):
    f = Store(site["store"]).read("features", "drive_000")
    tab = _ready(_open(browser, _page(site, "drive_000")))
    t0 = float(tab.get_attribute("body", "data-cursor"))
    tab.select_option("#rate", "60")
    tab.click("#play")
    tab.wait_for_function(f"+document.body.dataset.cursor > {t0} + 20000", timeout=10_000)
    tab.click("#play")  # pause
    t = float(tab.get_attribute("body", "data-cursor"))
    row = f[f.ts <= pd.Timestamp(t * 1e6, unit="ns", tz="UTC")].iloc[-1]
    assert tab.locator('[id="v-f:s_m"]').inner_text() == f"{float(np.float32(row.s_m)):.1f}"
    assert tab.locator('[id="v-f:s_m"]').inner_text() != f"{f.s_m.iloc[0]:.1f}"
    assert tab.errors == []
    tab.close()
    idx = _open(browser, site["out"] / "index.html")
    idx.click(f"text={EDITED}")
    _ready(idx)
    assert idx.url.endswith(f"drives/{EDITED}.html")
    assert idx.errors == []
    idx.close()


def test_basic_bundle_used_only_at_the_installed_plotly_js_version(tmp_path, monkeypatch):
    from plotly.offline import get_plotlyjs, get_plotlyjs_version

    from mapfeat.view import page

    v = get_plotlyjs_version()
    name, text = page.plotly_js()
    assert name == f"plotly-basic-{v}.min.js" and f"(basic - minified) v{v}" in text[:300]
    other = tmp_path / "plotly-basic.min.js"
    other.write_text("/**\n* plotly.js (basic - minified) v0.0.1\n*/\n")
    monkeypatch.setattr(page, "BASIC_BUNDLE", other)  # another version: the full bundle
    assert page.plotly_js() == (f"plotly-{v}.min.js", get_plotlyjs())
    monkeypatch.setattr(page, "BASIC_BUNDLE", tmp_path / "absent.js")
    assert page.plotly_js()[0] == f"plotly-{v}.min.js"


def test_pages_work_with_the_full_bundle_too(site, browser, tmp_path, monkeypatch):
    from mapfeat.view import page, write_view

    monkeypatch.setattr(page, "BASIC_BUNDLE", tmp_path / "absent.js")
    res = write_view(site["store"], site["graph"], tmp_path / "v", [EDITED], progress=False)
    assert res.plotly_js.name.startswith("plotly-") and "basic" not in res.plotly_js.name
    tab = _ready(_open(browser, res.pages[EDITED]))
    drawn = tab.evaluate(DRAWN)
    assert drawn["GPS fix (colour: prob)"]["points"] + drawn["unmatched fix"]["points"] == 60
    assert tab.errors == []
    tab.close()
