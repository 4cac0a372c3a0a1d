"""Benchmark of ``mapfeat view``: a one-hour drive's page, its size and its load time.

    .venv/bin/python benchmarks/bench_view.py [--minutes 60] [--gps-hz 1] [--repeat 5]
                                              [--work DIR] [--no-write]

Simulates one drive of ``--minutes`` (town, GPS, CAN at 10 Hz, camera frames at 10 Hz),
runs graph → ingest → match → extract through the CLI, writes the viewer, then opens the
drive page in headless Chromium (``/usr/bin/chromium`` through playwright) ``--repeat``
times, each in a fresh browser, and reports the time from navigation to the page's
``data-ready`` mark (every figure drawn, the cursor set), the split of that time, the
time one cursor move takes, and the page size. ``--work DIR`` keeps the simulated store
there and reuses it on the next run. Writes ``benchmarks/results/view.md`` and
``view.json`` unless ``--no-write``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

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


def _cli(*argv: str) -> None:
    exe = Path(sys.executable).with_name("mapfeat")
    subprocess.run([str(exe), *argv], check=True, stderr=subprocess.DEVNULL)


def build_store(work: Path, minutes: float, gps_hz: float) -> tuple[Path, Path, float]:
    """Simulate one drive and run it through the pipeline (reused when present)."""
    store, graph = work / "store", work / "graph"
    stamp = work / "pipeline.json"
    want = {"minutes": minutes, "gps_hz": gps_hz}
    if stamp.is_file() and json.loads(stamp.read_text()).get("params") == want:
        from mapfeat.store import Store

        if "drive_000" not in Store(store).drive_ids("features"):  # a newer features version
            _cli("match", "--graph", str(graph), "--store", str(store))
            _cli("extract", "--graph", str(graph), "--store", str(store))
        return store, graph, json.loads(stamp.read_text())["seconds"]
    t = time.perf_counter()
    sim = work / "sim"
    _cli("simulate", "--out", str(sim), "--minutes", str(minutes), "--seed", "5",
         "--gps-hz", str(gps_hz), "--drives", "1", "--no-truth-features", "--quiet")  # fmt: skip
    _cli("graph", "--osm", str(sim / "town.osm"), "--out", str(graph))
    _cli("ingest", "--src", str(sim), "--store", str(store))
    _cli("match", "--graph", str(graph), "--store", str(store))
    _cli("extract", "--graph", str(graph), "--store", str(store))
    secs = time.perf_counter() - t
    stamp.write_text(json.dumps({"params": want, "seconds": secs}))
    return store, graph, secs


def _tree_cpu_s(root_pid: int) -> float:
    """CPU seconds (user + system) used so far by ``root_pid`` and its descendants."""
    kids: dict[int, list[int]] = {}
    stats: dict[int, list[str]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            st = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        stats[int(d.name)] = st
        kids.setdefault(int(st[1]), []).append(int(d.name))
    tick = os.sysconf("SC_CLK_TCK")
    total, todo = 0.0, [root_pid]
    while todo:
        pid = todo.pop()
        if pid in stats:
            total += (int(stats[pid][11]) + int(stats[pid][12])) / tick
        todo.extend(kids.get(pid, []))
    return total


def _browser_pid(profile_hint: str = "playwright") -> int | None:
    """Pid of the newest Chromium browser process started by this process's playwright."""
    best = None
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        # /usr/bin/chromium is a wrapper script that execs /usr/lib/chromium/chromium
        if cmd and cmd[0].endswith(b"/chromium") and not any(a.startswith(b"--type=") for a in cmd):
            if any(profile_hint.encode() in a for a in cmd) and _descends(int(d.name), os.getpid()):
                best = max(best or 0, int(d.name))
    return best


