"""Tests of the online (fixed-lag) matcher, mapfeat.match.online: hand-built graphs with
known answers, the prefix property at lag 0, the lag bound, bounded buffers over a long
drive, breaks, and agreement with the offline matcher on a simulated drive."""

from __future__ import annotations

import math
import os

import numpy as np
import pandas as pd
import pytest
import shapely

from mapfeat.errors import InputError
from mapfeat.graph import RoadGraph
from mapfeat.match import MatchConfig, Matcher, OnlineMatcher, match_stream, match_trace
from mapfeat.match.config import MATCHED_COLUMNS

LON0, LAT0 = 8.5, 47.4
R = 6371008.8
T0 = 1_700_000_000.0  # epoch seconds of the first fix


def lonlat(x, y):
    """Local metres (east, north) around (LON0, LAT0) to lon/lat degrees."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    lon = LON0 + np.degrees(x / (R * math.cos(math.radians(LAT0))))
    lat = LAT0 + np.degrees(y / R)
    return lon, lat


def make_graph(roads):
    """Graph from ``(edge_id, u, v, [(x, y), ...], oneway)`` rows in local metres."""
    rows = []
    for eid, u, v, pts, oneway in roads:
        lon, lat = lonlat([p[0] for p in pts], [p[1] for p in pts])
        rows.append(
            {
                "edge_id": eid,
                "u": u,
                "v": v,
                "geometry": shapely.LineString(np.column_stack([lon, lat])),
                "oneway": oneway,
                "highway": "residential",
            }
        )
    return RoadGraph.from_tables(pd.DataFrame(rows))


def make_trace(x, y, dt=1.0, t=None):
    lon, lat = lonlat(x, y)
    t = np.arange(len(lon)) * dt if t is None else np.asarray(t, dtype=float)
    ts = pd.to_datetime(np.round((T0 + t) * 1e6).astype(np.int64), unit="us", utc=True)
    return pd.DataFrame({"ts": ts, "lat": lat, "lon": lon})


def edge_of(graph, u, v):
    nid = graph.node_id
    m = (nid[graph.edge_u] == u) & (nid[graph.edge_v] == v)
    (i,) = np.flatnonzero(m)
    return int(graph.edge_id[i])


def run(om: OnlineMatcher, trace: pd.DataFrame):
    """Push a trace; returns the records and, per record, the push that emitted it
    (-1: flush)."""
    recs, at = [], []
    for k, r in enumerate(trace.itertuples()):
        out = om.push(r.ts, r.lat, r.lon)
        recs += out
        at += [k] * len(out)
    out = om.flush()
    return recs + out, at + [-1] * len(out)


def same(a, b) -> bool:
    """Records equal field by field, NaN equal to NaN."""

    def key(r):
        return tuple(
            ("nan",) if isinstance(v, float) and math.isnan(v) else v for v in vars(r).values()
        )

    return [key(r) for r in a] == [key(r) for r in b]


CFG = MatchConfig(sigma_z=4.0)


# --------------------------------------------------------------------------- known answers
@pytest.fixture(scope="module")
def parallel():
    # road A at y=0 and road B at y=30, joined only at their west and east ends
    return make_graph(
        [
            (0, 0, 1, [(0, 0), (1000, 0)], False),
            (1, 2, 3, [(0, 30), (1000, 30)], False),
            (2, 0, 2, [(0, 0), (0, 30)], False),
            (3, 1, 3, [(1000, 0), (1000, 30)], False),
        ]
    )


@pytest.mark.parametrize("lag", [0.0, 2.0, 10.0])
def test_parallel_road_at_every_lag(parallel, lag):
    rng = np.random.default_rng(3)
    x = np.arange(100, 900, 12.0)
    y = 4.0 + rng.normal(0, 2.0, len(x))  # nearer A, with noise
    m = match_stream(parallel, make_trace(x, y), CFG, lag_s=lag)
    a_east = edge_of(parallel, 0, 1)
    assert (m["edge_id"] == a_east).all()
    # the offset is the fix's position along the road, the snapped point on it
    assert np.abs(m["offset_m"].to_numpy() - x).max() < 8.0
    sx, sy = parallel.to_xy(m["snap_lon"].to_numpy(), m["snap_lat"].to_numpy())
    road_y = parallel.to_xy(*lonlat(x, np.zeros(len(x))))[1]
    assert np.abs(sy - road_y).max() < 0.5
    assert (m["segment"] == 0).all() and m["break_reason"].isna().all()
    assert m["prob"].between(0, 1).all() and m["prob"].median() > 0.8


@pytest.fixture(scope="module")
def fork():
    # a road east to the fork J (node 1, x=200); branch N runs straight on, branch S
    # bends away south slowly (one-way, away from J)
    return make_graph(
        [
            (0, 0, 1, [(0, 0), (200, 0)], False),
            (1, 1, 2, [(200, 0), (600, 0)], True),
            (2, 1, 3, [(200, 0), (230, -3), (260, -12), (600, -110)], True),
        ]
    )


def fork_drive(g):
    """Driving east at 10 m/s onto branch S; the GPS is 4 m north of the car, so the
    first fixes past J lie nearer branch N, the later ones clearly on S."""
    x = np.arange(20.0, 480.0, 10.0)
    sx, sy = g.to_xy(*lonlat([230, 260, 600], [-3, -12, -110]))
    bx = np.r_[0.0, 200.0, 230.0, 260.0, 600.0]
    by = np.r_[0.0, 0.0, -3.0, -12.0, -110.0]
    y = np.interp(x, bx, by)
    return x, make_trace(x, y + 4.0)


def test_fork_needs_the_lag(fork):
    x, tr = fork_drive(fork)
    s_edge, n_edge = edge_of(fork, 1, 3), edge_of(fork, 1, 2)
    past = x > 200
    # the offline matcher, with the whole trace, puts every fix past J on S
    off = match_trace(fork, tr, CFG).matched
    assert (off["edge_id"][past] == s_edge).all()
    # causal: the first fixes past the fork are taken for N
    m0 = match_stream(fork, tr, CFG, lag_s=0.0)
    assert (m0["edge_id"][past].iloc[:2] == n_edge).all()
    assert (m0["edge_id"][x > 300] == s_edge).all()
    # with 5 s of lag, they are all right
    m5 = match_stream(fork, tr, CFG, lag_s=5.0)
    assert (m5["edge_id"][past] == s_edge).all()
    assert (m5["edge_id"][~past] == edge_of(fork, 0, 1)).all()


# --------------------------------------------------------------------------- guarantees
@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """One simulated drive (1 Hz, 6 min): graph, trace, offline result, truth dir."""
    from mapfeat.graph import build_graph
    from mapfeat.io import read_gps
    from mapfeat.simulate import SimConfig, simulate

    tmp = tmp_path_factory.mktemp("sim")
    simulate(tmp, SimConfig(minutes=6, drives=1, frames=False, seed=11, progress=False))
    g = build_graph(tmp / "town.osm")
    drive = sorted(os.listdir(tmp / "drives"))[0]
    df, _ = read_gps(tmp / "drives" / drive / "gps.csv")
    return g, df, tmp, drive


def test_lag0_prefix_property(sim, fork):
    g, df, _, _ = sim
    tr = df.iloc[:150].copy()
    tr.loc[tr.index[40], "lat"] = np.nan  # an unusable fix
    tr.loc[tr.index[41], "lat"] += 0.01  # far off the roads: no candidate
    m = Matcher(g)
    full, _ = run(OnlineMatcher(g, lag_s=0.0, matcher=m), tr)
    assert [r.seq for r in full] == list(range(len(tr)))
    assert full[40].edge_id is None and full[41].edge_id is None
    for k in (1, 2, 39, 41, 42, 77, 149):
        om = OnlineMatcher(g, lag_s=0.0, matcher=m)
        recs = []
        for r in tr.iloc[:k].itertuples():
            out = om.push(r.ts, r.lat, r.lon)
            assert [o.seq for o in out] == [len(recs)]  # decided by its own push
            recs += out
        assert om.flush() == []
        assert same(recs, full[:k])
    # and on the fork: the wrong early fixes stay as they were emitted
    _, ftr = fork_drive(fork)
    a, _ = run(OnlineMatcher(fork, CFG), ftr)
    b, _ = run(OnlineMatcher(fork, CFG), ftr.iloc[:25])
    assert same(b, a[:25])


@pytest.mark.parametrize("lag", [1.0, 2.0, 5.0, 10.0])
def test_lag_bound(sim, lag):
    g, df, _, _ = sim
    tr = df.iloc[:200]
    t = tr["ts"].astype("int64").to_numpy() / 1e6
    recs, at = run(OnlineMatcher(g, lag_s=lag), tr)
    assert sorted(r.seq for r in recs) == list(range(len(tr)))
    assert [r.seq for r in recs] == sorted(r.seq for r in recs)  # in time order
    for r, k in zip(recs, at, strict=True):
        ti = t[r.seq]
        assert r.lag_s <= lag + 1e-6  # saw nothing later than its lag
        if k < 0:  # flushed: only fixes whose lag had not passed at the end
            assert r.flushed and t[-1] < ti + lag
            continue
        assert not r.flushed
        # emitted by the push at ti + lag, or by the first push after it
        assert t[k] <= ti + lag + 1e-6 or t[k - 1] <= ti + lag + 1e-6
        # and not before its lag had passed
        assert t[k] >= ti + lag - 1e-6 or (k + 1 < len(t) and t[k + 1] > ti + lag)


def test_buffers_stay_bounded_over_a_long_drive():
    # a 2 km square loop driven for 40 minutes at 1 Hz, with a 3-minute stop at 5 Hz
    side = 500.0
    g = make_graph(
        [
            (0, 0, 1, [(0, 0), (side, 0)], False),
            (1, 1, 2, [(side, 0), (side, side)], False),
            (2, 2, 3, [(side, side), (0, side)], False),
            (3, 3, 0, [(0, side), (0, 0)], False),
        ]
    )
    rng = np.random.default_rng(5)
    s = np.arange(0, 2400) * 12.0
    stop_t = np.arange(0, 180, 0.2)
    t = np.r_[np.arange(1200.0), 1200.0 + stop_t, 1380.0 + np.arange(1200.0)]
    s = np.r_[s[:1200], np.full(len(stop_t), s[1199]), s[1199] + 12.0 * np.arange(1, 1201)]
    p = np.mod(s, 4 * side)
    k = (p // side).astype(int)
    f = p - k * side
    x = np.choose(k, [f, np.full_like(f, side), side - f, np.zeros_like(f)])
    y = np.choose(k, [np.zeros_like(f), f, np.full_like(f, side), side - f])
    tr = make_trace(x + rng.normal(0, 3, len(x)), y + rng.normal(0, 3, len(x)), t=t)
    lag = 5.0
    om = OnlineMatcher(g, CFG, lag_s=lag)
    sizes = []
    n_out = 0
    for r in tr.itertuples():
        n_out += len(om.push(r.ts, r.lat, r.lon))
        sizes.append(om.buffered)
    n_out += len(om.flush())
    assert n_out == len(tr)
    df = pd.DataFrame(sizes)
    # at most the lag's fixes (5 Hz in the stop) plus the smoothing reach (3 s) plus the
    # current step; the stop test keeps 6 s; the σ window its size; one segment
    assert df["fixes"].max() <= lag * 5 + 2
    assert df["steps"].max() <= (lag + 3.0) * 5 + 2
    assert df["recent"].max() <= 6.0 * 5 + 2
    assert df["raw"].max() <= (lag + 3.0) * 5 + 2 and df["near"].max() <= (lag + 3.0) * 5 + 2
    assert df["sigma"].max() <= 300 and df["segments"].max() == 1
    # flat: the last 10 minutes need no more than the first 10
    first, last = df.iloc[:600].max(), df.iloc[-600:].max()
    assert (last <= first).all()


# --------------------------------------------------------------------------- breaks
def test_breaks_start_segments_like_offline():
    # road A (x 0..500, y=0); road B, not connected, 80 m north of A's east part
    g = make_graph(
        [
            (0, 0, 1, [(0, 0), (500, 0)], False),
            (1, 2, 3, [(300, 80), (800, 80)], False),
        ]
    )
    x = np.r_[np.arange(10.0, 300.0, 10.0), np.arange(310.0, 600.0, 10.0)]
    y = np.where(x < 300, 1.0, 81.0)  # a jump onto B: no route
    t = np.arange(len(x), dtype=float)
    t[x >= 450] += 400.0  # and a time gap further on
    xx = np.r_[x[x < 450], 2000.0, x[x >= 450]]  # a fix far from every road
    yy = np.r_[y[x < 450], 0.0, y[x >= 450]]
    tt = np.r_[t[x < 450], t[x >= 450][0] - 0.5, t[x >= 450]]
    tr = make_trace(xx, yy, t=tt)
    off = match_trace(g, tr, CFG).matched
    for lag in (0.0, 5.0):
        m = match_stream(g, tr, CFG, lag_s=lag)
        assert list(m.columns) == list(MATCHED_COLUMNS)
        on_a = xx < 300
        assert (m["segment"][on_a] == 0).all()
        assert m["edge_id"][on_a].notna().all()
        seg_b = m["segment"][(xx >= 300) & (xx < 450)]
        assert (seg_b == 1).all()
        assert (m["break_reason"][(xx >= 300) & (xx < 450)] == "unroutable").all()
        assert m["edge_id"][xx == 2000.0].isna().all()
        after = xx >= 450
        assert (m["segment"][after & (xx < 2000)] == 2).all()
        assert (m["break_reason"][after & (xx < 2000)] == "gap").all()
        # the offline matcher breaks at the same fixes, for the same reasons
        ok = m["edge_id"].notna()
        assert (m["segment"][ok] == off["segment"][ok]).all()
        assert (m["break_reason"][ok] == off["break_reason"][ok]).all()


# --------------------------------------------------------------------------- input
def test_stream_input_errors(parallel):
    with pytest.raises(InputError, match="lag_s"):
        OnlineMatcher(parallel, lag_s=-1)
    om = OnlineMatcher(parallel)
    om.push(T0 + 10, *lonlat(100, 2)[::-1])
    with pytest.raises(InputError, match="before the previous fix"):
        om.push(T0 + 5, *lonlat(110, 2)[::-1])
    with pytest.raises(InputError, match="lacks column"):
        match_stream(parallel, pd.DataFrame({"ts": [1.0]}))
    # any order in, input order out: a shuffled trace gives the rows of the sorted one
    x = np.arange(100, 600, 12.0)
    tr = make_trace(x, np.full(len(x), 3.0))
    perm = np.random.default_rng(0).permutation(len(tr))
    a = match_stream(parallel, tr, CFG, lag_s=2.0)
    b = match_stream(parallel, tr.iloc[perm].reset_index(drop=True), CFG, lag_s=2.0)
    pd.testing.assert_frame_equal(a.iloc[perm].reset_index(drop=True), b)
    # push takes datetimes, numpy times and epoch seconds alike
    recs = [
        OnlineMatcher(parallel, CFG).push(ts, *lonlat(100, 2)[::-1])[0]
        for ts in (
            pd.Timestamp(T0, unit="s", tz="UTC"),
            np.datetime64(int(T0 * 1e6), "us"),
            T0,
        )
    ]
    assert len({r.ts_us for r in recs}) == 1 and recs[0].edge_id is not None


# --------------------------------------------------------------------------- offline
def test_large_lag_agrees_with_offline_on_a_simulated_drive(sim):
    from types import SimpleNamespace

    from mapfeat.match.simeval import score_simulated_drive

    g, df, tmp, drive = sim
    off = match_trace(g, df)
    m = match_stream(g, df, lag_s=10.0)
    e_on = m["edge_id"].to_numpy(dtype=np.int64, na_value=-1)
    e_off = off.matched["edge_id"].to_numpy(dtype=np.int64, na_value=-1)
    assert np.mean(e_on == e_off) >= 0.95
    # and on the simulator's truth: no worse than 5 points below the offline matcher,
    # better than causal
    known = None
    scores = {}
    for name, frame in (("off", off.matched), ("on", m)):
        sc = score_simulated_drive(g, SimpleNamespace(matched=frame), tmp, drive)
        known = sc["true_edge"] >= 0 if known is None else known
        scores[name] = float(sc["correct"][known].mean())
    m0 = match_stream(g, df, lag_s=0.0)
    sc0 = score_simulated_drive(g, SimpleNamespace(matched=m0), tmp, drive)
    assert scores["on"] >= scores["off"] - 0.05
    assert scores["on"] >= float(sc0["correct"][known].mean())
