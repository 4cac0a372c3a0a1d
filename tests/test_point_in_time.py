"""Point-in-time correctness: a feature row at t depends on the logs up to t only.

For random cut times c on simulated drives, the drive is cut at c (GPS and CAN samples
after c dropped; the simulated drives have no camera frames, and frames never reach the
map features) and the route ahead, which stands for the planned route, is known up to
the car's position at c (the drive's route cut at the edge the car is on at c). The rows
at ``t <= c`` from the cut drive must then equal those from the whole drive, for every
row whose 250 m look-ahead ends before the car's position at c (rows run from the first
fix to the last one, so up to the cut drive's last fix). The causal extraction
(the default) passes; the offline extraction (hindsight smoothing, the whole trace
matched at once) must fail on most rows, which shows the test can see a leak.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from mapfeat.extract import ExtractConfig, extract_drive
from mapfeat.extract.causal import causal_matched

CUTS = 4  # random cut times per drive
GEOMETRY = {"free_flow": "geometry"}  # no fleet in a single-drive test


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    """Two simulated 4-minute drives: graph, gps, can and the whole drive's route."""
    from mapfeat.graph import build_graph
    from mapfeat.io import read_can, read_gps
    from mapfeat.match import match_trace
    from mapfeat.simulate import SimConfig, simulate

    out = simulate(
        tmp_path_factory.mktemp("pit") / "sim",
        SimConfig(seed=21, minutes=4, drives=2, frames=False, progress=False),
    )
    g = build_graph(out / "town.osm")
    res = []
    for d in sorted((out / "drives").iterdir()):
        gps = read_gps(d / "gps.csv").df
        can = read_can(d / "can.csv").df
        route = match_trace(g, gps, can=can).route
        res.append((d.name, gps, can, route))
    return g, res


def _cut_route(g, route: pd.DataFrame, seg: int, s_c: float) -> pd.DataFrame:
    """The route known at the cut: earlier segments whole, the car's segment up to the
    end of the edge it is on at ``s_c``."""
    r = route.sort_values(["segment", "seq"], kind="stable")
    cur = r[r["segment"] == seg]
    lens = np.asarray(g.edge_len_xy)[g.edge_index(cur["edge_id"].to_numpy(np.int64))]
    start = np.concatenate([[0.0], np.cumsum(lens)])
    n = int(np.searchsorted(start, s_c, side="right"))  # edges up to the one holding s_c
    return pd.concat([r[r["segment"] < seg], cur.iloc[: max(n, 1)]], ignore_index=True)


def _rows_before(f: pd.DataFrame, c: pd.Timestamp, seg: int, s_c: float, lookahead: float):
    """Rows at t <= c whose look-ahead ends before the car's position at c."""
    keep = (f["ts"] <= c) & ((f["segment"] < seg) | (f["s_m"] + lookahead <= s_c))
    return f[keep].reset_index(drop=True)


def _null(v) -> bool:
    return v is None or v is pd.NA


def _equal_rows(a: pd.DataFrame, b: pd.DataFrame) -> np.ndarray:
    """Per row, whether every column is identical (NaN equals NaN, lists compared)."""
    same = np.ones(len(a), bool)
    for col in a.columns:
        x, y = a[col], b[col]
        if col == "other_roads_heading_deg":
            same &= np.array(
                [
                    (_null(p) and _null(q))
                    or (not _null(p) and not _null(q) and list(p) == list(q))
                    for p, q in zip(x, y, strict=True)
                ],
                dtype=bool,
            )
        elif x.dtype.kind == "f":
            xv, yv = x.to_numpy(), y.to_numpy()
            same &= (xv == yv) | (np.isnan(xv) & np.isnan(yv))
        else:
            same &= (x.to_numpy() == y.to_numpy()).astype(bool)
    return same


def _compare(g, drive, mode: str, rng) -> tuple[int, int, int]:
    """Over random cuts: (rows compared, rows identical, rows missing in one of them)."""
    from mapfeat.match import match_trace

    _, gps, can, route = drive
    cfg = ExtractConfig(mode=mode, **GEOMETRY)
    matched = causal_matched(g, gps) if mode == "causal" else match_trace(g, gps, can=can).matched
    whole = extract_drive(g, matched, route, can, cfg)
    gts = pd.to_datetime(gps["ts"], utc=True)
    cts = pd.to_datetime(can["ts"], utc=True)
    n_cmp = n_same = n_missing = 0
    lo, hi = gts.iloc[len(gts) // 4], gts.iloc[-1]
    for _ in range(CUTS):
        c = lo + (hi - lo) * float(rng.uniform())
        at_c = whole[whole["ts"] <= c].iloc[-1]
        seg, s_c = int(at_c["segment"]), float(at_c["s_m"])
        gps_c = gps[gts <= c].reset_index(drop=True)
        can_c = can[cts <= c].reset_index(drop=True)
        route_c = _cut_route(g, route, seg, s_c)
        if mode == "causal":
            m_c = causal_matched(g, gps_c)
        else:
            m_c = match_trace(g, gps_c, can=can_c).matched
        cut = extract_drive(g, m_c, route_c, can_c, cfg)
        # rows run from the first fix to the last one: compare up to the cut's last fix
        c_rows = min(c, pd.to_datetime(gps_c["ts"], utc=True).max())
        a = _rows_before(whole, c_rows, seg, s_c, cfg.lookahead_m)
        b = _rows_before(cut, c_rows, seg, s_c, cfg.lookahead_m)
        both = a.merge(b[["ts"]], on="ts")
        n_missing += len(a) + len(b) - 2 * len(both)
        a = a.set_index("ts").loc[both["ts"]].reset_index()
        b = b.set_index("ts").loc[both["ts"]].reset_index()
        n_cmp += len(both)
        n_same += int(_equal_rows(a, b).sum())
    return n_cmp, n_same, n_missing


def test_causal_rows_do_not_change_when_the_drive_is_cut(drives):
    g, ds = drives
    rng = np.random.default_rng(7)
    for d in ds:
        n_cmp, n_same, n_missing = _compare(g, d, "causal", rng)
        assert n_cmp > 1000, d[0]
        assert n_missing == 0, (d[0], n_missing)
        assert n_same == n_cmp, (d[0], n_cmp - n_same)


def test_offline_rows_change_when_the_drive_is_cut(drives):
    # the same check on the offline extraction: hindsight reaches most rows
    g, ds = drives
    rng = np.random.default_rng(7)
    n_cmp = n_same = 0
    for d in ds:
        c, s, _ = _compare(g, d, "offline", rng)
        n_cmp, n_same = n_cmp + c, n_same + s
    assert n_cmp > 1000
    assert n_same < 0.5 * n_cmp, f"offline: {n_same} of {n_cmp} rows unchanged"
