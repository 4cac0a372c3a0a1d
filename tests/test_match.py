"""Tests of the map matcher (mapfeat.match): hand-built graphs with known answers, bad
input, the Kubička ground truth, the GraphHopper cases, the store job and the CLI."""

from __future__ import annotations

import math
import types

import numpy as np
import pandas as pd
import pytest
import shapely

from mapfeat.errors import ConfigError, EmptyGraphError, InputError, OffMapError
from mapfeat.graph import RoadGraph
from mapfeat.match import MatchConfig, Matcher, match_trace
from mapfeat.match.hmm import posterior_matrix, posteriors, viterbi
from mapfeat.match.stops import stop_before_nodes

LON0, LAT0 = 8.5, 47.4
R = 6371008.8


def lonlat(x, y):
    """Local metres (east, north) around (LON0, LAT0) to lon/lat degrees."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    lon = LON0 + np.degrees(x / (R * math.cos(math.radians(LAT0))))
    lat = LAT0 + np.degrees(y / R)
    return lon, lat


def make_graph(roads, nodes=None):
    """Graph from ``(edge_id, u, v, [(x, y), ...], oneway)`` rows in local metres, and
    optional ``nodes`` (a ``from_tables`` nodes table: tags such as ``give_way``).

    Two-way rows get their reverse edge appended by ``from_tables`` (ids after the max).
    """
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
    return RoadGraph.from_tables(pd.DataFrame(rows), nodes)


def make_trace(x, y, t0=0.0, dt=1.0, t=None):
    lon, lat = lonlat(x, y)
    t = np.arange(len(lon)) * dt + t0 if t is None else np.asarray(t, dtype=float)
    ts = pd.to_datetime(np.round(t * 1e6).astype(np.int64), unit="us", utc=True)
    return pd.DataFrame({"ts": ts, "lat": lat, "lon": lon})


def edge_of(graph, u, v):
    """edge_id of the edge from node id u to node id v."""
    nid = graph.node_id
    m = (nid[graph.edge_u] == u) & (nid[graph.edge_v] == v)
    (i,) = np.flatnonzero(m)
    return int(graph.edge_id[i])


def driven_length(graph, res):
    """Length driven along the route, from the first matched offset to the last."""
    m = res.matched.dropna(subset=["edge_id"])
    idx = graph.edge_index(res.route["edge_id"].to_numpy())
    first = graph.edge_index([int(m["edge_id"].iloc[0])])[0]
    last = graph.edge_index([int(m["edge_id"].iloc[-1])])[0]
    assert idx[0] == first and idx[-1] == last
    return (
        graph.edge_len_xy[idx].sum()
        - m["offset_m"].iloc[0]
        - (graph.edge_len_xy[last] - m["offset_m"].iloc[-1])
    )


# --------------------------------------------------------------------------- hmm core
@pytest.fixture(params=["numpy", "compiled"])
def hmm_loops(request, monkeypatch):
    """Run the HMM with its numpy loops, or with the compiled ones (numba) at any size."""
    from mapfeat.match import _kernels

    if request.param == "numpy":
        monkeypatch.setattr(_kernels, "compiled", lambda n: None)
    else:
        if _kernels.load() is None:
            pytest.skip("numba cannot be imported here")
        monkeypatch.setattr(_kernels, "compiled", lambda n: _kernels.load())
    return request.param


def test_viterbi_matches_brute_force(hmm_loops):
    rng = np.random.default_rng(0)
    n, k = 5, 3
    emit = rng.normal(size=(n, k))
    trans = rng.normal(size=(n - 1, k, k))
    state, seg = viterbi(emit, trans)
    best, best_s = None, -np.inf
    for path in np.ndindex(*(k,) * n):
        s = emit[np.arange(n), path].sum() + sum(
            trans[t, path[t], path[t + 1]] for t in range(n - 1)
        )
        if s > best_s:
            best, best_s = path, s
    assert tuple(state) == best
    assert (seg == 0).all()
    # forward-backward posterior against brute-force marginals
    post = posteriors(emit, trans, seg, state)
    marg = np.zeros((n, k))
    for path in np.ndindex(*(k,) * n):
        s = emit[np.arange(n), path].sum() + sum(
            trans[t, path[t], path[t + 1]] for t in range(n - 1)
        )
        marg[np.arange(n), path] += np.exp(s)
    marg /= marg.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(post, marg[np.arange(n), state], rtol=1e-9)
    np.testing.assert_allclose(posterior_matrix(emit, trans, seg), marg, rtol=1e-9)


def test_posteriors_survive_underflow_of_the_scaled_messages(hmm_loops):
    # step 1 -> 2 only from state 0, at a cost of 2000 nats: in linear space every
    # message from the chosen state underflows to 0, so the log-space fallback runs
    from scipy.special import logsumexp

    emit = np.array([[0.0, -1.0], [0.0, -np.inf], [-0.5, 0.0], [0.0, -0.3]])
    trans = np.zeros((3, 2, 2))
    trans[1] = [[-2000.0, -2001.0], [0.0, 0.0]]
    state, seg = viterbi(emit, trans)
    post = posteriors(emit, trans, seg, state)
    n, k = emit.shape
    scores = {
        path: emit[np.arange(n), path].sum()
        + sum(trans[t, path[t], path[t + 1]] for t in range(n - 1))
        for path in np.ndindex(*(k,) * n)
    }
    total = logsumexp(list(scores.values()))
    for t in range(n):
        mine = [v for path, v in scores.items() if path[t] == state[t]]
        np.testing.assert_allclose(post[t], np.exp(logsumexp(mine) - total), rtol=1e-9)


def test_viterbi_breaks_where_no_transition(hmm_loops):
    emit = np.array([[0.0, -1.0], [-1.0, 0.0], [0.0, -5.0], [-5.0, 0.0]])
    trans = np.zeros((3, 2, 2))
    trans[1] = -np.inf  # no move from step 1 to step 2
    state, seg = viterbi(emit, trans)
    assert seg.tolist() == [0, 0, 1, 1]
    assert state[2] == 0 and state[3] == 1
    post = posteriors(emit, trans, seg, state)
    assert np.all((post >= 0) & (post <= 1))


def test_compiled_hmm_loops_give_the_numpy_loops_results(monkeypatch):
    # random chains with padded states, impossible moves, breaks and a 2000-nat move:
    # the same states and segments, posteriors equal to rounding
    from mapfeat.match import _kernels

    if _kernels.load() is None:
        pytest.skip("numba cannot be imported here")
    rng = np.random.default_rng(5)
    n, k = 3000, 16
    emit = rng.normal(0, 3, size=(n, k))
    emit[rng.random((n, k)) < 0.3] = -np.inf
    emit[np.arange(n), rng.integers(0, k, n)] = rng.normal(0, 3, n)  # one state at least
    trans = rng.normal(0, 5, size=(n - 1, k, k)).astype(np.float32)
    trans[rng.random((n - 1, k, k)) < 0.2] = -np.inf
    trans[rng.integers(0, n - 1, 20)] = -np.inf  # breaks
    trans[100] -= 2000.0
    out = {}
    for name, kern in (("numpy", None), ("compiled", _kernels.load())):
        monkeypatch.setattr(_kernels, "compiled", lambda n, kern=kern: kern)
        state, seg = viterbi(emit, trans)
        out[name] = (state, seg, posteriors(emit, trans, seg, state))
    np.testing.assert_array_equal(out["numpy"][0], out["compiled"][0])
    np.testing.assert_array_equal(out["numpy"][1], out["compiled"][1])
    assert out["numpy"][1].max() >= 15
    np.testing.assert_allclose(out["numpy"][2], out["compiled"][2], rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_compiled_hmm_loops_without_a_writable_cache(monkeypatch):
    # numba raises at decoration when no cache location is writable: compile in memory
    numba = pytest.importorskip("numba")
    from mapfeat.match import _kernels

    real = numba.njit

    def njit(*a, cache=False, **kw):
        if cache:
            raise RuntimeError("cannot cache function: no locator available")
        return real(*a, cache=False, **kw)

    monkeypatch.setattr(numba, "njit", njit)
    _kernels.load.cache_clear()
    try:
        kern = _kernels.load()
        assert kern is not None
        emit = np.log(np.random.default_rng(0).random((6, 3)))
        trans = np.log(np.random.default_rng(1).random((5, 3, 3)))
        state = np.zeros(6, dtype=np.int64)
        starts = np.zeros(6, dtype=bool)
        starts[0] = True
        kern.viterbi_loop(emit, trans, state, starts)
        monkeypatch.setattr(_kernels, "compiled", lambda n: None)
        assert state.tolist() == viterbi(emit, trans)[0].tolist()
    finally:
        _kernels.load.cache_clear()


def test_compiled_hmm_loops_serve_long_chains_only():
    from mapfeat.match import _kernels

    if _kernels.load() is None:
        pytest.skip("numba cannot be imported here")
    _kernels.load.cache_clear()
    assert _kernels.compiled(_kernels.MIN_STEPS - 1) is None  # a short trace: numpy
    assert _kernels.compiled(_kernels.MIN_STEPS) is not None  # a long one loads them
    # and a short one stays on numpy after: the output bits never depend on what the
    # process matched before (engines are compared byte for byte, test_scale.py)
    assert _kernels.compiled(10) is None


# --------------------------------------------------------------------------- hand-built graphs
@pytest.fixture(scope="module")
def straight():
    # one two-way road 0 -> 1, 1 km east
    return make_graph([(0, 0, 1, [(0, 0), (1000, 0)], False)])


def test_straight_road_noisy_fixes(straight):
    rng = np.random.default_rng(1)
    x = np.arange(5, 900, 10.0)
    y = rng.normal(0, 4.0, len(x))
    xs = x + rng.normal(0, 4.0, len(x))
    tr = make_trace(xs, y)
    res = match_trace(straight, tr, MatchConfig(thin_factor=0))
    east = edge_of(straight, 0, 1)
    m = res.matched
    assert (m["edge_id"] == east).all()
    assert res.route["edge_id"].tolist() == [east]
    px, py = straight.to_xy(tr["lon"].to_numpy(), tr["lat"].to_numpy())
    x0, y0 = straight.node_xy[0]
    # default: the along-route fit is monotone and nearer the truth than the projections
    sm = match_trace(straight, tr, MatchConfig(thin_factor=0)).matched
    assert (sm["edge_id"] == east).all() and (np.diff(sm["offset_m"]) >= -1e-9).all()
    truth = straight.to_xy(*lonlat(x, np.zeros(len(x))))[0] - x0
    raw_err = np.abs(px - x0 - truth).mean()
    assert np.abs(sm["offset_m"] - truth).mean() < 0.8 * raw_err
    assert (m["segment"] == 0).all() and m["segment"].dtype == np.int32
    assert m["prob"].between(0, 1).all() and m["prob"].median() > 0.9
    # snap positions lie on the road (y = 0)
    sx, sy = straight.to_xy(m["snap_lon"].to_numpy(), m["snap_lat"].to_numpy())
    assert np.abs(sy).max() < 0.5


def test_parallel_road_trap():
    # road A at y=0 and road B at y=30, joined only at their west and east ends
    g = make_graph(
        [
            (0, 0, 1, [(0, 0), (1000, 0)], False),
            (1, 2, 3, [(0, 30), (1000, 30)], False),
            (2, 0, 2, [(0, 0), (0, 30)], False),
            (3, 1, 3, [(1000, 0), (1000, 30)], False),
        ]
    )
    x = np.arange(100, 900, 15.0)
    y = np.where((x > 400) & (x < 480), 17.0, 3.0)  # a drift towards B for a few fixes
    res = match_trace(g, make_trace(x, y))
    a_east = edge_of(g, 0, 1)
    assert (res.matched["edge_id"] == a_east).all()
    assert res.route["edge_id"].tolist() == [a_east]


def test_oneway_not_driven_backwards():
    # oneway eastbound at y=0, two-way road at y=25, joined at both ends
    g = make_graph(
        [
            (0, 0, 1, [(0, 0), (800, 0)], True),
            (1, 2, 3, [(0, 25), (800, 25)], False),
            (2, 0, 2, [(0, 0), (0, 25)], False),
            (3, 1, 3, [(800, 0), (800, 25)], False),
        ]
    )
    x = np.arange(700, 100, -12.0)  # driving west, closer to the oneway
    res = match_trace(g, make_trace(x, np.full(len(x), 10.0)))
    west_b = edge_of(g, 3, 2)
    assert (res.matched["edge_id"] == west_b).all()
    assert edge_of(g, 0, 1) not in set(res.route["edge_id"])


def test_oneway_graph_gives_route_along_direction(straight):
    # eastbound drive: westbound edge never used, route is only the eastbound edge
    x = np.linspace(50, 950, 60)
    res = match_trace(straight, make_trace(x, np.full(len(x), -3.0)))
    assert set(res.route["edge_id"]) == {edge_of(straight, 0, 1)}


def test_uturn_mid_edge(straight):
    # east 100 -> 500 m, then back west to 150 m
    x = np.concatenate([np.arange(100, 500, 10.0), np.arange(500, 150, -10.0)])
    rng = np.random.default_rng(3)
    y = rng.normal(0, 2.0, len(x))
    res = match_trace(straight, make_trace(x, y))
    east, west = edge_of(straight, 0, 1), edge_of(straight, 1, 0)
    assert res.route["edge_id"].tolist() == [east, west]
    e = res.matched["edge_id"].to_numpy()
    turn = int(np.argmax(x == 500))
    assert (e[: turn - 2] == east).all() and (e[turn + 3 :] == west).all()
    # after the turn the offsets run along the westbound edge (from x=1000)
    west_off = res.matched["offset_m"].to_numpy()[turn + 3 :]
    np.testing.assert_allclose(west_off, 1000 - x[turn + 3 :], atol=8.0)


def test_backward_jitter_is_not_a_uturn(straight):
    # the car stands still at x=300 with 3 m jitter for 30 s, then drives on east
    rng = np.random.default_rng(4)
    x = np.concatenate(
        [np.arange(100, 300, 10.0), 300 + rng.normal(0, 3, 30), np.arange(310, 600, 10.0)]
    )
    y = rng.normal(0, 2.0, len(x))
    res = match_trace(straight, make_trace(x, y), MatchConfig(thin_factor=0))
    assert res.route["edge_id"].tolist() == [edge_of(straight, 0, 1)]


def test_route_includes_edges_between_sparse_fixes():
    # a chain of 4 short edges; fixes only on the first and last
    pts = [(0, 0), (100, 0), (200, 0), (300, 0), (400, 0)]
    g = make_graph([(i, i, i + 1, [pts[i], pts[i + 1]], True) for i in range(4)])
    res = match_trace(g, make_trace([20.0, 380.0], [2.0, -2.0], dt=30.0))
    assert res.route["edge_id"].tolist() == [0, 1, 2, 3]
    assert res.route["seq"].tolist() == [0, 1, 2, 3]


def test_break_time_gap_and_unmatched_fix(straight):
    x = np.arange(100, 400, 10.0)
    t = np.arange(len(x), dtype=float)
    t[15:] += 3600  # an hour's gap
    tr = make_trace(x, np.zeros(len(x)), t=t)
    lon, lat = lonlat(5000.0, 5000.0)
    tr.loc[5, ["lon", "lat"]] = [lon, lat]  # one fix far off the road
    res = match_trace(straight, tr)
    m = res.matched
    assert pd.isna(m["edge_id"].iloc[5]) and np.isnan(m["offset_m"].iloc[5])
    assert m["segment"].iloc[:15].eq(0).all() and m["segment"].iloc[15:].eq(1).all()
    assert m["edge_id"].drop(index=5).notna().all()  # nothing after the break is dropped
    assert sorted(res.route["segment"].unique()) == [0, 1]


def test_dense_trace_thinned_and_interpolated(straight):
    x = np.arange(100, 300, 0.8)  # 10 Hz at 8 m/s
    rng = np.random.default_rng(5)
    tr = make_trace(x + rng.normal(0, 1.5, len(x)), rng.normal(0, 1.5, len(x)), dt=0.1)
    res = match_trace(straight, tr)
    m = res.matched
    assert res.stats["kept"] < len(x) / 2
    assert m["edge_id"].notna().all() and (m["edge_id"] == edge_of(straight, 0, 1)).all()
    assert np.abs(m["offset_m"].to_numpy() - x).max() < 6.0


# --------------------------------------------------------------------------- bad input
def test_bad_input_never_crashes(straight):
    x = np.arange(100, 400, 10.0)
    base = make_trace(x, np.zeros(len(x)))
    # NaN coordinates and NaT times: NULL edge, in place
    tr = base.copy()
    tr.loc[3, "lat"] = np.nan
    tr.loc[7, "ts"] = pd.NaT
    res = match_trace(straight, tr)
    assert len(res.matched) == len(tr)
    assert res.matched["edge_id"].isna().tolist() == [i in (3, 7) for i in range(len(tr))]
    # a single fix
    one = match_trace(straight, base.iloc[:1])
    assert len(one.matched) == 1 and one.route["edge_id"].notna().all()
    # all fixes at one timestamp: still a path about as long as the track
    same = base.assign(ts=base["ts"].iloc[0])
    res = match_trace(straight, same)
    assert res.matched["edge_id"].notna().all()
    assert abs(driven_length(straight, res) - 290) < 15
    # unsorted and duplicate times: same answer, in input order
    perm = np.random.default_rng(6).permutation(len(base))
    shuffled = base.iloc[perm].reset_index(drop=True)
    r1 = match_trace(straight, base)
    r2 = match_trace(straight, shuffled)
    np.testing.assert_allclose(r2.matched["offset_m"], r1.matched["offset_m"].to_numpy()[perm])
    assert (r2.matched["ts"].to_numpy() == shuffled["ts"].to_numpy()).all()
    dup = pd.concat([base, base.iloc[[10]]], ignore_index=True)
    assert match_trace(straight, dup).matched["edge_id"].notna().all()
    # far off the map: every fix unmatched, empty route
    lon, lat = lonlat(np.full(5, 9000.0), np.full(5, 9000.0))
    off = pd.DataFrame({"ts": base["ts"].iloc[:5], "lat": lat, "lon": lon})
    with pytest.raises(OffMapError, match="outside the road graph"):
        match_trace(straight, off)
    # empty trace
    r = match_trace(straight, base.iloc[:0])
    assert len(r.matched) == 0 and len(r.route) == 0
    # missing column: a clear error
    with pytest.raises(InputError, match="lat"):
        match_trace(straight, base.drop(columns=["lat"]))


def test_empty_graph_and_bad_config():
    with pytest.raises(EmptyGraphError):
        Matcher(types.SimpleNamespace(edge_u=np.zeros(0, np.int32)))
    with pytest.raises(ConfigError):
        MatchConfig(k=0)
    with pytest.raises(ConfigError):
        MatchConfig(sigma_z=float("nan"))


def test_accuracy_column_sets_radius(straight):
    x = np.arange(100, 300, 10.0)
    tr = make_trace(x, np.full(len(x), 40.0))
    # 40 m off the road: inside the default 50 m radius, outside 3 x 5 m (floor 25 m)
    assert match_trace(straight, tr).matched["edge_id"].notna().all()
    # with accuracy_m = 5 m no fix has a road within its radius: an error, not NULLs
    with pytest.raises(OffMapError, match="within 25 m of"):
        match_trace(straight, tr.assign(accuracy_m=5.0))
    # some fixes in reach, most not: matched, with a warning naming the share
    acc = np.where(np.arange(len(x)) < 5, 50.0, 5.0)
    res = match_trace(straight, tr.assign(accuracy_m=acc))
    assert res.matched["edge_id"].notna().sum() == 5
    assert res.stats["matched_share"] == pytest.approx(0.25)
    assert any("only 25% of the fixes (5 of 20)" in w for w in res.stats["warnings"])


# --------------------------------------------------------------------------- real data
KUBICKA_FLOORS = {
    # track: floor of the Newson-Krumm correct fraction (tags from tracks.csv)
    "00000003": 0.98,  # plain
    "00000006": 0.98,  # gaps, u-turns
    "00000018": 0.98,  # gaps, loops
    "00000039": 0.98,  # gaps, u-turns
    "00000045": 0.98,  # u-turns
    "00000090": 0.98,  # an hour-long gap, loops, u-turns
}


@pytest.mark.shared
@pytest.mark.parametrize("name", sorted(KUBICKA_FLOORS))
def test_kubicka_route_accuracy(shared_data, name):
    from mapfeat.graph.kubicka import kubicka_to_graph
    from mapfeat.match.kubicka import read_kubicka, route_correct

    track = read_kubicka(shared_data / "kubicka2015-dev" / name)
    graph = kubicka_to_graph(shared_data / "kubicka2015-dev" / name)
    assert (graph.edge_id == np.arange(len(track.arcs))).all()  # arc ids kept
    res = match_trace(graph, track.trace)
    assert len(res.matched) == len(track.trace)
    assert route_correct(track, res.route["edge_id"].to_numpy()) >= KUBICKA_FLOORS[name]
    t = track.trace["ts"].astype("int64").to_numpy() / 1e6
    n_gaps = int((np.diff(t) > 3600).sum())
    assert res.matched["segment"].max() >= n_gaps  # gaps of hours: separate segments


@pytest.mark.shared
@pytest.mark.slow
def test_kubicka_mean_accuracy_on_every_track(shared_data):
    # the issue's target: mean correct >= 0.985 over all 34 dev tracks at 1 Hz, none
    # failing (0.9860; 0.9847 without the emission's outlier floor, docs/match.md)
    from mapfeat.graph.kubicka import kubicka_to_graph
    from mapfeat.match.kubicka import read_kubicka, route_correct

    root = shared_data / "kubicka2015-dev"
    scores = []
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        track = read_kubicka(d)
        res = match_trace(kubicka_to_graph(d), track.trace)
        scores.append(route_correct(track, res.route["edge_id"].to_numpy()))
    assert len(scores) == 34
    assert np.mean(scores) >= 0.985, np.round(scores, 4)


@pytest.mark.shared
def test_kubicka_scorer_known_answers(shared_data):
    from mapfeat.match.kubicka import read_kubicka, route_correct

    track = read_kubicka(shared_data / "kubicka2015-dev" / "00000018")
    truth = track.route
    assert route_correct(track, truth) == 1.0
    # a back-to-back repeat is one traversal
    assert route_correct(track, np.repeat(truth, 2)) == 1.0
    # leaving out one arc costs exactly its share of the length
    p = track.nodes[track.arcs[truth, 0]]
    q = track.nodes[track.arcs[truth, 1]]
    from mapfeat.match.kubicka import haversine_m

    length = haversine_m(p[:, 0], p[:, 1], q[:, 0], q[:, 1])
    drop = int(np.argmax(length))
    if (truth == truth[drop]).sum() == 1:
        got = route_correct(track, np.delete(truth, drop))
        assert got == pytest.approx(1 - length[drop] / length.sum(), abs=1e-9)
    assert route_correct(track, []) == 0.0


@pytest.mark.shared
def test_graphhopper_issue70_follows_named_streets(shared_data):
    from mapfeat.graph import build_graph
    from mapfeat.io import read_gps

    gh = shared_data / "graphhopper"
    graph = build_graph(gh / "issue-70.osm.gz")
    df, _ = read_gps(gh / "issue-70.gpx")
    res = match_trace(graph, df)
    names = graph.edge_name[graph.edge_index(res.route["edge_id"].to_numpy())]
    seq = [n for i, n in enumerate(names) if n is not None and (i == 0 or n != names[i - 1])]
    want = ["Милана Видака", "Бранка Радичевића", "Здравка Челара"]
    pos = [seq.index(w) for w in want]
    assert pos == sorted(pos)
    assert res.matched["edge_id"].notna().all() and (res.matched["segment"] == 0).all()


@pytest.mark.shared
def test_graphhopper_issue13_same_timestamp(shared_data):
    from mapfeat.graph import build_graph
    from mapfeat.io import read_gps

    gh = shared_data / "graphhopper"
    graph = build_graph(gh / "map-issue13.osm.gz")
    df, _ = read_gps(gh / "issue-13.gpx")
    assert df["ts"].nunique() == 1
    res = match_trace(graph, df)
    x, y = graph.to_xy(df["lon"].to_numpy(), df["lat"].to_numpy())
    track_len = np.hypot(np.diff(x), np.diff(y)).sum()
    assert abs(driven_length(graph, res) - track_len) < 0.15 * track_len
    # issue-127: two identical fixes
    df, _ = read_gps(gh / "issue-127.gpx")
    res = match_trace(graph, df)
    assert len(res.matched) == 2


# --------------------------------------------------------------------------- store job and CLI
@pytest.fixture()
def graph_dir(tmp_path, straight):
    return straight.save(tmp_path / "graph")


def test_match_store_idempotent_and_records_failures(tmp_path, graph_dir, straight):
    from mapfeat.match import match_store
    from mapfeat.store import Store

    store = Store(tmp_path / "store")
    x = np.arange(100, 600, 10.0)
    for d in ("00000042", "b"):
        store.write("gps", d, make_trace(x, np.full(len(x), 2.0)), {"fingerprint": f"gps-{d}"})
    # corrupt drive b's partition: reading it fails
    store.path("gps", "b").write_bytes(b"not parquet")
    rows = match_store(store.root, graph_dir, workers=1)
    status = {r["drive_id"]: r["status"] for r in rows}
    assert status == {"00000042": "ok", "b": "error"}
    errs = store.errors("match")
    assert errs["drive_id"].tolist() == ["b"]
    m = store.read("matched", "00000042")
    assert m["drive_id"].iloc[0] == "00000042" and len(m) == len(x)
    assert (m["edge_id"] == edge_of(straight, 0, 1)).all()
    r = store.read("route", "00000042")
    assert r["edge_id"].tolist() == [edge_of(straight, 0, 1)]
    again = match_store(store.root, graph_dir, drives=["00000042"], workers=1)
    assert again[0]["status"] == "skipped"
    forced = match_store(store.root, graph_dir, drives=["00000042"], workers=1, force=True)
    assert forced[0]["status"] == "ok"
    changed = match_store(store.root, graph_dir, MatchConfig(k=4), drives=["00000042"], workers=1)
    assert changed[0]["status"] == "ok"  # a new configuration re-matches
    with pytest.raises(InputError, match="nope"):
        match_store(store.root, graph_dir, drives=["nope"], workers=1)


def test_cli_single_trace(tmp_path, graph_dir, straight, capsys):
    from mapfeat.cli import main

    x = np.arange(100, 600, 10.0)
    tr = make_trace(x, np.full(len(x), -2.0))
    csv = tmp_path / "trace.csv"
    tr.assign(ts=tr["ts"].astype("int64") / 1e6).to_csv(csv, index=False)
    out = tmp_path / "out"
    assert main(["match", "--graph", str(graph_dir), "--gps", str(csv), "--out", str(out)]) == 0
    m = pd.read_parquet(out / "matched.parquet")
    r = pd.read_parquet(out / "route.parquet")
    assert len(m) == len(x) and (m["edge_id"] == edge_of(straight, 0, 1)).all()
    assert r["edge_id"].tolist() == [edge_of(straight, 0, 1)]
    assert m["drive_id"].iloc[0] == "trace"
    # bad input: one line, exit 2, no output left behind
    bad = tmp_path / "bad.csv"
    bad.write_text("ts,lat\n1,2\n")
    out2 = tmp_path / "out2"
    rc = main(["match", "--graph", str(graph_dir), "--gps", str(bad), "--out", str(out2)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("mapfeat match: error:") and "bad.csv" in err[-1]
    assert not out2.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out2")]
    rc = main(
        ["match", "--graph", str(tmp_path / "nograph"), "--gps", str(csv), "--out", str(out2)]
    )
    assert rc == 2 and not out2.exists()


def test_kubicka_scorer_hand_built():
    from mapfeat.match.kubicka import KubickaTrack, route_correct

    nodes = np.array([[0.0, 0.0], [0.0, 0.001], [0.0, 0.001], [0.0, 0.002], [0.001, 0.002]])
    arcs = np.array([[0, 1], [0, 2], [1, 3], [3, 4]])  # arc 1 repeats arc 0's endpoints
    tr = KubickaTrack("t", nodes, arcs, pd.DataFrame(), np.array([0, 2]))
    assert route_correct(tr, [0, 2]) == 1.0
    assert route_correct(tr, [1, 2]) == 1.0  # identical endpoints: one arc
    assert route_correct(tr, [0, 0, 2]) == 1.0  # back-to-back repeat: one traversal
    assert route_correct(tr, [0]) == pytest.approx(0.5)  # d- = half the length
    assert route_correct(tr, [0, 2, 0]) == pytest.approx(0.5)  # a second traversal: d+
    extra = route_correct(tr, [0, 2, 3])
    d03 = 0.001 * math.cos(math.radians(0.002)) * math.pi / 180 * 6371008.8
    d = 0.001 * math.pi / 180 * 6371008.8
    assert extra == pytest.approx(1 - d03 / (2 * d), rel=1e-6)


@pytest.mark.slow
def test_simulated_drive_accuracy_and_calibration(tmp_path):
    from mapfeat.graph import build_graph
    from mapfeat.io import read_gps
    from mapfeat.match.simeval import score_simulated_drive
    from mapfeat.simulate import SimConfig, simulate

    simulate(tmp_path, SimConfig(minutes=4, drives=1, frames=False, seed=3))
    graph = build_graph(tmp_path / "town.osm")
    (drive,) = sorted(p.name for p in (tmp_path / "drives").iterdir())
    df, _ = read_gps(tmp_path / "drives" / drive / "gps.csv")
    res = match_trace(graph, df)
    sc = score_simulated_drive(graph, res, tmp_path, drive)
    known = sc[sc["true_edge"] >= 0]
    assert len(known) > 0.95 * len(sc)
    # strict (edge at the true along-route position); the remaining misses are within a
    # few metres of a node, below the GPS noise (docs/match-measurements.md, "Simulated drives")
    # (this 4-minute drive: 0.92 strict, 0.96 within 3 m; it starts on a two-way road
    # in the direction the first fixes cannot tell, and stops at a junction)
    assert known["correct"].mean() >= 0.90
    assert known["correct_tol"].mean() >= 0.95
    assert (known["correct"] | (known["node_dist_m"] <= 10)).mean() >= 0.995
    sure = known[known["matched"] & (known["prob"] >= 0.9)]
    assert len(sure) > 0.5 * len(known) and sure["correct"].mean() >= 0.9


def test_prob_is_low_only_where_the_fix_may_be_across_a_node():
    # one eastbound road cut by a node at x = 500: no other road, so the route is
    # certain, and a fix may be on the wrong edge only by its placement along the road
    g = make_graph([(0, 0, 1, [(0, 0), (500, 0)], True), (1, 1, 2, [(500, 0), (1000, 0)], True)])
    rng = np.random.default_rng(5)
    x = np.arange(100, 900, 5.0)
    tr = make_trace(x + rng.normal(0, 3.0, len(x)), rng.normal(0, 3.0, len(x)))
    # the graph holds every road there is: no road beyond its boundary lowers prob
    res = match_trace(g, tr, MatchConfig(boundary_prior=0.0))
    m = res.matched
    east = (m["edge_id"] == edge_of(g, 1, 2)).to_numpy()
    west_len = g.edge_length[g.edge_index([edge_of(g, 0, 1)])[0]]
    s = m["offset_m"].to_numpy() + np.where(east, west_len, 0.0) - west_len  # from the node
    p = m["prob"].to_numpy()
    far = np.abs(s) > 4 * res.stats["sigma_z"]
    assert far.sum() > 100 and (p[far] > 0.99).all()
    # it falls towards the node on either side, to about a half at the node
    assert (np.diff(p[~east & ~far]) <= 1e-12).all() and (np.diff(p[east & ~far]) >= -1e-12).all()
    nearest = np.argmin(np.abs(s))
    assert abs(s[nearest]) < 3.0 and 0.4 < p[nearest] < 0.85


def _stub_graph():
    # a two-way main road y = 0 and a two-way dead-end stub north at x = 500, 80 m long
    return make_graph(
        [
            (0, 0, 1, [(0, 0), (500, 0)], False),
            (1, 1, 2, [(500, 0), (1000, 0)], False),
            (2, 1, 3, [(500, 0), (500, 80)], False),
        ]
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_burst_of_multipath_fixes_does_not_drive_a_side_road(seed):
    # four fixes in a row (too many for the lone-jump rule) 40 m off the main road, on
    # the stub: the plain Gaussian emission costs them 50-100 nats each on the main road,
    # so the route drives the stub out and back; with the outlier floor at 3 sigma they
    # cost at most 4.5 nats each and the main road stays the route
    g = _stub_graph()
    rng = np.random.default_rng(seed)
    x = np.arange(100, 900, 10.0)
    xs, ys = x + rng.normal(0, 3, len(x)), rng.normal(0, 3, len(x))
    burst = np.flatnonzero(x >= 480)[:4]
    xs[burst] = 500 + rng.normal(0, 3, 4)
    ys[burst] = 40 + rng.normal(0, 3, 4)
    tr = make_trace(xs, ys)
    main = [edge_of(g, 0, 1), edge_of(g, 1, 2)]
    assert match_trace(g, tr).route["edge_id"].tolist() == main
    plain = match_trace(g, tr, MatchConfig(emission_floor_sigma=0.0))
    assert plain.route["edge_id"].tolist() != main
    # a car that drives up the stub and back at 10 m/s is still matched there
    up = np.arange(10, 75, 10.0)
    px = np.r_[
        np.arange(100, 500, 10.0), np.full(len(up) * 2 - 1, 500.0), np.arange(500, 900, 10.0)
    ]
    py = np.r_[np.zeros(40), up, up[::-1][1:], np.zeros(40)]
    tr = make_trace(px + rng.normal(0, 3, len(px)), py + rng.normal(0, 3, len(px)))
    stub = [edge_of(g, 0, 1), edge_of(g, 1, 3), edge_of(g, 3, 1), edge_of(g, 1, 2)]
    assert match_trace(g, tr).route["edge_id"].tolist() == stub


def test_isolated_outlier_does_not_break_the_segment():
    # main road y=0; a parallel road at y=40 joined to it only 2 km away
    g = make_graph(
        [
            (0, 0, 1, [(0, 0), (2000, 0)], False),
            (1, 2, 3, [(0, 40), (2000, 40)], False),
            (2, 1, 3, [(2000, 0), (2000, 40)], False),
        ]
    )
    x = np.arange(100, 600, 10.0)
    y = np.zeros(len(x))
    y[20] = 36.0  # one fix jumps next to the other road
    tr = make_trace(x, y).assign(accuracy_m=5.0)  # radius 25 m: the jump sees only y=40
    res = match_trace(g, tr)
    m = res.matched
    assert (m["segment"] == 0).all()
    assert (m["edge_id"] == edge_of(g, 0, 1)).all()  # the outlier is placed on the route
    assert m["dist_m"].iloc[20] > 30
    assert res.route["edge_id"].tolist() == [edge_of(g, 0, 1)]
    broken = match_trace(g, tr, MatchConfig(outlier_skip=False))
    assert broken.matched["segment"].max() == 2


def test_lone_jump_at_a_stop_is_no_detour():
    # 1 Hz (the stop model is off): the car drives east on 0-1, stands 30 s 7 m before
    # the junction at x=100, then turns left (north). During the stop one fix jumps
    # 35 m onto the cross road south of the junction, where its only candidates are.
    # That fix is a lone GPS jump (35 m from the fixes 1 s before and after it, which
    # lie within metres of each other): left out of the HMM and placed on the route.
    # Without the rule the path drives south to it and U-turns back (route ids
    # 0, 2, 6, 4, 0, 3 with this seed: south, back north, and U-turns once more).
    g = make_graph(
        [
            (0, 0, 1, [(0, 0), (100, 0)], False),
            (1, 1, 2, [(100, 0), (200, 0)], False),
            (2, 1, 3, [(100, 0), (100, -100)], False),
            (3, 1, 4, [(100, 0), (100, 100)], False),
        ]
    )
    rng = np.random.default_rng(5)
    v = 10.0
    t = np.arange(0.0, 60.0)
    t1, t2 = 9.3, 39.3  # stands at x=93 from t1 to t2, then north up x=100
    s = np.where(t < t1, v * t, np.where(t < t2, 93.0, 93.0 + v * (t - t2)))
    xt = np.minimum(s, 100.0)
    yt = np.maximum(s - 100.0, 0.0)
    xs = xt + rng.normal(0, 2.0, len(t))
    ys = yt + rng.normal(0, 2.0, len(t))
    j = 25  # standing
    xs[j], ys[j] = 101.0, -34.0
    tr = make_trace(xs, ys, t=t).assign(accuracy_m=5.0)  # radius 25 m
    res = match_trace(g, tr)
    m = res.matched
    assert res.route["edge_id"].tolist() == [edge_of(g, 0, 1), edge_of(g, 1, 4)]
    standing = (t > t1 + 1) & (t < t2 - 1)
    assert (m["edge_id"][standing] == edge_of(g, 0, 1)).all()
    assert m["dist_m"].iloc[j] > 30  # placed on the route, far from its own position
    assert res.stats["outliers"] == 1
    old = match_trace(g, tr, MatchConfig(outlier_fix_max_dt_s=0.0))
    assert edge_of(g, 1, 3) in old.route["edge_id"].tolist()  # the detour this prevents
    with pytest.raises(ConfigError):
        MatchConfig(outlier_fix_max_dt_s=-1.0)


def _stop_trace(hz, rng, stand_x=94.0, stand_s=20.0, v=10.0):
    """Drive east along y=0 at v m/s to x=stand_x, stand stand_s seconds, then go on."""
    t1 = stand_x / v
    T = t1 + stand_s + (200 - stand_x) / v
    t = np.arange(0, T, 1.0 / hz)
    x = np.where(
        t < t1, v * t, np.where(t < t1 + stand_s, stand_x, stand_x + v * (t - t1 - stand_s))
    )
    return t, x + rng.normal(0, 2.5, len(t)), rng.normal(0, 2.5, len(t)), x


def test_stop_before_a_junction_stays_on_the_approach_edge():
    # two-way east-west road 0-100-200 crossed by a two-way north-south road at x=100;
    # the car stands 6 m before the junction for 40 s at 10 Hz (jitter 2.5 m, a 3 m
    # receiver bias towards the junction, four 30 m multipath jumps). The stop must be
    # one HMM observation: without the stop model (and the lone-jump rule) the jitter
    # steps "drive" loops through the junction (route 0, 3, 7, 4, 0, 3, 7, 4, 0, 1).
    g = make_graph(
        [
            (0, 0, 1, [(0, 0), (100, 0)], False),
            (1, 1, 2, [(100, 0), (200, 0)], False),
            (2, 3, 1, [(100, -100), (100, 0)], False),
            (3, 1, 4, [(100, 0), (100, 100)], False),
        ]
    )
    rng = np.random.default_rng(2)
    t, xs, ys, xt = _stop_trace(10.0, rng, stand_s=40.0)
    xs = xs + 3.0
    jump = rng.choice(np.flatnonzero(xt == 94.0), 4, replace=False)
    ang = rng.uniform(0, 2 * np.pi, 4)
    xs[jump] += 30 * np.cos(ang)
    ys[jump] += 30 * np.sin(ang)
    tr = make_trace(xs, ys, t=t)
    res = match_trace(g, tr)
    m = res.matched
    standing = (xt == 94.0) & (t > 10.5) & (t < 49.0)
    assert (m["edge_id"][standing] == edge_of(g, 0, 1)).mean() >= 0.95
    assert res.route["edge_id"].tolist() == [edge_of(g, 0, 1), edge_of(g, 1, 2)]
    # positions never run backwards along the route within a segment
    s = np.where(m["edge_id"] == edge_of(g, 0, 1), 0.0, 100.0) + m["offset_m"]
    assert (np.diff(s.to_numpy()) >= -1e-6).all()
    # without the stop model and the lone-jump rule (both take the jumps out of the
    # HMM) and the emission's outlier floor the jitter and the jumps loop through the
    # junction; the floor alone keeps the jumps from pulling the route there
    bare = dict(stop_radius_factor=0.0, outlier_fix_max_dt_s=0.0)
    old = match_trace(g, tr, MatchConfig(**bare, emission_floor_sigma=0.0))
    assert len(old.route) > 2
    floor_only = match_trace(g, tr, MatchConfig(**bare))
    assert floor_only.route["edge_id"].tolist() == res.route["edge_id"].tolist()


def test_cli_ray_address_goes_with_ray_and_reaches_the_engine(tmp_path, capsys, monkeypatch):
    from mapfeat.cli import main

    rc = main(
        ["match", "--graph", str(tmp_path), "--store", str(tmp_path), "--ray-address", "auto"]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "--ray-address goes with --engine ray" in err[-1]
    # match_store hands the address on to the engine
    import mapfeat.engine
    import mapfeat.match.store_job as sj

    seen = {}

    def fake_run_drives(task, drives, make_state, **kw):
        seen.update(kw)
        return [{"drive_id": d, "status": "ok"} for d in drives]

    monkeypatch.setattr(mapfeat.engine, "run_drives", fake_run_drives)
    monkeypatch.setattr(sj, "graph_digest", lambda d: "x")

    class FakeStore:
        def __init__(self, root):
            pass

        def drive_ids(self, table):
            return ["d1"]

        def sweep_temp(self, table, drive_id):
            pass

    import mapfeat.store

    monkeypatch.setattr(mapfeat.store, "Store", FakeStore)
    rows = sj.match_store(tmp_path, tmp_path, engine="ray", ray_address="ray://h:10001")
    assert rows == [{"drive_id": "d1", "status": "ok"}]
    assert seen["ray_address"] == "ray://h:10001" and seen["engine"] == "ray"


def _stop_run(bias_m):
    """10 m/s, a stop at true s = 99 m from t = 10 s to 40 s, then 10 m/s again; the
    estimate is the truth plus ``bias_m``; CAN speed exact."""
    t = np.round(np.arange(0, 601) * 0.1, 10)
    s_true = np.where(t < 10, 9.9 * t, np.where(t <= 40, 99.0, 99.0 + 10 * (t - 40)))
    v = np.where((t >= 10) & (t <= 40), 0.0, 10.0)
    return t, s_true, s_true + bias_m, v


def test_stop_past_a_stop_node_is_moved_before_it():
    t, s_true, s_est, v = _stop_run(3.0)  # estimated standing at 102 m, node at 100 m
    s = stop_before_nodes(t, s_est, v, np.array([100.0, 400.0]), snap_m=5.0, gap_m=1.0)
    stop = (t >= 10) & (t <= 40)
    np.testing.assert_allclose(s[stop], 99.0)
    assert (np.diff(s) >= 0).all()
    far = (t < 10 - 3.0) | (t > 40 + 3.0)  # beyond the fade: untouched
    np.testing.assert_array_equal(s[far], s_est[far])
    # not moved: past the node by more than snap_m, standing before it, no CAN speed,
    # another stop node close ahead (it may be the one waited for), or a short halt
    nodes = np.array([100.0])
    t7, _, s7, v7 = _stop_run(7.0)
    np.testing.assert_array_equal(stop_before_nodes(t7, s7, v7, nodes, 5.0), s7)
    tb, _, sb, vb = _stop_run(-2.0)
    np.testing.assert_array_equal(stop_before_nodes(tb, sb, vb, nodes, 5.0), sb)
    nan_v = np.full(len(t), np.nan)
    np.testing.assert_array_equal(stop_before_nodes(t, s_est, nan_v, nodes, 5.0), s_est)
    ahead = np.array([100.0, 104.0])
    np.testing.assert_array_equal(stop_before_nodes(t, s_est, v, ahead, 5.0), s_est)
    short = np.where((t >= 10) & (t < 10.5), 0.0, 10.0)
    np.testing.assert_array_equal(stop_before_nodes(t, s_est, short, nodes, 5.0), s_est)


def _give_way_stop(seed):
    """Two-way east-west road 0-100-200 crossed at node 1 (x = 100) by a two-way road
    to the north, with a give-way at node 1. At 1 Hz the car drives east at 8 m/s,
    stands 30 s at x = 99 (1 m before the line), then turns north. The fixes carry
    white noise (2.5 m) and a receiver bias of 3 m east, 1.5 m north: the stop's fixes
    lie past the node, towards the cross road."""
    lon, lat = lonlat([100.0], [0.0])
    nodes = pd.DataFrame({"node_id": [1], "lon": lon, "lat": lat, "give_way": [True]})
    g = make_graph(
        [
            (0, 0, 1, [(0, 0), (100, 0)], False),
            (1, 1, 2, [(100, 0), (200, 0)], False),
            (2, 1, 3, [(100, 0), (100, 150)], False),
        ],
        nodes,
    )
    rng = np.random.default_rng(seed)
    x = np.r_[np.arange(0.0, 99.0, 8.0), np.full(30, 99.0), np.full(15, 100.0)]
    y = np.r_[np.zeros(13 + 30), 4.0 + 8.0 * np.arange(15)]
    t = np.arange(len(x), dtype=float)
    xs = x + 3.0 + rng.normal(0, 2.5, len(x))
    ys = y + 1.5 + rng.normal(0, 2.5, len(x))
    standing = np.r_[np.zeros(13, bool), np.ones(30, bool), np.zeros(15, bool)]
    return g, make_trace(xs, ys, t=t), standing


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_stop_at_a_give_way_is_placed_before_it(seed):
    g, tr, standing = _give_way_stop(seed)
    approach = edge_of(g, 0, 1)
    res = match_trace(g, tr)
    m = res.matched
    assert res.route["edge_id"].tolist() == [approach, edge_of(g, 1, 3)]
    on = m["edge_id"].to_numpy()[standing] == approach
    # the smooth fit may creep off a second before the car leaves: one fix of 30
    assert on[:-1].all()
    off = m["offset_m"].to_numpy()[standing][on]
    assert np.abs(off - 99.0).max() <= 1.5
    # the rule is what does it: without it the biased stop lies past the node
    bare = match_trace(g, tr, MatchConfig(stop_snap_m=0.0)).matched
    assert (bare["edge_id"].to_numpy()[standing] != approach).mean() >= 0.5


def test_no_stop_is_matched_out_and_back_onto_a_cross_road(tmp_path):
    # simulated seed 7 at 1 Hz: in drive_001 the car waits 27 s about 7 m before a
    # junction, the GPS bias towards the cross road. With a 40 m U-turn penalty the
    # 27 fixes' emissions paid for a step onto the cross road and a mid-edge U-turn
    # back (docs/match.md, "uturn_penalty_m"); no run of fixes may leave the true route
    from mapfeat.graph import build_graph
    from mapfeat.io import read_gps
    from mapfeat.match.simeval import score_simulated_drive
    from mapfeat.simulate import SimConfig, simulate

    simulate(tmp_path, SimConfig(minutes=8, drives=3, frames=False, seed=7))
    graph = build_graph(tmp_path / "town.osm")
    m = Matcher(graph)
    for drive in sorted(p.name for p in (tmp_path / "drives").iterdir()):
        df, _ = read_gps(tmp_path / "drives" / drive / "gps.csv")
        sc = score_simulated_drive(graph, m.match(df), tmp_path, drive)
        off = (sc["true_edge"] >= 0) & sc["matched"] & sc["s_err_m"].isna()
        runs = np.diff(np.flatnonzero(np.diff(np.r_[0, off.to_numpy().astype(int), 0])))[::2]
        assert runs.max(initial=0) < 5, (drive, runs.max())


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_lone_jump_at_10_hz_keeps_the_path_on_its_carriageway(seed):
    # a motorway: two one-way carriageways 17 m apart; the car drives east at 23 m/s,
    # 10 Hz, 2.5 m noise, search radius 25 m (accuracy 3 m). One multipath fix lands
    # 28 m north, 11 m from the westbound carriageway and out of reach of its own. The
    # lone-jump rule takes it out of the HMM; without it the path had to pass through
    # the westbound edge there, and with no way back it stayed there or broke (the
    # simulated motorway at 10 Hz: 93 fixes matched 100 m away)
    g = make_graph([(0, 0, 1, [(0, 0), (1500, 0)], True), (1, 2, 3, [(1500, 17), (0, 17)], True)])
    rng = np.random.default_rng(seed)
    t = np.arange(0, 50, 0.1)
    xs = 100 + 23 * t + rng.normal(0, 2.5, len(t))
    ys = rng.normal(0, 2.5, len(t))
    ys[200] = 28.0
    tr = make_trace(xs, ys, t=t)
    tr["accuracy_m"] = 3.0
    res = match_trace(g, tr)
    assert res.stats["segments"] == 1
    assert res.route["edge_id"].tolist() == [0]
    assert (res.matched["edge_id"] == 0).all()
    bare = match_trace(g, tr, MatchConfig(outlier_fix_max_dt_s=0.0))
    assert (bare.matched["edge_id"] == 0).mean() < 0.9


def test_crop_within_a_pool_is_the_plain_crop():
    # a 30 x 30 grid of 20 m streets; a window's crop taken within the crop of a larger
    # box (its batch) must be the very same edges as the crop over every edge
    from mapfeat.match.routing import LineGraph

    roads, n, k = [], 30, 0
    for i in range(n):
        for j in range(n):
            a = i * n + j
            if j + 1 < n:
                roads.append((k, a, a + 1, [(20 * j, 20 * i), (20 * j + 20, 20 * i)], False))
                k += 1
            if i + 1 < n:
                roads.append((k, a, a + n, [(20 * j, 20 * i), (20 * j, 20 * i + 20)], False))
                k += 1
    lines = LineGraph.from_graph(make_graph(roads), 80.0)
    rng = np.random.default_rng(0)
    batch = rng.choice(lines.n_edges // 12, 40, replace=False)  # the lower rows
    pool = lines.pool(batch, 60.0)
    assert pool is not None and len(pool.edges) < lines.n_edges
    for _ in range(20):
        window = rng.choice(batch, 6, replace=False)
        margin = float(rng.uniform(0, 60))
        np.testing.assert_array_equal(lines.crop(window, margin, pool), lines.crop(window, margin))
    # a pool that would hold most of the graph is not made
    assert lines.pool(batch, 1e6) is None


# ------------------------------------------------------------------ dead reckoning
def _can(t, speed_kmh, steering_deg=None):
    ts = pd.to_datetime(np.round(np.asarray(t) * 1e6).astype(np.int64), unit="us", utc=True)
    df = pd.DataFrame({"ts": ts, "speed_kmh": np.broadcast_to(speed_kmh, len(t)) + 0.0})
    if steering_deg is not None:
        df["steering_deg"] = np.broadcast_to(steering_deg, len(t)) + 0.0
    return df


def test_dead_reckoning_integrates_speed_and_steering():
    from mapfeat.match.odometry import dead_reckoning

    # 36 km/h with the steering wheel at 90 degrees: road wheels at pi/2 / 15 rad, so the
    # bicycle model turns at 10 * tan(pi / 30) / 2.7 rad/s
    t = np.arange(0, 10.001, 0.1)
    fix_t = np.arange(0.5, 10, 1.0)
    dr = dead_reckoning(fix_t, t, np.full(len(t), 36.0), np.full(len(t), 90.0))
    assert np.allclose(dr.odo - dr.odo[0], 10.0 * (fix_t - fix_t[0]))
    rate = 10.0 * math.tan(math.pi / 30) / 2.7
    assert np.allclose(dr.yaw - dr.yaw[0], rate * (fix_t - fix_t[0]))
    assert (np.diff(dr.odo_gap) == 0).all() and (np.diff(dr.yaw_gap) == 0).all()
    # a silent bus from 3.9 s to 6 s: the steps between fixes that touch it are unknown
    keep = (t < 4.0) | (t >= 6.0)
    dr = dead_reckoning(fix_t, t[keep], np.full(keep.sum(), 36.0))
    unknown = np.diff(dr.odo_gap) != 0
    assert unknown.tolist() == [
        bool(b > 3.9 and a < 6.0) for a, b in zip(fix_t[:-1], fix_t[1:], strict=True)
    ]
    ok = ~unknown
    assert np.allclose(np.diff(dr.odo)[ok], 10.0)
    assert dr.yaw is None
    # fixes outside the bus's span: nothing known around them
    dr = dead_reckoning(np.array([-1.0, 0.5, 1.5, 11.0, 12.0]), t, np.full(len(t), 36.0))
    assert (np.diff(dr.odo_gap) != 0).tolist() == [True, False, True, True]
    # an unreadable CAN time is no sample; the others still count
    tn = t.copy()
    tn[30] = np.nan
    dr = dead_reckoning(fix_t, tn, np.full(len(t), 36.0))
    assert np.allclose(dr.odo - dr.odo[0], 10.0 * (fix_t - fix_t[0]))
    # the GPS's own speed without a bus: the trapezoid rule on the fixes
    dr = dead_reckoning(np.array([0.0, 1.0, 3.0]), gps_speed_kmh=np.array([0.0, 36.0, 36.0]))
    assert np.allclose(dr.odo, [0.0, 5.0, 25.0])
    assert dead_reckoning(fix_t) is None


def _stop_and_go(seed, lag_s, minutes=8.0):
    """A car that stops and starts every 40-70 s (speeds up to 8-16 m/s), its CAN
    stamped ``lag_s`` late, and its along-route position as the GPS gives it: a
    Gauss-Markov bias (2 m, 60 s) plus 1 m of white noise, 1 Hz. Returns the fix
    times, the positions and the CAN odometer."""
    from mapfeat.match.odometry import can_odometer

    rng = np.random.default_rng(seed)
    tc = np.arange(0.0, minutes * 60.0, 0.1)
    v = np.zeros(len(tc))
    t0 = 0.0
    while t0 < tc[-1]:
        dur, top = rng.uniform(40.0, 70.0), rng.uniform(8.0, 16.0)
        tau = (tc - t0) / dur
        on = (tau >= 0) & (tau < 1)
        v[on] = top * np.sin(np.pi * tau[on]) ** 2  # one start, one stop
        t0 += dur + rng.uniform(0.0, 10.0)
    s_true = np.r_[0.0, np.cumsum(0.5 * (v[1:] + v[:-1]) * 0.1)]
    t = np.arange(5.0, tc[-1] - 5.0, 1.0)
    bias = np.zeros(len(t))
    phi = math.exp(-1.0 / 60.0)
    for i in range(1, len(t)):
        bias[i] = phi * bias[i - 1] + rng.normal(0.0, 2.0 * math.sqrt(1 - phi * phi))
    s = np.interp(t, tc, s_true) + bias + rng.normal(0.0, 1.0, len(t))
    return t, s, can_odometer(tc + lag_s, v * 3.6)


@pytest.mark.parametrize("lag_s", [0.0, 0.6, -0.4])
def test_can_clock_offset_is_found_from_the_positions(lag_s):
    from mapfeat.match.odometry import can_clock_offset

    for seed in range(3):
        t, s, odo = _stop_and_go(seed, lag_s)
        got = can_clock_offset(odo, t, s, np.zeros(len(t), dtype=np.int64), 2.0)
        assert got == pytest.approx(lag_s, abs=0.15)
    # at one steady speed a lag is only a shift of the start: nothing to find
    from mapfeat.match.odometry import can_odometer

    tc = np.arange(0.0, 300.0, 0.1)
    odo = can_odometer(tc + 0.5, np.full(len(tc), 36.0))
    t = np.arange(5.0, 290.0)
    s = 10.0 * t + np.random.default_rng(0).normal(0.0, 1.0, len(t))
    assert can_clock_offset(odo, t, s, np.zeros(len(t), dtype=np.int64), 2.0) is None
    # a lag beyond the range searched is not reported as its end
    t, s, odo = _stop_and_go(0, 3.0)
    assert can_clock_offset(odo, t, s, np.zeros(len(t), dtype=np.int64), 1.0) is None


def _sim_drive_with_can(tmp_path):
    """The simulator's 4-minute drive of seed 3: graph, drive id, GPS trace, CAN log."""
    from mapfeat.graph import build_graph
    from mapfeat.io import read_can, read_gps
    from mapfeat.simulate import SimConfig, simulate

    simulate(tmp_path, SimConfig(minutes=4, drives=1, frames=False, seed=3))
    graph = build_graph(tmp_path / "town.osm")
    (drive,) = sorted(p.name for p in (tmp_path / "drives").iterdir())
    df, _ = read_gps(tmp_path / "drives" / drive / "gps.csv")
    can, _ = read_can(tmp_path / "drives" / drive / "can.csv")
    return graph, drive, df, can