def _descends(pid: int, ancestor: int) -> bool:
    while pid > 1:
        try:
            pid = int((Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except OSError:
            return False
        if pid == ancestor:
            return True
    return False


def load_times(page: Path, repeat: int) -> list[dict]:
    """Open ``page`` ``repeat`` times, each in a fresh browser; timings in ms."""
    from playwright.sync_api import sync_playwright

    out = []
    with sync_playwright() as p:
        for _ in range(repeat):
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            tab = browser.new_page(viewport={"width": 1400, "height": 1000})
            errors: list[str] = []
            tab.on("console", lambda m, e=errors: e.append(m.text) if m.type == "error" else None)
            tab.on("pageerror", lambda exc, e=errors: e.append(str(exc)))
            cdp = tab.context.new_cdp_session(tab)
            cdp.send("Performance.enable")
            bpid = _browser_pid()
            cpu0 = _tree_cpu_s(bpid) if bpid else float("nan")
            t = time.perf_counter()
            tab.goto(page.as_uri())
            tab.wait_for_selector("body[data-ready='1']", timeout=60_000)
            wall = (time.perf_counter() - t) * 1000.0
            # CPU time of the whole browser (all its processes) for the load: unlike
            # the wall time, it does not grow when other work shares the machine's cores
            cpu_ms = ((_tree_cpu_s(bpid) if bpid else float("nan")) - cpu0) * 1000.0
            timing = tab.evaluate("window.mapfeatView.timing")
            # main-thread busy time of the renderer: far less sensitive to other load
            metrics = {m["name"]: m["value"] for m in cdp.send("Performance.getMetrics")["metrics"]}
            busy = {"busy_ms": metrics["TaskDuration"] * 1000.0,
                    "script_busy_ms": metrics["ScriptDuration"] * 1000.0}  # fmt: skip
            move = tab.evaluate(
                """() => { const v = window.mapfeatView, P = v.page, n = 20;
                       if (!v.setCursor) return null;
                       const t0 = performance.now();
                       for (let i = 1; i <= n; i++) v.setCursor(P.t_min + (P.t_max - P.t_min) * i / (n + 1));
                       return (performance.now() - t0) / n; }"""
            )
            browser.close()
            out.append(
                {"wall_ms": wall, "cpu_ms": cpu_ms, **timing, **busy, "cursor_move_ms": move, "errors": errors}
            )  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--gps-hz", type=float, default=1.0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--work", type=Path, default=None, help="keep (and reuse) the store here")
    ap.add_argument("--no-write", action="store_true", help="do not write benchmarks/results")
    a = ap.parse_args(argv)
    if not Path(CHROMIUM).exists():
        print(f"bench_view: {CHROMIUM} not found (apt-get install chromium)", file=sys.stderr)
        return 2
    from mapfeat.view import write_view

    tmp = None
    if a.work is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_view_")
        a.work = Path(tmp.name)
    a.work.mkdir(parents=True, exist_ok=True)
    store, graph, pipe_s = build_store(a.work, a.minutes, a.gps_hz)
    t = time.perf_counter()
    res = write_view(store, graph, a.work / "view", progress=False)
    write_s = time.perf_counter() - t
    ((drive, page),) = res.pages.items()
    size = os.path.getsize(page)
    # the floor: a page that loads plotly.js and draws nothing; and the same drive page and
    # floor with plotly's full bundle (what the pages used before the basic bundle)
    from plotly.offline import get_plotlyjs

    (a.work / "plotly-full.min.js").write_text(get_plotlyjs(), encoding="utf-8")
    floor, floor_full = a.work / "plotly_only.html", a.work / "plotly_full_only.html"
    for f, src in ((floor, f"view/{res.plotly_js.name}"), (floor_full, "plotly-full.min.js")):
        f.write_text(
            f'<!doctype html><html><head><script src="{src}"></script></head>'
            "<body><p>plotly.js only</p><script>window.mapfeatView = {timing: "
            '{script: performance.now()}}; document.body.dataset.ready = "1";</script>'
            "</body></html>"
        )
    page_full = a.work / "view_full" / "drives" / page.name
    page_full.parent.mkdir(parents=True, exist_ok=True)
    text = page.read_text(encoding="utf-8")
    page_full.write_text(
        text.replace(f'src="../{res.plotly_js.name}"', 'src="../../plotly-full.min.js"', 1),
        encoding="utf-8",
    )
    runs, floor_runs, full_runs, floor_full_runs = [], [], [], []
    for _ in range(a.repeat):  # interleaved, so all see the same machine load
        runs += load_times(page, 1)
        floor_runs += load_times(floor, 1)
        full_runs += load_times(page_full, 1)
        floor_full_runs += load_times(floor_full, 1)
    walls = [r["wall_ms"] for r in runs]
    med = {
        k: statistics.median(r[k] for r in runs)
        for k in (
            "cpu_ms",
            "script",
            "decoded",
            "map",
            "time",
            "ready",
            "busy_ms",
            "script_busy_ms",
            "cursor_move_ms",
        )
    }
    from mapfeat.store import Store

    st = Store(store)
    counts = {t: len(st.read(t, drive, columns=["ts"] if t != "route" else ["seq"]))
              for t in ("gps", "can", "features", "frames", "route")}  # fmt: skip
    result = {
        "minutes": a.minutes,
        "gps_hz": a.gps_hz,
        "rows": counts,
        "frames_shown": len(load_frames_meta(page)),
        "page_bytes": size,
        "plotly_js_bytes": res.plotly_js.stat().st_size,
        "write_view_s": round(write_s, 2),
        "pipeline_s": None if pipe_s is None else round(pipe_s, 1),
        "load_wall_ms": [round(w) for w in walls],
        "load_median_ms": round(statistics.median(walls)),
        "median_split_ms": {k: round(v, 1) for k, v in med.items()},
        "plotly_only_wall_ms": [round(r["wall_ms"]) for r in floor_runs],
        "plotly_only_cpu_ms": [round(r["cpu_ms"]) for r in floor_runs],
        "page_cpu_ms": [round(r["cpu_ms"]) for r in runs],
        "plotly_js": res.plotly_js.name,
        "full_bundle_page_wall_ms": [round(r["wall_ms"]) for r in full_runs],
        "full_bundle_page_cpu_ms": [round(r["cpu_ms"]) for r in full_runs],
        "full_bundle_only_wall_ms": [round(r["wall_ms"]) for r in floor_full_runs],
        "full_bundle_only_cpu_ms": [round(r["cpu_ms"]) for r in floor_full_runs],
        "full_bundle_js_bytes": len(get_plotlyjs().encode("utf-8")),
        "console_errors": sorted({e for r in runs for e in r["errors"]}),
        "machine": f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}",
    }
    print(json.dumps(result, indent=2))
    print(
        f"bench_view: {a.minutes:g} min drive: page {size / 1e6:.2f} MB "
        f"(+ {result['plotly_js_bytes'] / 1e6:.1f} MB plotly.js shared); load "
        f"median {result['load_median_ms']} ms over {a.repeat} fresh browsers "
        f"({min(walls):.0f}-{max(walls):.0f} ms; plotly.js alone median "
        f"{statistics.median(result['plotly_only_wall_ms'])} ms); browser CPU median "
        f"{med['cpu_ms']:.0f} ms (plotly.js alone "
        f"{statistics.median(result['plotly_only_cpu_ms'])} ms); cursor move "
        f"{med['cursor_move_ms']:.1f} ms; {result['machine']}"
    )
    if not a.no_write:
        out = ROOT / "benchmarks" / "results"
        (out / "view.json").write_text(json.dumps(result, indent=2) + "\n")
        (out / "view.md").write_text(_report(result, a))
    if tmp is not None:
        tmp.cleanup()
    return 0


