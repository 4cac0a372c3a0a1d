"""The compiled route distances of the lattice: known values on hand-built roads, and
the numpy path's numbers to the bit on a grid town with 1 Hz-like candidate layers."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import shapely

from mapfeat.graph import RoadGraph
from mapfeat.match import MatchConfig, Matcher, _kernels
from mapfeat.match.hmm import viterbi

LON0, LAT0 = 8.5, 47.4
R = 6371008.8


def make_graph(roads):
    """Graph from ``(edge_id, u, v, [(x, y), ...], oneway)`` rows in local metres."""
    rows = []
    for eid, u, v, pts, oneway in roads:
        x = np.array([p[0] for p in pts], dtype=float)
        y = np.array([p[1] for p in pts], dtype=float)
        lon = LON0 + np.degrees(x / (R * math.cos(math.radians(LAT0))))
        lat = LAT0 + np.degrees(y / R)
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


@pytest.fixture
def kern():
    k = _kernels.load()
    if k is None:
        pytest.skip("numba cannot be imported here")
    return k


def _engines(monkeypatch, lattice, *args):
    """route_distances with the numpy path, then with the compiled one."""
    out = []
    for k in (None, _kernels.load()):
        monkeypatch.setattr(_kernels, "exact", lambda n, k=k: k)
        out.append(lattice.route_distances(*args))
    return out


def test_compiled_routes_known_lengths(kern, monkeypatch):
    # a two-way road of three 100 m edges 0 -> 1 -> 2 -> 3 (x = 0 .. 300 m)
    g = make_graph([(i, i, i + 1, [(100 * i, 0), (100 * i + 100, 0)], False) for i in range(3)])
    m = Matcher(g, MatchConfig())
    fwd = [int(np.flatnonzero((g.edge_u == i) & (g.edge_v == i + 1))[0]) for i in range(3)]
    back0 = int(g.edge_reverse[fwd[0]])
    L = g.edge_len_xy
    assert np.allclose(L[fwd], 100.0, rtol=0.01)  # the projection's scale
    Ef = np.array([[fwd[0], fwd[0], -1]])
    Of = np.array([[30.0, 30.0, 0.0]])
    Et = np.array([[fwd[2], back0, fwd[0]]])
    Ot = np.array([[40.0, L[back0] - 30.0, 20.0]])
    for bound, forced in ((500.0, False), (150.0, False), (500.0, True)):
        b = np.array([bound])
        f = np.array([forced])
        (rn, un), (rc, uc) = _engines(monkeypatch, m.lattice, Ef, Of, Et, Ot, b, f)
        np.testing.assert_array_equal(rn, rc)
        np.testing.assert_array_equal(un, uc)
        if forced:
            assert np.isinf(rc).all()
            continue
        # on along the road: the rest of edge 0, edge 1, 40 m of edge 2
        want = (L[fwd[0]] - 30) + L[fwd[1]] + 40 if bound >= 250 else np.inf
        assert rc[0, 0, 0] == pytest.approx(want, abs=1e-5)  # + 1e-6 m a turn
        # a mid-edge U-turn onto the reverse edge at the same point: the penalty only
        assert rc[0, 0, 1] == pytest.approx(MatchConfig().transition.uturn_penalty_m, abs=1e-5)
        assert uc[0, 0, 1] and not uc[0, 0, 0]
        # backwards on the same edge: staying (0 m), never a U-turn
        assert rc[0, 0, 2] == 0.0 and not uc[0, 0, 2]
        assert np.isinf(rc[0, 2]).all()  # padding


def _grid_town(n=6, block=80.0):
    """An n x n grid of two-way streets with uneven blocks and one one-way street."""
    xs = np.cumsum([0.0] + [block * (1 + 0.1 * (i % 3)) for i in range(n - 1)])
    roads = []
    for i in range(n):
        for j in range(n - 1):
            # east along row i; north along column i
            roads.append(
                (len(roads), i * n + j, i * n + j + 1, [(xs[j], xs[i]), (xs[j + 1], xs[i])], i == 2)
            )
            roads.append(
                (
                    len(roads),
                    j * n + i,
                    (j + 1) * n + i,
                    [(xs[i], xs[j]), (xs[i], xs[j + 1])],
                    False,
                )
            )
    return make_graph(roads), xs


def test_compiled_routes_are_the_numpy_numbers_on_a_town(kern, monkeypatch):
    g, xs = _grid_town()
    cfg = MatchConfig()
    m = Matcher(g, cfg)
    rng = np.random.default_rng(3)
    # a 1 Hz-like drive: fixes 12 m apart along a lawnmower path with noise, so that
    # consecutive layers share most edges (the compiled searches reuse each other)
    path = []
    for i, y in enumerate(xs):
        row = xs if i % 2 == 0 else xs[::-1]
        path += [(x, y) for x in np.linspace(row[0], row[-1], 30)]
    pts = np.array(path) + rng.normal(0, 6, size=(len(path), 2))
    x, y = g.to_xy(*_lonlat(pts))
    layers = m.lattice.layer(x, y, 50.0)
    Ed, Od = layers.edge, layers.offset
    assert (Ed >= 0).sum(axis=1).min() >= 2 and (Ed < 0).any()  # several, and padding
    gc, bound = m.lattice.bounds(np.diff(x), np.diff(y), np.ones(len(x) - 1))
    forced = rng.random(len(gc)) < 0.05
    bound = bound * rng.uniform(0.5, 3.0, len(bound))  # some routes beyond, some within
    (rn, un), (rc, uc) = _engines(
        monkeypatch, m.lattice, Ed[:-1], Od[:-1], Ed[1:], Od[1:], bound, forced
    )
    np.testing.assert_array_equal(rn, rc)
    np.testing.assert_array_equal(un, uc)
    fin = np.isfinite(rc)
    assert fin.sum() > 500 and (~fin[~forced] & (Ed[1:, None, :] >= 0)[~forced]).any()
    assert uc.any()
    assert np.isinf(rc[forced]).all()


def _lonlat(pts):
    lon = LON0 + np.degrees(pts[:, 0] / (R * math.cos(math.radians(LAT0))))
    lat = LAT0 + np.degrees(pts[:, 1] / R)
    return lon, lat


def test_compiled_viterbi_serves_any_chain_once_loaded(kern, monkeypatch):
    # the compiled Viterbi gives the numpy loop's states, so once loaded it serves short
    # chains too; with the compiled loops stood in for by None, numpy runs
    rng = np.random.default_rng(1)
    emit = np.log(rng.random((50, 4)))
    trans = np.log(rng.random((49, 4, 4))).astype(np.float32)
    assert _kernels.exact(10) is kern
    calls = []
    real = kern.viterbi_loop
    monkeypatch.setattr(kern, "viterbi_loop", lambda *a: calls.append(1) or real(*a))
    s1, g1 = viterbi(emit, trans)
    assert calls
    monkeypatch.setattr(_kernels, "compiled", lambda n: None)
    assert _kernels.exact(10**6) is None
    s0, g0 = viterbi(emit, trans)
    np.testing.assert_array_equal(s0, s1)
    np.testing.assert_array_equal(g0, g1)