def test_simulated_drive_with_a_late_can_clock(tmp_path):
    # the CAN stamped 0.8 s late (or 0.6 s early) against the GPS: read as it is, the
    # odometer lags the car by v * 0.8 s and the along-route error nearly triples; the
    # offset estimated from the positions restores it
    from mapfeat.match.simeval import score_simulated_drive

    graph, drive, df, can = _sim_drive_with_can(tmp_path)
    err = {}
    for lag in (0.0, 0.8, -0.6):
        c = can.assign(ts=pd.to_datetime(can["ts"], utc=True) + pd.Timedelta(seconds=lag))
        for est in (True, False):
            res = Matcher(graph, MatchConfig(can_offset_max_s=2.0 if est else 0.0)).match(df, c)
            sc = score_simulated_drive(graph, res, tmp_path, drive)
            sc = sc[sc["true_edge"] >= 0]
            err[lag, est] = float(sc["s_err_m"].abs().mean())
            if est:
                assert res.stats["can_clock_offset"] == pytest.approx(lag, abs=0.15)
                assert sc["correct"].mean() >= 0.98
            else:
                assert "can_clock_offset" not in res.stats
    for lag in (0.8, -0.6):
        assert err[lag, True] < 0.6 * err[lag, False]
        assert err[lag, True] < 1.15 * err[0.0, False]