def _report(r: dict, a: argparse.Namespace) -> str:
    """benchmarks/results/view.md from one run's result."""
    sp = r["median_split_ms"]
    med = statistics.median
    rows = r["rows"]
    walls = ", ".join(f"{w:,}" for w in r["load_wall_ms"])
    floor = ", ".join(f"{w:,}" for w in r["plotly_only_wall_ms"])
    full = ", ".join(f"{w:,}" for w in r["full_bundle_page_wall_ms"])
    floor_full = ", ".join(f"{w:,}" for w in r["full_bundle_only_wall_ms"])
    return f"""# view benchmark

`.venv/bin/python benchmarks/bench_view.py --minutes {a.minutes:g} --gps-hz {a.gps_hz:g} \
--repeat {a.repeat}` (headless Chromium `/usr/bin/chromium` through playwright, a fresh
browser for every load, viewport 1400 x 1000; the drive page and a page that only loads
plotly.js, interleaved).

Noisy: {r["machine"]} at the end; the machine is shared and its load changes the wall
times by 2-3x from one run to the next. The CPU time (user + system of every browser
process, from navigation to the page's ready mark) moves less with the load.

Drive: one simulated drive of {a.minutes:g} min through simulate, graph, ingest, match,
extract: {rows["gps"]:,} GPS fixes, {rows["can"]:,} CAN samples, {rows["features"]:,}
feature steps, {rows["frames"]:,} frames in the store ({r["frames_shown"]} on the page),
{rows["route"]} route edges.

| what | figure |
|---|---|
| drive page | {r["page_bytes"] / 1e6:.2f} MB (+ {r["plotly_js_bytes"] / 1e6:.1f} MB plotly.js, shared by all pages) |
| `write_view` for the drive (read, lay out, encode, write) | {r["write_view_s"]:.1f} s |
| load to ready, wall, median (all runs) | {r["load_median_ms"]:,} ms ({walls}) |
| the plotly.js-only page, wall, median (all runs) | {med(r["plotly_only_wall_ms"]):,.0f} ms ({floor}) |
| browser CPU for the load, median | {sp["cpu_ms"]:,.0f} ms (plotly.js-only page: {med(r["plotly_only_cpu_ms"]):,.0f} ms) |
| wall time split (median, ms from navigation): plotly.js loaded and page parsed / data decoded / map drawn / time panels drawn / ready | {sp["script"]:,.0f} / {sp["decoded"]:,.0f} / {sp["map"]:,.0f} / {sp["time"]:,.0f} / {sp["ready"]:,.0f} |
| one cursor move (read-out, car, cursor line, frame) | {sp["cursor_move_ms"]:.1f} ms |
| console errors | {len(r["console_errors"])} |

The pages use plotly.js's basic bundle (`{r["plotly_js"]}`, {r["plotly_js_bytes"] / 1e6:.1f} MB: scatter,
bar, pie and the core). The same page and floor with plotly's full bundle
({r["full_bundle_js_bytes"] / 1e6:.1f} MB), interleaved with the runs above:

| what | wall, median (all runs) | browser CPU, median |
|---|---|---|
| drive page, basic bundle | {r["load_median_ms"]:,} ms ({walls}) | {med(r["page_cpu_ms"]):,.0f} ms |
| drive page, full bundle | {med(r["full_bundle_page_wall_ms"]):,.0f} ms ({full}) | {med(r["full_bundle_page_cpu_ms"]):,.0f} ms |
| plotly.js only, basic bundle | {med(r["plotly_only_wall_ms"]):,.0f} ms ({floor}) | {med(r["plotly_only_cpu_ms"]):,.0f} ms |
| plotly.js only, full bundle | {med(r["full_bundle_only_wall_ms"]):,.0f} ms ({floor_full}) | {med(r["full_bundle_only_cpu_ms"]):,.0f} ms |
"""


def load_frames_meta(page: Path) -> list:
    text = page.read_text(encoding="utf-8")
    start = text.index('id="mapfeat-data">') + len('id="mapfeat-data">')
    end = text.index("</script>", start)
    return json.loads(text[start:end].replace("<\\/", "</"))["frame_t"]


if __name__ == "__main__":
    sys.exit(main())
