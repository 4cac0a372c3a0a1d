"""Valhalla Meili as a peer matcher, served over stdin/stdout (one JSON object a line).

Runs in its own interpreter (pyvalhalla ships cp312 wheels only), started by
``benchmarks/peers/valhalla_peer.py``; it imports nothing from mapfeat. Commands:

- ``{"cmd": "build", "pbf": P, "dir": D}``: build routing tiles for the OSM file P into D.
- ``{"cmd": "match", "dir": D, "shape": [[lat, lon, t], ...], "options": {...}}``: match a
  trace with ``Actor.trace_attributes`` on D's tiles; answers the OSM way id of every
  matched edge in order, the index of the edge each fix snapped to, and the CPU seconds
  of the call alone (``time.process_time``).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import valhalla

_ACTORS: dict[str, valhalla.Actor] = {}


def _config(tile_dir: Path) -> dict:
    cfg = valhalla.get_config(tile_extract="", tile_dir=tile_dir)
    # a trace as long as a Kubička track (hours, thousands of fixes) must be accepted
    cfg["service_limits"]["trace"]["max_shape"] = 1_000_000
    cfg["service_limits"]["trace"]["max_distance"] = 1e9
    cfg["service_limits"]["trace"]["max_gps_accuracy"] = 1000.0
    cfg["service_limits"]["trace"]["max_search_radius"] = 1000.0
    return cfg


def build(pbf: str, tile_dir: str) -> dict:
    d = Path(tile_dir)
    d.mkdir(parents=True, exist_ok=True)
    cfg_path = d / "valhalla.json"
    cfg_path.write_text(json.dumps(_config(d)))
    exe = Path(valhalla.PYVALHALLA_DIR) / "bin" / "valhalla_build_tiles"
    run = subprocess.run([str(exe), "-c", str(cfg_path), pbf], capture_output=True, text=True)
    if run.returncode != 0:
        return {"ok": False, "error": run.stderr[-2000:]}
    return {"ok": True}


def match(tile_dir: str, shape: list, options: dict) -> dict:
    actor = _ACTORS.get(tile_dir)
    if actor is None:
        actor = _ACTORS[tile_dir] = valhalla.Actor(_config(Path(tile_dir)))
    req = {
        "shape": [{"lat": p[0], "lon": p[1], "time": p[2]} for p in shape],
        "costing": "auto",
        "shape_match": "map_snap",
        "filters": {
            "attributes": ["edge.way_id", "matched.edge_index", "matched.type"],
            "action": "include",
        },
        **options,
    }
    body = json.dumps(req)
    t0 = time.process_time()
    try:
        out = actor.trace_attributes(body)
    except Exception as exc:  # Valhalla raises on a trace it cannot match at all
        return {"ok": False, "error": str(exc)[:500], "cpu_s": time.process_time() - t0}
    cpu = time.process_time() - t0
    res = json.loads(out) if isinstance(out, str) else out
    edges = [e.get("way_id") for e in res.get("edges", [])]
    snapped = [p.get("edge_index") for p in res.get("matched_points", [])]
    return {"ok": True, "ways": edges, "snapped": snapped, "cpu_s": cpu}


def main() -> None:
    for line in sys.stdin:
        req = json.loads(line)
        if req["cmd"] == "build":
            ans = build(req["pbf"], req["dir"])
        elif req["cmd"] == "match":
            ans = match(req["dir"], req["shape"], req.get("options", {}))
        else:
            ans = {"ok": False, "error": f"unknown command {req['cmd']!r}"}
        sys.stdout.write(json.dumps(ans) + "\n")
        sys.stdout.flush()


if __name__ == "__main__":
    main()