def _l_drive(seed, bias=(3.0, 0.0)):
    """An L of two one-way streets (east 300 m, then north 300 m) driven at 10 m/s from
    x = 20, 1 Hz fixes with a constant GPS bias and 0.7 m white noise; the CAN log at
    10 Hz. Returns the graph, the trace, the CAN log and the true along-route s."""
    g = make_graph([(0, 0, 1, [(0, 0), (300, 0)], True), (1, 1, 2, [(300, 0), (300, 300)], True)])
    rng = np.random.default_rng(seed)
    t = np.arange(0, 56.0)
    s = 20.0 + 10.0 * t
    x = np.minimum(s, 300.0) + bias[0] + rng.normal(0, 0.7, len(t))
    y = np.maximum(s - 300.0, 0.0) + bias[1] + rng.normal(0, 0.7, len(t))
    can_t = np.arange(-1.0, 57.0, 0.1)
    return g, make_trace(x, y, t=t), _can(can_t, 36.0), s


def _along(g, matched):
    e = matched["edge_id"].to_numpy(dtype=np.int64)
    return np.where(e == edge_of(g, 0, 1), 0.0, 300.0) + matched["offset_m"].to_numpy()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_odometer_sees_the_bias_along_the_road_after_a_turn(seed):
    # the 3 m bias is along the road on the east leg: the fixes alone cannot tell it
    # from the car being 3 m ahead. After the turn it lies across the road, where the
    # fixes see it, and the odometer carries that back along the route
    g, tr, can, s_true = _l_drive(seed)
    east = s_true < 290
    bare = match_trace(g, tr, MatchConfig(odometry=False))
    err_bare = np.abs(_along(g, bare.matched) - s_true)[east].mean()
    res = match_trace(g, tr, can=can)
    err = np.abs(_along(g, res.matched) - s_true)[east].mean()
    assert err_bare > 2.0
    assert err < 0.4 * err_bare, (err_bare, err)
    assert res.route["edge_id"].tolist() == bare.route["edge_id"].tolist()
    # the GPS's own speed is an odometer too
    spd = match_trace(g, tr.assign(speed_kmh=36.0))
    assert np.abs(_along(g, spd.matched) - s_true)[east].mean() < 1.5
    # CAN that does not overlap the trace says nothing: the fixes alone decide
    far = can.assign(ts=can["ts"] + pd.Timedelta(hours=1))
    pd.testing.assert_frame_equal(match_trace(g, tr, can=far).matched, bare.matched)
    with pytest.raises(InputError, match="speed_kmh"):
        match_trace(g, tr, can=can.drop(columns="speed_kmh"))


