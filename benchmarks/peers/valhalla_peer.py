"""Valhalla Meili beside mapfeat: Kubička tracks converted to OSM, tiles built offline.

pyvalhalla (3.9.1) ships only cp312-abi3 wheels, so Valhalla runs in a Python 3.12
virtual environment of its own (made on first use under ``benchmarks/.peers/``), as a
worker process (``valhalla_worker.py``) that times each match with its own CPU clock.

Each Kubička arc becomes one OSM way (``highway=residential``, ``oneway=yes``; way id =
arc id + 1, node id = node index + 1), so a matched Valhalla edge names its arc.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
PEERS = HERE.parent / ".peers"
VALHALLA_VERSION = "3.9.1"
# Meili's options as the side-by-side comparison fixes them
OPTIONS = {"search_radius": 50, "gps_accuracy": 10, "use_timestamps": True}

__all__ = ["ValhallaPeer", "find_python312", "kubicka_to_pbf", "OPTIONS"]


def find_python312() -> str | None:
    """A Python 3.12 interpreter: ``$MAPFEAT_PY312``, ``python3.12`` on PATH, or pyenv's."""
    cands = [os.environ.get("MAPFEAT_PY312"), shutil.which("python3.12")]
    cands += sorted(glob.glob(os.path.expanduser("~/.pyenv/versions/3.12*/bin/python3.12")))
    for c in cands:
        if c and subprocess.run([c, "--version"], capture_output=True).returncode == 0:
            return c
    return None


def _venv() -> Path:
    py = PEERS / "valhalla-venv" / "bin" / "python"
    ok = py.exists() and (
        subprocess.run([str(py), "-c", "import valhalla"], capture_output=True).returncode == 0
    )
    if not ok:
        base = find_python312()
        if base is None:
            raise RuntimeError("Valhalla needs a Python 3.12 (set MAPFEAT_PY312)")
        subprocess.run([base, "-m", "venv", str(py.parents[1])], check=True)
        subprocess.run(
            [str(py), "-m", "pip", "install", "-q", f"pyvalhalla=={VALHALLA_VERSION}"],
            check=True,
        )
    return py


def kubicka_to_pbf(nodes: np.ndarray, arcs: np.ndarray, path: Path) -> None:
    """Write a Kubička graph as an OSM PBF: one one-way residential way per arc."""
    import osmium

    path.unlink(missing_ok=True)
    with osmium.SimpleWriter(str(path)) as w:
        for i, (lon, lat) in enumerate(nodes):
            w.add_node(osmium.osm.mutable.Node(id=i + 1, location=(float(lon), float(lat))))
        for a, (u, v) in enumerate(arcs):
            w.add_way(
                osmium.osm.mutable.Way(
                    id=a + 1,
                    nodes=[int(u) + 1, int(v) + 1],
                    tags={"highway": "residential", "oneway": "yes"},
                )
            )


class ValhallaPeer:
    """A running Valhalla worker."""

    def __init__(self) -> None:
        py = _venv()
        self.proc = subprocess.Popen(
            [str(py), str(HERE / "valhalla_worker.py")],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )

    def _ask(self, req: dict) -> dict:
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError("the Valhalla worker died")
        return json.loads(line)

    def build(self, nodes: np.ndarray, arcs: np.ndarray, tile_dir: Path) -> None:
        """Build tiles for one graph into ``tile_dir`` (reused when already there)."""
        if (tile_dir / "done").exists():
            return
        shutil.rmtree(tile_dir, ignore_errors=True)
        tile_dir.mkdir(parents=True)
        pbf = tile_dir / "graph.osm.pbf"
        kubicka_to_pbf(nodes, arcs, pbf)
        ans = self._ask({"cmd": "build", "pbf": str(pbf), "dir": str(tile_dir)})
        if not ans["ok"]:
            raise RuntimeError(f"valhalla_build_tiles failed: {ans['error']}")
        (tile_dir / "done").write_text("")

    def match(self, tile_dir: Path, lat, lon, t) -> tuple[list[int], float, str | None]:
        """Matched arc ids in order, the call's CPU seconds, and Valhalla's error if any."""
        shape = [[float(a), float(b), float(c)] for a, b, c in zip(lat, lon, t, strict=True)]
        ans = self._ask({"cmd": "match", "dir": str(tile_dir), "shape": shape, "options": OPTIONS})
        if not ans["ok"]:
            return [], ans["cpu_s"], ans["error"]
        arcs = [w - 1 for w in ans["ways"] if w is not None]
        return arcs, ans["cpu_s"], None

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


if __name__ == "__main__":  # a smoke run on one track
    sys.path.insert(0, str(HERE.parents[1]))
    from mapfeat.match.kubicka import read_kubicka, route_correct

    track = read_kubicka(sys.argv[1])
    peer = ValhallaPeer()
    tiles = PEERS / "tiles" / track.name
    peer.build(track.nodes, track.arcs, tiles)
    tr = track.trace
    t = (tr["ts"] - tr["ts"].iloc[0]).dt.total_seconds().to_numpy()
    arcs, cpu, err = peer.match(tiles, tr["lat"], tr["lon"], t)
    print(track.name, len(tr), "fixes", f"{cpu:.3f} s", err, route_correct(track, arcs))
    peer.close()
