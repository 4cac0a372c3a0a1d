"""mapfeat's matcher beside Valhalla Meili on the Kubička tracks, in one run.

Both engines match the same 1 Hz traces on the same graph (each Kubička arc one OSM way
for Valhalla, one edge for mapfeat). Only the matching call is timed, in CPU seconds of
the process that does it (``time.process_time``); graph loading and tile building are
not. Each track is matched once by each engine untimed (warm-up: caches, tiles, compiled
loops), then the engines alternate per track for ``--rounds`` rounds, so drifts of the
machine's speed fall on both. Accuracy is Newson & Krumm's route mismatch fraction on the
dataset's arc ids (``mapfeat.match.kubicka.route_correct``).

Valhalla runs in a Python 3.12 virtual environment of its own (see
``benchmarks/peers/valhalla_peer.py``). Writes ``benchmarks/results/peers.{md,json}``.

    .venv/bin/python benchmarks/bench_peers.py [--tracks N] [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks" / "peers"))
KUB = Path(os.environ.get("MAPFEAT_KUBICKA", ROOT.parent / "shared" / "data" / "kubicka2015-dev"))
OUT = ROOT / "benchmarks" / "results"

from valhalla_peer import OPTIONS, PEERS, ValhallaPeer  # noqa: E402

from mapfeat.graph.kubicka import kubicka_to_graph  # noqa: E402
from mapfeat.match import MatchConfig, Matcher  # noqa: E402
from mapfeat.match.kubicka import read_kubicka, route_correct  # noqa: E402


def _seconds(trace: pd.DataFrame) -> np.ndarray:
    ts = trace["ts"].astype("int64").to_numpy() / 1e6
    return ts - ts[0]


def _mapfeat(matcher: Matcher, trace: pd.DataFrame) -> tuple[np.ndarray, float]:
    c0 = time.process_time()
    res = matcher.match(trace)
    return res.route["edge_id"].to_numpy(), time.process_time() - c0


def run(names: list[str], rounds: int) -> pd.DataFrame:
    peer = ValhallaPeer()
    rows = []
    try:
        for name in names:
            track = read_kubicka(KUB / name)
            tiles = PEERS / "tiles" / name
            peer.build(track.nodes, track.arcs, tiles)
            matcher = Matcher(kubicka_to_graph(KUB / name), MatchConfig())
            tr = track.trace
            lat, lon, t = tr["lat"].to_numpy(), tr["lon"].to_numpy(), _seconds(tr)
            ours, _ = _mapfeat(matcher, tr)  # warm-up, untimed
            theirs, _, err = peer.match(tiles, lat, lon, t)
            cpu_o = cpu_v = 0.0
            for _ in range(rounds):
                cpu_o += _mapfeat(matcher, tr)[1]
                cpu_v += peer.match(tiles, lat, lon, t)[1]
            row = {
                "track": name,
                "fixes": len(tr),
                "mapfeat_correct": route_correct(track, ours),
                "valhalla_correct": route_correct(track, theirs) if not err else 0.0,
                "mapfeat_cpu_s": cpu_o / rounds,
                "valhalla_cpu_s": cpu_v / rounds,
                "valhalla_error": err,
            }
            rows.append(row)
            print(
                f"  {name}: {row['fixes']:5d} fixes  correct mapfeat {row['mapfeat_correct']:.4f}"
                f" valhalla {row['valhalla_correct']:.4f}  pts/CPU-s mapfeat "
                f"{row['fixes'] / row['mapfeat_cpu_s']:,.0f} valhalla "
                f"{row['fixes'] / row['valhalla_cpu_s']:,.0f}" + (f"  ({err})" if err else ""),
                file=sys.stderr,
                flush=True,
            )
    finally:
        peer.close()
    return pd.DataFrame(rows)


def summary(df: pd.DataFrame, rounds: int) -> dict:
    fixes = int(df["fixes"].sum())
    ours = fixes / df["mapfeat_cpu_s"].sum()
    theirs = fixes / df["valhalla_cpu_s"].sum()
    return {
        "tracks": len(df),
        "fixes": fixes,
        "rounds": rounds,
        "valhalla_options": OPTIONS,
        "mapfeat_points_per_cpu_s": ours,
        "valhalla_points_per_cpu_s": theirs,
        "speed_ratio": ours / theirs,
        "mapfeat_mean_correct": float(df["mapfeat_correct"].mean()),
        "valhalla_mean_correct": float(df["valhalla_correct"].mean()),
        "valhalla_failed_tracks": int(df["valhalla_error"].notna().sum()),
    }


def markdown(s: dict, df: pd.DataFrame) -> str:
    lines = [
        "# mapfeat beside Valhalla Meili (Kubička tracks, 1 Hz)",
        "",
        "`.venv/bin/python benchmarks/bench_peers.py` — one run, both engines on the same",
        f"traces and graph, matching only (CPU seconds), warm-up excluded, {s['rounds']} "
        "rounds alternating per track. Valhalla: pyvalhalla 3.9.1 `Actor.trace_attributes`, "
        f"`shape_match=map_snap`, options `{json.dumps(s['valhalla_options'])}`.",
        "",
        "| engine | points per CPU-second | mean correct fraction |",
        "|---|---|---|",
        f"| mapfeat | {s['mapfeat_points_per_cpu_s']:,.0f} | {s['mapfeat_mean_correct']:.4f} |",
        f"| Valhalla Meili | {s['valhalla_points_per_cpu_s']:,.0f} | "
        f"{s['valhalla_mean_correct']:.4f} |",
        "",
        f"Speed ratio mapfeat / Valhalla: **{s['speed_ratio']:.2f}×** over {s['tracks']} tracks, "
        f"{s['fixes']:,} fixes. Tracks Valhalla could not match at all: "
        f"{s['valhalla_failed_tracks']} (scored 0).",
        "",
        "| track | fixes | mapfeat correct | Valhalla correct | mapfeat pts/CPU-s | "
        "Valhalla pts/CPU-s |",
        "|---|---|---|---|---|---|",
    ]
    for r in df.itertuples():
        lines.append(
            f"| {r.track} | {r.fixes} | {r.mapfeat_correct:.4f} | {r.valhalla_correct:.4f} | "
            f"{r.fixes / r.mapfeat_cpu_s:,.0f} | {r.fixes / r.valhalla_cpu_s:,.0f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=0, help="first N tracks only (0: all)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--no-write", action="store_true", help="print only")
    args = ap.parse_args(argv)
    if not KUB.is_dir():
        print(f"bench_peers: the Kubička tracks are not at {KUB}", file=sys.stderr)
        return 2
    names = sorted(p.name for p in KUB.iterdir() if p.is_dir())
    names = names[: args.tracks] if args.tracks else names
    df = run(names, args.rounds)
    s = summary(df, args.rounds)
    text = markdown(s, df)
    print(text)
    if not args.no_write:
        OUT.mkdir(exist_ok=True)
        (OUT / "peers.md").write_text(text)
        payload = {"summary": s, "tracks": df.to_dict(orient="records")}
        (OUT / "peers.json").write_text(json.dumps(payload, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