def test_odometry_can_be_switched_off_and_is_a_bool():
    g, tr, can, _ = _l_drive(0)
    off = match_trace(g, tr, MatchConfig(odometry=False), can=can)
    pd.testing.assert_frame_equal(
        off.matched, match_trace(g, tr, MatchConfig(odometry=False)).matched
    )
    with pytest.raises(ConfigError, match="odometry"):
        MatchConfig(odometry=1)
    with pytest.raises(ConfigError, match="gps_bias_tau_s"):
        MatchConfig(gps_bias_tau_s=0.0)


@pytest.mark.slow
def test_simulated_drive_with_can_is_placed_on_the_true_edge(tmp_path):
    # the simulator's CAN (wheel speed and steering, 10 Hz): dead reckoning takes the
    # 4-minute drive of seed 3 from 0.96 to 0.99 on the true edge (five 8-minute seeds:
    # 0.973 -> 0.991, docs/match.md)
    from mapfeat.match.simeval import score_simulated_drive

    graph, drive, df, can = _sim_drive_with_can(tmp_path)
    m = Matcher(graph)
    known = {}
    for name, c in (("gps", None), ("can", can)):
        sc = score_simulated_drive(graph, m.match(df, c), tmp_path, drive)
        known[name] = sc[sc["true_edge"] >= 0]
    assert known["can"]["correct"].mean() >= 0.985
    assert known["can"]["correct"].mean() >= known["gps"]["correct"].mean() + 0.02
    assert known["can"]["s_err_m"].abs().mean() < 0.6 * known["gps"]["s_err_m"].abs().mean()
    sure = known["can"][known["can"]["matched"] & (known["can"]["prob"] >= 0.9)]
    assert sure["correct"].mean() >= 0.9
    # prob says more than the drive's hit rate alone: its Brier score beats the
    # constant forecast's. The HMM posterior of the chosen candidate did not (0.042
    # against 0.036 from the GPS alone, 0.026 against 0.012 with CAN): near a node it
    # splits between the two edges of one road, whichever the placement chose
    for k in known.values():
        k = k[k["matched"]]
        hit = k["correct"].to_numpy(dtype=float)
        brier = float(np.mean((k["prob"].to_numpy() - hit) ** 2))
        assert brier < hit.mean() * (1 - hit.mean()), (brier, hit.mean())


