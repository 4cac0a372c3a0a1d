"""The compiled nearest-edge query gives the numpy query's rows, to the bit."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from shapely.geometry import LineString

from mapfeat.graph import Candidates, RoadGraph, _nearest, roadgraph

LON0, LAT0 = 14.4, 50.08
M_LAT = 1 / 111_320.0
M_LON = 1 / (111_320.0 * np.cos(np.radians(LAT0)))


def line(xy: np.ndarray) -> LineString:
    return LineString([(LON0 + x * M_LON, LAT0 + y * M_LAT) for x, y in xy])


def tied_graph(rng: np.random.Generator, n: int = 240) -> RoadGraph:
    """Random polylines, with exact ties: duplicated roads (the same geometry under
    other nodes), roads sharing end nodes, roads that double back on themselves, and
    long segments that span many grid cells."""
    geoms, us, vs = [], [], []
    nodes = rng.uniform(-600, 600, size=(n // 3, 2))
    for i in range(n):
        kind = i % 4
        if kind == 0 or not geoms:
            a, b = rng.integers(0, len(nodes), 2)
            mid = (nodes[a] + nodes[b]) / 2 + rng.normal(0, 30, 2)
            xy = np.array([nodes[a], mid, nodes[b]])
        elif kind == 1:  # the previous road again: every distance to it ties
            xy = np.asarray(geoms[-1].coords)
            xy = np.column_stack([(xy[:, 0] - LON0) / M_LON, (xy[:, 1] - LAT0) / M_LAT])
        elif kind == 2:  # out and back: its two segments tie at their shared vertex
            p = nodes[rng.integers(0, len(nodes))]
            q = p + rng.normal(0, 80, 2)
            xy = np.array([p, q, p])
        else:  # a long straight road over many cells
            p = rng.uniform(-600, 600, 2)
            xy = np.array([p, p + rng.uniform(-900, 900, 2)])
        geoms.append(line(xy))
        us.append(2 * i)
        vs.append(2 * i + 1)
    oneway = rng.random(n) < 0.4
    return RoadGraph.from_tables(
        pd.DataFrame({"u": us, "v": vs, "geometry": geoms, "oneway": oneway})
    )


def queries(g: RoadGraph, rng: np.random.Generator, n: int = 3000):
    """Random points, plus points exactly at vertices (ties among the roads there), plus
    a NaN point and a negative radius (no rows)."""
    qx = rng.uniform(-700, 700, n)
    qy = rng.uniform(-700, 700, n)
    at = rng.integers(0, g.geom_xy.shape[0], n // 3)
    qx[: at.size] = g.geom_xy[at, 0]
    qy[: at.size] = g.geom_xy[at, 1]
    radius = rng.uniform(0, 150, n)
    qx[-1] = np.nan
    radius[-2] = -1.0
    return qx, qy, radius


def both(monkeypatch, g, qx, qy, radius, k):
    fast = _nearest.load()
    if fast is None:
        pytest.skip("numba cannot be imported: there is no compiled query")
    monkeypatch.setattr(_nearest, "use", lambda n: None)
    ref = g.nearest_edges(qx, qy, radius, k=k)
    monkeypatch.setattr(_nearest, "use", lambda n: fast)
    got = g.nearest_edges(qx, qy, radius, k=k)
    return ref, got


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("k", [None, 1, 3, 16])
def test_compiled_equals_numpy_to_the_bit(monkeypatch, seed, k):
    rng = np.random.default_rng(seed)
    g = tied_graph(rng)
    qx, qy, radius = queries(g, rng)
    ref, got = both(monkeypatch, g, qx, qy, radius, k)
    assert isinstance(got, Candidates)
    # the data does have ties: equal distances to different edges of one point
    same = (ref.point[1:] == ref.point[:-1]) & (ref.dist[1:] == ref.dist[:-1])
    assert k == 1 or same.sum() > 100
    assert ref.point.size > 1000
    for f in Candidates._fields:
        a, b = getattr(ref, f), getattr(got, f)
        assert a.dtype == b.dtype, f
        np.testing.assert_array_equal(a.view(np.uint8), b.view(np.uint8), err_msg=f)


@pytest.mark.parametrize("dense", [True, False])
def test_compiled_scalar_radius_and_empty(monkeypatch, dense):
    # dense=False: the grid is too large for a table of all its cells (binary search)
    monkeypatch.setattr(roadgraph, "_DENSE_MAX_CELLS", 1 << 23 if dense else 0)
    rng = np.random.default_rng(7)
    g = tied_graph(rng, 60)
    qx, qy, _ = queries(g, rng, 500)
    ref, got = both(monkeypatch, g, qx, qy, 40.0, None)
    for f in Candidates._fields:
        np.testing.assert_array_equal(getattr(ref, f), getattr(got, f), err_msg=f)
    ref, got = both(monkeypatch, g, [1e7], [1e7], 5.0, 2)
    assert ref.point.size == got.point.size == 0
