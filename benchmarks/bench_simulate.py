"""Benchmark of ``mapfeat simulate``: real-time factor with and without frames.

Runs one full simulated hour with ``--no-frames``, then a shortened drive (default 3
simulated minutes) without frames and with frames at 64x32 and 128x64, scales the times
to one simulated hour, and prints the
real-time factor (simulated seconds per wall second), the CPU time (less sensitive to
other load on a shared machine) and the peak memory. Writes
``benchmarks/results/simulate.json`` and ``simulate.md``.

Usage: ``.venv/bin/python benchmarks/bench_simulate.py [--minutes M]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import tempfile
import time
from pathlib import Path

from mapfeat.simulate import SimConfig, simulate

RESULTS = Path(__file__).resolve().parent / "results"


def _run(minutes: float, frames: bool, size: tuple[int, int]) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="bench_sim_"))
    cfg = SimConfig(
        seed=0,
        minutes=minutes,
        drives=1,
        frames=frames,
        image_width=size[0],
        image_height=size[1],
        truth_features=False,
        progress=False,
    )
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        simulate(tmp / "out", cfg)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        nbytes = sum(p.stat().st_size for p in (tmp / "out").rglob("*") if p.is_file())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    sim_s = minutes * 60
    return {
        "frames": frames,
        "image": f"{size[0]}x{size[1]}" if frames else None,
        "simulated_s": sim_s,
        "wall_s": round(wall, 3),
        "cpu_s": round(cpu, 3),
        "cpu_s_per_simulated_hour": round(cpu * 3600 / sim_s, 1),
        "realtime_factor": round(sim_s / wall, 1),
        "wall_s_per_simulated_hour": round(wall * 3600 / sim_s, 1),
        "output_bytes_per_hour": int(nbytes * 3600 / sim_s),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=3.0)
    args = ap.parse_args()
    rows = [
        _run(60.0, False, (128, 64)),  # a whole hour without frames is quick: not scaled
        _run(args.minutes, False, (128, 64)),
        _run(args.minutes, True, (64, 32)),
        _run(args.minutes, True, (128, 64)),
    ]
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    for r in rows:
        label = f"frames {r['image']}" if r["frames"] else f"no frames, {r['simulated_s']:.0f} s"
        print(
            f"{label:>16}: {r['simulated_s']:.0f} s simulated in {r['wall_s']:.2f} s wall, "
            f"real-time factor {r['realtime_factor']:.0f}x, "
            f"{r['wall_s_per_simulated_hour']:.0f} s wall ({r['cpu_s_per_simulated_hour']:.0f} s CPU) "
            "per simulated hour"
        )
    print(f"peak RSS {peak_mb:.0f} MB")
    meta = {
        "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "note": f"{os.cpu_count()} cores, possibly shared; load average at the end "
        f"{tuple(round(x, 2) for x in os.getloadavg())}: timings are noisy (upper bounds)",
        "peak_rss_mb": round(peak_mb, 1),
        "minutes_run": args.minutes,
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "simulate.json").write_text(
        json.dumps({"meta": meta, "runs": rows}, indent=2) + "\n"
    )
    lines = [
        "# simulate benchmark",
        "",
        f"`.venv/bin/python benchmarks/bench_simulate.py --minutes {args.minutes:g}`; one drive, "
        "truth features off, scaled to one simulated hour. " + meta["note"] + ".",
        "",
        "| run | real-time factor | wall s per simulated hour | CPU s per simulated hour "
        "| output MB per hour |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        label = (
            f"frames {r['image']}" if r["frames"] else f"no frames, {r['simulated_s']:.0f} s run"
        )
        lines.append(
            f"| {label} | {r['realtime_factor']:.0f}x | {r['wall_s_per_simulated_hour']:.0f} | "
            f"{r['cpu_s_per_simulated_hour']:.0f} | {r['output_bytes_per_hour'] / 1e6:.1f} |"
        )
    lines += ["", f"Peak RSS: {peak_mb:.0f} MB.", ""]
    (RESULTS / "simulate.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