@pytest.mark.slow
def test_a_10_hz_drive_with_can_trusts_the_odometer_per_second(tmp_path):
    # an integrated wheel speed drifts as a random walk in time, so a 0.1-s step carries
    # a tenth of a 1-s step's variance. Charged per step instead (the earlier model), a
    # 10 Hz odometer counts as sqrt(10) times noisier than it is and the GPS bias leaks
    # into the placement: on this drive 0.975 on the true edge and 0.84 m along the route
    # (0.983 and 0.70 m with the odometer's noise per second)
    from mapfeat.graph import build_graph
    from mapfeat.io import read_can, read_gps
    from mapfeat.match.simeval import score_simulated_drive
    from mapfeat.simulate import SimConfig, simulate

    simulate(tmp_path, SimConfig(minutes=4, drives=1, frames=False, seed=3, gps_hz=10.0))
    graph = build_graph(tmp_path / "town.osm")
    (drive,) = sorted(p.name for p in (tmp_path / "drives").iterdir())
    df, _ = read_gps(tmp_path / "drives" / drive / "gps.csv")
    can, _ = read_can(tmp_path / "drives" / drive / "can.csv")
    sc = score_simulated_drive(graph, Matcher(graph).match(df, can), tmp_path, drive)
    sc = sc[sc["true_edge"] >= 0]
    assert sc["correct"].mean() >= 0.98
    assert sc["s_err_m"].abs().mean() < 0.77


def test_match_store_reads_the_drives_can(tmp_path):
    from mapfeat.match import match_store
    from mapfeat.store import Store

    g, tr, can, s_true = _l_drive(1)
    can["steering_deg"] = 0.0  # the can table's schema needs it; straight legs
    gdir = g.save(tmp_path / "graph")
    store = Store(tmp_path / "store")
    store.write("gps", "d1", tr, {"fingerprint": "gps-1"})
    store.write("can", "d1", can, {"fingerprint": "can-1"})
    (row,) = match_store(store.root, gdir, workers=1)
    assert row["status"] == "ok"
    got = store.read("matched", "d1").drop(columns="drive_id")
    want = Matcher(g).match(tr, can).matched
    np.testing.assert_allclose(got["offset_m"], want["offset_m"])
    assert np.abs(_along(g, got) - s_true)[s_true < 290].mean() < 1.5
    assert match_store(store.root, gdir, workers=1)[0]["status"] == "skipped"
    store.write("can", "d1", can.assign(speed_kmh=35.0), {"fingerprint": "can-2"})
    assert match_store(store.root, gdir, workers=1)[0]["status"] == "ok"  # new CAN


def test_cli_single_trace_with_can(tmp_path, capsys):
    from mapfeat.cli import main

    g, tr, can, s_true = _l_drive(2)
    gdir = g.save(tmp_path / "graph")
    csv, can_csv = tmp_path / "trace.csv", tmp_path / "can.csv"
    tr.assign(ts=tr["ts"].astype("int64") / 1e6).to_csv(csv, index=False)
    can.assign(ts=can["ts"].astype("int64") / 1e6, steering_deg=0.0).to_csv(can_csv, index=False)
    out = tmp_path / "out"
    args = ["match", "--graph", str(gdir), "--gps", str(csv), "--out", str(out)]
    assert main(args + ["--can", str(can_csv)]) == 0
    m = pd.read_parquet(out / "matched.parquet")
    assert np.abs(_along(g, m) - s_true)[s_true < 290].mean() < 1.5
    rc = main(["match", "--graph", str(gdir), "--store", str(tmp_path / "s"), "--can", "x.csv"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "--can" in err[-1]


# ----------------------------------------------------------------- parked, GPS elsewhere
def _parked_walk(seed, walk_m=150.0):
    """A two-way street east (0..800 m) with a side street north at x = 400 (to y =
    300). The car drives east at 10 m/s and parks at x = 400; the logger is carried up
    the side street at 1.3 m/s, waits 5 min and comes back; the car drives on east.
    1 Hz, 2 m GPS noise. Returns the graph, the fixes (x, y, m), the trace and the
    masks of the walk's fixes and of the drive's (the rest stand)."""
    g = make_graph(
        [
            (0, 0, 1, [(0, 0), (400, 0)], False),
            (1, 1, 2, [(400, 0), (800, 0)], False),
            (2, 1, 3, [(400, 0), (400, 300)], False),
        ]
    )
    rng = np.random.default_rng(seed)
    drive_in = np.column_stack([np.arange(20.0, 400.0, 10.0), np.zeros(38)])
    stand = np.full((20, 2), [400.0, 0.0])
    k = int(walk_m / 1.3)
    up = np.column_stack([np.full(k, 406.0), np.linspace(0.0, walk_m, k)])  # on the kerb
    wait = np.full((300, 2), [406.0, walk_m])
    drive_out = np.column_stack([np.arange(410.0, 780.0, 10.0), np.zeros(37)])
    parts = [drive_in, stand, up, wait, up[::-1], stand, drive_out]
    xy = np.concatenate(parts) + rng.normal(0.0, 2.0, (sum(len(p) for p in parts), 2))
    walk = np.zeros(len(xy), dtype=bool)
    a = len(drive_in) + len(stand)
    walk[a : a + 2 * k + 300] = True
    drive = np.zeros(len(xy), dtype=bool)
    drive[: len(drive_in)] = drive[-len(drive_out) :] = True
    return g, xy, make_trace(xy[:, 0], xy[:, 1]), walk, drive


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_parked_car_is_not_driven_where_its_logger_walked(seed):
    g, _, tr, walk, _ = _parked_walk(seed)
    side = {edge_of(g, 1, 3), edge_of(g, 3, 1)}
    res = Matcher(g).match(tr)
    assert not side & set(res.route["edge_id"].tolist())
    assert res.stats["parked"] >= 0.95 * walk.sum()
    # the walk's fixes are placed at the stop, on the main street
    m = res.matched[walk]
    assert not side & set(m["edge_id"].dropna().astype(int).tolist())
    e01, e12 = edge_of(g, 0, 1), edge_of(g, 1, 2)
    e = m["edge_id"].to_numpy(dtype=np.int64)
    assert set(e.tolist()) <= {e01, e12}
    x = np.where(e == e01, 0.0, 400.0) + m["offset_m"].to_numpy()
    assert np.abs(x - 400.0).max() < 10.0
    # without the rule the route goes up the side street and back
    off = Matcher(g, MatchConfig(excursion_min_s=0.0)).match(tr)
    assert side <= set(off.route["edge_id"].tolist())
    assert off.stats["parked"] == 0


def test_the_can_says_whether_the_car_itself_went():
    # the same fixes, with a CAN log: standing still through the walk, the walk is left
    # out as without CAN; the wheels turning all the way (a slow round trip of the car
    # itself, up the side street and back), the route keeps the side street
    g, xy, tr, walk, drive = _parked_walk(0)
    side = {edge_of(g, 1, 3), edge_of(g, 3, 1)}
    t = np.arange(len(xy), dtype=float)
    tc = np.arange(0.0, t[-1] + 0.01, 0.1)
    still = np.interp(tc, t, np.where(drive, 36.0, 0.0))
    # up and back at walking pace, the 5-minute wait at the top standing
    w = np.flatnonzero(walk)
    k = (len(w) - 300) // 2
    pace = np.zeros(len(xy))
    pace[w[:k]] = pace[w[-k:]] = 4.68
    moving = np.interp(tc, t, np.where(drive, 36.0, pace))
    standing = Matcher(g).match(tr, _can(tc, still))
    assert standing.stats["parked"] >= 0.95 * walk.sum()
    assert not side & set(standing.route["edge_id"].tolist())
    went = Matcher(g).match(tr, _can(tc, moving))
    assert went.stats["parked"] == 0
    assert side <= set(went.route["edge_id"].tolist())


def test_excursions_are_only_round_trips_at_a_walk():
    from mapfeat.match.observe import excursions as _excursions

    rng = np.random.default_rng(4)

    def found(x, y):
        t = np.arange(len(x), dtype=float)
        return _excursions(t, np.asarray(x, float), np.asarray(y, float), 60.0, 3.0, 50.0)

    # out 150 m on foot and back: the walk's fixes, and none of the drives'
    _, xy, _, walk, drive = _parked_walk(0)
    got = found(xy[:, 0], xy[:, 1])
    assert got[walk].mean() > 0.95 and not got[drive].any()
    # a slow vehicle (2.5 m/s) round a 2.4 km loop back to where it began: not a walk
    a = np.linspace(0.0, 2 * np.pi, 960)
    assert not found(380.0 * np.cos(a) - 380.0, 380.0 * np.sin(a)).any()
    # creeping forward in a jam (1 m/s for 3 min), never back: not a walk
    x = np.r_[
        np.arange(0.0, 300.0, 10.0), 300.0 + np.arange(180.0), 480.0 + np.arange(0, 300, 10.0)
    ]
    assert not found(x, rng.normal(0.0, 2.0, len(x))).any()
    # a stop with GPS jitter only: nothing left out
    x = np.r_[np.arange(0.0, 300.0, 10.0), np.full(300, 300.0), np.arange(310.0, 600.0, 10.0)]
    assert not found(x + rng.normal(0.0, 3.0, len(x)), rng.normal(0.0, 3.0, len(x))).any()


def test_a_car_found_where_it_stood_after_a_gap_keeps_its_edge():
    # a two-way street; the car stops at x = 250 and the log pauses twice for 5 min
    # (beyond max_gap_s): three segments, and the car stays on the same directed edge
    # across both gaps (the middle segment is only standing fixes, either direction
    # of the street fits them alone)
    g = make_graph([(0, 0, 1, [(0, 0), (500, 0)], False)])
    rng = np.random.default_rng(3)
    x = np.r_[
        np.arange(20.0, 250.0, 10.0),
        np.full(10, 250.0),
        np.full(10, 250.0),
        np.full(10, 250.0),
        np.arange(260.0, 480.0, 10.0),
    ]
    t = np.arange(len(x), dtype=float)
    n0 = len(np.arange(20.0, 250.0, 10.0)) + 10
    t[n0:] += 300.0
    t[n0 + 10 :] += 300.0
    tr = make_trace(x + rng.normal(0, 2.0, len(x)), rng.normal(0, 2.0, len(x)), t=t)
    res = Matcher(g).match(tr)
    assert res.matched["segment"].nunique() == 3
    r = res.route
    ends = [
        (int(r[r.segment == s].edge_id.iloc[0]), int(r[r.segment == s].edge_id.iloc[-1]))
        for s in range(3)
    ]
    east = edge_of(g, 0, 1)
    assert all(e == east for pair in ends for e in pair)


# ------------------------------------------------------- the GPS's own steps as odometer
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_dense_trace_without_can_carries_the_bias_across_a_turn(seed):
    # the L of two one-way streets at 10 Hz, no CAN, no speed column; the GPS is 3 m
    # north of the car throughout: across the east street, along the north one. The
    # fit's own steps as the odometer carry the bias seen across the first street into
    # the position along the second
    g = make_graph([(0, 0, 1, [(0, 0), (300, 0)], True), (1, 1, 2, [(300, 0), (300, 300)], True)])
    rng = np.random.default_rng(seed)
    t = np.arange(0, 50.0, 0.1)
    s = 20.0 + 10.0 * t
    x = np.minimum(s, 300.0) + rng.normal(0, 1.0, len(t))
    y = np.maximum(s - 300.0, 0.0) + 3.0 + rng.normal(0, 1.0, len(t))
    tr = make_trace(x, y, t=t)
    north = s > 330.0
    err = {}
    for v in (0.0, 0.5):
        res = Matcher(g, MatchConfig(gps_odometer_max_dt_s=v, sigma_z=3.0)).match(tr)
        err[v] = np.abs(_along(g, res.matched) - s)[north].mean()
    assert err[0.0] > 2.5  # the bias, read as the car being ahead
    assert err[0.5] < 1.5 and err[0.5] < 0.5 * err[0.0]
    # at 1 Hz (median step 1 s) the rule is off by default: the same output as off
    tr1 = make_trace(x[::10], y[::10], t=t[::10])
    a = Matcher(g).match(tr1).matched
    b = Matcher(g, MatchConfig(gps_odometer_max_dt_s=0.0)).match(tr1).matched
    pd.testing.assert_frame_equal(a, b)


def test_normal_equations_solve_the_weighted_least_squares_problem():
    # the along-route fit sums its normal equations row pair by row pair: against the
    # dense weighted least squares of the same rows, with a banded part (3 unknowns per
    # fix, rows linking fix i and i + 1), two global unknowns and a row naming one
    # column twice
    from mapfeat.match.odometry import _Normal

    rng = np.random.default_rng(5)
    n, P = 40, 3
    nl, ng = n * P, 2
    f = np.arange(n) * P
    fa, fb = f[:-1], f[1:]
    eqs = _Normal(nl, ng, 2 * P - 1)
    A, b, w = [], [], []

    def add(cols_vals, rhs, wt, m):
        eqs.add(cols_vals, rhs, wt, m)
        rows = np.zeros((m, nl + ng))
        for c, v in cols_vals:
            np.add.at(rows, (np.arange(m), np.broadcast_to(c, (m,))), np.broadcast_to(v, (m,)))
        A.append(rows)
        b.append(np.broadcast_to(rhs, (m,)))
        w.append(np.broadcast_to(wt, (m,)))

    r = rng.normal
    add([(f, r(size=n)), (f + 1, 1.0), (nl, r(size=n))], r(size=n), rng.uniform(0.5, 2, n), n)
    add([(f, r(size=n)), (f + 2, 1.0), (nl, r(size=n))], r(size=n), 1.0, n)
    add([(fb, 1.0), (fa, -1.0), (nl + 1, r(size=n - 1)), (fa + 2, r(size=n - 1))], r(), 3.0, n - 1)
    add([(fb + 1, 1.0), (fa + 1, -0.9)], 0.0, 2.0, n - 1)
    add([(fb + 2, 1.0), (fa + 2, -0.9), (fb + 2, 0.5)], 0.0, 2.0, n - 1)  # fb + 2 twice
    add([(1, 1.0)], 0.3, 1.0, 1)
    add([(nl + 1, 1.0)], 1.0, 400.0, 1)
    add([(nl, 1.0), (nl + 1, 0.5)], 0.2, 9.0, 1)
    A, b, w = np.vstack(A), np.concatenate(b), np.sqrt(np.concatenate(w))
    want = np.linalg.lstsq(A * w[:, None], b * w, rcond=None)[0]
    np.testing.assert_allclose(eqs.solve(), want, rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------- break reasons
def _reasons(res):
    """break_reason per segment, from the matched table."""
    m = res.matched
    return [
        None if pd.isna(v) else v for v in m.groupby("segment")["break_reason"].first().tolist()
    ]


def test_break_reason_gap_and_speed():
    g = make_graph([(0, 0, 1, [(0, 0), (3000, 0)], True)])
    x = np.r_[np.arange(0, 100, 10.0), np.arange(1000, 1100, 10.0)]
    # 900 m in 1 s: a route exists, but not at 55 m/s
    t = np.r_[np.arange(10.0), 10.0 + np.arange(10.0)]
    res = match_trace(g, make_trace(x, np.zeros(len(x)), t=t))
    assert _reasons(res) == [None, "speed"]
    assert res.matched["break_reason"].dtype == "string"
    # the same jump 10 minutes later: a time gap
    t = np.r_[np.arange(10.0), 600.0 + np.arange(10.0)]
    res = match_trace(g, make_trace(x, np.zeros(len(x)), t=t))
    assert _reasons(res) == [None, "gap"]
    # a gap where the car stood still: a new segment, reason gap
    x2 = np.r_[np.arange(0, 100, 10.0), np.arange(90, 190, 10.0)]
    res = match_trace(g, make_trace(x2, np.zeros(len(x2)), t=t))
    assert _reasons(res) == [None, "gap"]


def test_break_reason_unroutable_and_no_candidate():
    # two roads 400 m apart that do not meet
    g = make_graph([(0, 0, 1, [(0, 0), (500, 0)], True), (1, 2, 3, [(0, 400), (500, 400)], True)])
    xa = np.arange(0, 200, 10.0)
    xb = np.arange(200, 400, 10.0)
    tr = make_trace(np.r_[xa, xb], np.r_[np.zeros(len(xa)), np.full(len(xb), 400.0)], dt=2.0)
    res = match_trace(g, tr)
    assert _reasons(res) == [None, "unroutable"]
    # the car leaves the graph between the two: fixes 200 m from any road
    mid = np.full(5, 200.0)
    tr = make_trace(
        np.r_[xa, np.full(5, 1500.0), xb],
        np.r_[np.zeros(len(xa)), mid, np.full(len(xb), 400.0)],
        dt=2.0,
    )
    res = match_trace(g, tr)
    assert _reasons(res) == [None, "no_candidate"]
    assert res.matched["break_reason"].iloc[: len(xa)].isna().all()


# --------------------------------------------------------------------------- CAN checks
@pytest.fixture(scope="module")
def sim_can(tmp_path_factory):
    """The 4-minute simulated drive with its CAN, matched with the CAN as logged and
    without it (the references of the CAN checks)."""
    from mapfeat.match.simeval import score_simulated_drive

    tmp = tmp_path_factory.mktemp("simcan")
    graph, drive, df, can = _sim_drive_with_can(tmp)
    matcher = Matcher(graph)

    def error(res):
        sc = score_simulated_drive(graph, res, tmp, drive)
        return float(sc.loc[sc["true_edge"] >= 0, "s_err_m"].abs().mean())

    good = matcher.match(df, can)
    gps = matcher.match(df)
    return types.SimpleNamespace(matcher=matcher, df=df, can=can, good=good, gps=gps, error=error)


def test_can_clock_18_s_ahead_is_found_and_corrected(sim_can):
    # the CAN stamped in GPS time (18 s ahead of UTC): read as it is, the odometer puts
    # the car 18 s of driving off; the leap-second offset is tried first
    s = sim_can
    ts = pd.to_datetime(s.can["ts"], utc=True)
    for lag in (18.0, 95.0):  # 95 s: found by the search over the whole range
        res = s.matcher.match(s.df, s.can.assign(ts=ts + pd.Timedelta(seconds=lag)))
        assert res.stats["can_clock_offset"] == pytest.approx(lag, abs=0.15)
        assert any("CAN clock offset" in w for w in res.stats["warnings"])
        assert s.error(res) < 1.1 * s.error(s.good) < s.error(s.gps)


def test_can_speed_in_m_per_s_is_converted_with_a_warning(sim_can):
    s = sim_can
    res = s.matcher.match(s.df, s.can.assign(speed_kmh=s.can["speed_kmh"] / 3.6))
    assert any("looks like m/s" in w for w in res.stats["warnings"])
    np.testing.assert_allclose(
        res.matched["offset_m"].to_numpy(), s.good.matched["offset_m"].to_numpy(), atol=1e-6
    )
    assert not s.good.stats["warnings"]


def test_a_can_log_that_does_not_fit_is_dropped(sim_can):
    # another drive's speeds (here: the drive's own, shuffled) fit no clock offset
    s = sim_can
    rng = np.random.default_rng(0)
    other = s.can.assign(speed_kmh=rng.permutation(s.can["speed_kmh"].to_numpy()))
    res = s.matcher.match(s.df, other)
    (w,) = res.stats["warnings"]
    assert w.startswith("CAN log dropped: it does not fit the GPS")
    assert "can_clock_offset" not in res.stats
    pd.testing.assert_frame_equal(res.matched, s.gps.matched)


def test_a_trace_faster_than_a_car_is_refused(straight):
    from mapfeat.errors import TraceSpeedError

    x = np.arange(0, 1000, 100.0)  # 100 m every 0.1 s: 1000 m/s
    with pytest.raises(TraceSpeedError, match=r"1,00\d m/s between fixes"):
        match_trace(straight, make_trace(x, np.zeros(len(x)), dt=0.1))
    # 100 m/s: matched, with a warning
    res = match_trace(straight, make_trace(x, np.zeros(len(x)), dt=1.0))
    assert any("faster than a car" in w for w in res.stats["warnings"])
    res = match_trace(straight, make_trace(x, np.zeros(len(x)), dt=5.0))
    assert res.stats["segments"] == 1 and not res.stats["warnings"]


# --------------------------------------------------------------------------- off the map
def test_no_fix_near_a_road_is_an_error_in_both_modes(tmp_path, graph_dir, capsys):
    from mapfeat.cli import main
    from mapfeat.match import match_store
    from mapfeat.store import Store

    # inside the graph's extent (two parallel roads 400 m apart), 200 m from both
    g = make_graph([(0, 0, 1, [(0, 0), (1000, 0)], True), (1, 2, 3, [(0, 400), (1000, 400)], True)])
    gdir = g.save(tmp_path / "g2")
    x = np.arange(100, 600, 10.0)
    tr = make_trace(x, np.full(len(x), 200.0))
    with pytest.raises(
        OffMapError, match=r"no fix within 50 m of a road of the graph \(50 fixes\)"
    ):
        match_trace(g, tr)
    csv = tmp_path / "trace.csv"
    tr.assign(ts=tr["ts"].astype("int64") / 1e6).to_csv(csv, index=False)
    out = tmp_path / "out"
    rc = main(["match", "--graph", str(gdir), "--gps", str(csv), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and not out.exists()
    assert err[-1].startswith("mapfeat match: error:") and "no fix within 50 m" in err[-1]
    store = Store(tmp_path / "store")
    store.write("gps", "00000001", tr, {"fingerprint": "gps-1"})
    rows = match_store(store.root, gdir, workers=1)
    assert rows[0]["status"] == "error" and "OffMapError" in rows[0]["reason"]
    assert "no fix within 50 m" in rows[0]["reason"]
    # far outside the graph: said before any candidate search
    lon, lat = lonlat(x + 50_000, np.zeros(len(x)))
    with pytest.raises(OffMapError, match="outside the road graph"):
        match_trace(g, tr.assign(lon=lon, lat=lat))


def test_prob_drops_beyond_the_graphs_boundary():
    # a grid whose northern edge is the street at y = 500. The car drives north on the
    # street at x = 300, leaves the graph and turns east 40 m north of the edge street,
    # onto a street the graph does not hold: those fixes lie within the search radius
    # of the edge street, but a road beyond the boundary is at least as likely
    roads = [(i, i, i + 10, [(100.0 * i, 0), (100.0 * i, 500)], False) for i in range(6)]
    roads.append((20, 20, 21, [(0, 500), (500, 500)], False))
    g = make_graph(roads)
    rng = np.random.default_rng(2)
    ya = np.arange(100, 545, 10.0)
    xc = np.arange(310, 500, 10.0)
    x = np.r_[np.full(len(ya), 300.0), xc] + rng.normal(0, 2.0, len(ya) + len(xc))
    y = np.r_[ya, np.full(len(xc), 540.0)] + rng.normal(0, 2.0, len(ya) + len(xc))
    tr = make_trace(x, y)
    beyond = (np.arange(len(x)) >= len(ya)) & (y > 535)
    res = match_trace(g, tr)
    p = res.matched["prob"].to_numpy()
    assert res.matched["edge_id"].notna().sum() > beyond.sum()
    assert np.nanmax(p[beyond]) < 0.05
    assert np.median(p[y < 450]) > 0.9  # inside the graph: as confident as before
    # a graph declared complete (boundary_prior = 0) keeps its confidence beyond it
    full = match_trace(g, tr, MatchConfig(boundary_prior=0.0))
    assert np.nanmedian(full.matched["prob"].to_numpy()[beyond]) > 0.3


# --------------------------------------------------------------------------- --config
def test_config_from_toml_sets_any_field_and_reaches_the_lineage(tmp_path, graph_dir, capsys):
    import json

    from mapfeat.cli import main
    from mapfeat.match._cli import read_config

    toml = tmp_path / "match.toml"
    toml.write_text(
        "[emission]\nsigma_z = 7.5\n[transition]\nbeta = 5.0\n"
        "[odometry]\nenabled = false\n[can]\noffset_prior_s = [0.0]\n"
    )
    cfg = read_config(toml)
    assert cfg.emission.sigma_z == 7.5 and cfg.transition.beta == 5.0
    assert cfg.odometry.enabled is False and cfg.can.offset_prior_s == (0.0,)
    assert cfg == MatchConfig(sigma_z=7.5, beta=5.0, odometry=False, offset_prior_s=[0.0])
    assert MatchConfig.from_dict(cfg.to_dict()) == cfg
    x = np.arange(100, 600, 10.0)
    tr = make_trace(x, np.full(len(x), -2.0))
    csv = tmp_path / "trace.csv"
    tr.assign(ts=tr["ts"].astype("int64") / 1e6).to_csv(csv, index=False)
    out = tmp_path / "out"
    argv = ["match", "--graph", str(graph_dir), "--gps", str(csv), "--out", str(out)]
    assert main([*argv, "--config", str(toml)]) == 0
    lineage = json.loads((out / "lineage.json").read_text())
    assert lineage["params"]["emission"]["sigma_z"] == 7.5
    assert lineage["params"]["odometry"]["enabled"] is False
    assert lineage["config_file"] == str(toml)
    err = capsys.readouterr().err
    assert "50 fixes, 50 matched (100%), 1 segment(s)" in err
    # an unknown key or section, or a bad value: one line, non-zero exit
    for text, says in (
        ("[emission]\nsigma = 3\n", "unknown setting emission.sigma"),
        ("[emissions]\nsigma_z = 3\n", "unknown section [emissions]"),
        ("[candidates]\nk = 0\n", "CandidateConfig.k must be > 0"),
        ("[emission\n", "not TOML"),
    ):
        toml.write_text(text)
        rc = main([*argv, "--config", str(toml)])
        lines = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(lines) == 1 and says in lines[0] and str(toml) in lines[0]
    with pytest.raises(ConfigError, match="unknown parameter 'sigma'"):
        MatchConfig(sigma=3.0)


# --------------------------------------------------------------------------- lattice API
def test_lattice_step_by_step_gives_the_offline_decoding():
    # the pieces an online (fixed-lag) matcher calls, one fix at a time, reproduce the
    # offline lattice's Viterbi path on a trace every fix of which is a step
    from mapfeat.match.hmm import viterbi
    from mapfeat.match.observe import observe

    g = make_graph(
        [
            (0, 0, 1, [(0, 0), (300, 0)], False),
            (1, 1, 2, [(300, 0), (300, 300)], False),
            (2, 1, 3, [(300, 0), (600, 0)], False),
        ]
    )
    rng = np.random.default_rng(4)
    x = np.r_[np.arange(20, 300, 15.0), np.full(15, 300.0)] + rng.normal(0, 3, 34)
    y = np.r_[np.zeros(19), np.arange(15, 240, 15.0)] + rng.normal(0, 3, 34)
    cfg = MatchConfig(thin_factor=0.0, stop_radius_factor=0.0, sigma_z=4.0)
    matcher = Matcher(g, cfg)
    tr = make_trace(x, y, dt=2.0)
    obs = observe(g, tr, None, cfg)
    dec = matcher.lattice.decode(obs)
    lat = matcher.lattice
    fx = obs.fixes
    layers = [lat.layer(fx.x[i], fx.y[i], fx.radius[i]) for i in range(fx.m)]
    k = max(la.edge.shape[1] for la in layers)
    emit = np.full((fx.m, k), -np.inf)
    trans = np.full((fx.m - 1, k, k), -np.inf)
    for i, la in enumerate(layers):
        emit[i, : la.edge.shape[1]] = lat.emission(la.dist, obs.sigma, near=True)[0]
        if i:
            gc, bound = lat.bounds(fx.x[i] - fx.x[i - 1], fx.y[i] - fx.y[i - 1], 2.0)
            score, _ = lat.transition(layers[i - 1], la, gc, bound, dec.beta)
            ka, kb = layers[i - 1].edge.shape[1], la.edge.shape[1]
            trans[i - 1, :ka, :kb] = score[0]
    state, seg = viterbi(emit, trans)
    assert (seg == 0).all()
    rows = np.arange(fx.m)
    online = [int(layers[i].edge[0, s]) for i, s in zip(rows, state, strict=True)]
    assert online == dec.layers.edge[rows, dec.state].tolist()
    # the route: straight on to node 1, then north
    assert set(online) == {0, 1}


def test_cli_prints_the_share_matched_and_warns_when_it_is_low(tmp_path, capsys):
    from mapfeat.cli import main

    g = make_graph([(0, 0, 1, [(0, 0), (1000, 0)], True), (1, 2, 3, [(0, 400), (1000, 400)], True)])
    gdir = g.save(tmp_path / "g")
    x = np.arange(100, 300, 10.0)
    y = np.where(np.arange(len(x)) < 5, 2.0, 200.0)  # 5 of 20 fixes near a road
    tr = make_trace(x, y)
    csv = tmp_path / "trace.csv"
    tr.assign(ts=tr["ts"].astype("int64") / 1e6).to_csv(csv, index=False)
    out = tmp_path / "out"
    assert main(["match", "--graph", str(gdir), "--gps", str(csv), "--out", str(out)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert any("match: 20 fixes, 5 matched (25%), 1 segment(s)" in ln for ln in err)
    assert err[-1].startswith("mapfeat match: warning: only 25% of the fixes (5 of 20)")


def test_a_dropped_can_log_is_noted_in_the_drives_lineage(tmp_path, sim_can):
    from mapfeat.match import match_store
    from mapfeat.store import Store

    s = sim_can
    gdir = s.matcher.graph.save(tmp_path / "graph")
    store = Store(tmp_path / "store")
    rng = np.random.default_rng(0)
    other = s.can.assign(speed_kmh=rng.permutation(s.can["speed_kmh"].to_numpy()))
    store.write("gps", "d1", s.df, {"fingerprint": "gps-1"})
    store.write("can", "d1", other, {"fingerprint": "can-1"})
    (row,) = match_store(store.root, gdir, workers=1)
    assert row["status"] == "ok" and row["warnings"][0].startswith("CAN log dropped")
    notes = store.manifest("matched", "d1")["notes"]
    assert len(notes) == 1 and notes[0].startswith("CAN log dropped: it does not fit")
