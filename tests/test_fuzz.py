"""Property-based tests (issue 10): the GPS readers and the maxspeed parser raise nothing
but mapfeat's own errors, and the matcher gives one row per fix and a connected route per
segment on random walks over random small graphs. Figures in ``docs/reliability.md``."""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mapfeat.errors import MapfeatError
from mapfeat.graph import RoadGraph, parse_maxspeed
from mapfeat.io import read_gps
from mapfeat.match import MatchConfig, match_trace

#: MAPFEAT_FUZZ_SCALE=N runs N times the examples with fresh random seeds (a campaign);
#: by default the examples are derandomized so that CI runs the same cases every time.
SCALE = max(1, int(os.environ.get("MAPFEAT_FUZZ_SCALE", "1")))
SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=SCALE == 1)


# --------------------------------------------------------------------- reader contract
def check_clean(res) -> None:
    """What read_gps promises about a trace it accepts."""
    df, counts = res
    assert list(df.columns[:3]) == ["ts", "lat", "lon"]
    assert str(df["ts"].dtype) == "datetime64[us, UTC]"
    assert len(df) > 0 and counts["rows_out"] == len(df)
    assert df["ts"].notna().all() and df["ts"].is_monotonic_increasing
    lat, lon = df["lat"].to_numpy(), df["lon"].to_numpy()
    assert np.isfinite(lat).all() and np.isfinite(lon).all()
    assert (np.abs(lat) <= 90).all() and (np.abs(lon) <= 180).all()
    assert not df.duplicated().any()
    assert counts["rows_in"] >= counts["rows_out"]


def read_bytes_as(data: bytes, name: str):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / name
        p.write_bytes(data)
        try:
            res = read_gps(p)
        except MapfeatError as exc:
            assert str(p) in str(exc), f"error does not name the file: {exc}"
            return None
        check_clean(res)
        return res


NUM = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(10**12), 10**12).map(str),
    st.floats(-200, 200).map(lambda v: f"{v:.7f}"),
)
TS = st.one_of(
    st.floats(0, 5e9).map(lambda v: f"{v:.3f}"),
    st.datetimes().map(lambda t: t.isoformat()),
    st.datetimes().map(lambda t: t.isoformat() + "Z"),
    st.datetimes().map(lambda t: t.strftime("%Y-%m-%d %H:%M:%S+02:00")),
    st.sampled_from(["", "nan", "NaT", "yesterday", "2019-13-45T25:61:61", "1e400", "-1"]),
)
CELL = st.one_of(NUM, TS, st.text(max_size=12), st.just(""), st.just('"'), st.just(","))
HEADERS = st.lists(
    st.sampled_from(["ts", "lat", "lon", "speed_kmh", "heading_deg", "accuracy_m", "x", " lat"]),
    min_size=0,
    max_size=7,
)


@st.composite
def csv_text(draw) -> bytes:
    header = draw(HEADERS)
    if draw(st.booleans()):
        header = ["ts", "lat", "lon", *header]
    rows = []
    for _ in range(draw(st.integers(0, 12))):
        cols = {"ts": TS, "lat": NUM, "lon": NUM}
        width = len(header) + draw(st.integers(-1, 1))
        rows.append(",".join(draw(cols.get(header[i], CELL)) if i < len(header) else draw(CELL)
                             for i in range(max(0, width))))  # fmt: skip
    text = ",".join(header) + "\n" + "\n".join(rows)
    data = text.encode("utf-8", "surrogatepass")
    cut = draw(st.integers(0, len(data)))
    return data[:cut] if draw(st.booleans()) else data


@settings(max_examples=200 * SCALE, **SETTINGS)
@given(csv_text())
def test_fuzz_gps_csv_raises_only_mapfeat_errors(data):
    read_bytes_as(data, "gps.csv")


@settings(max_examples=60 * SCALE, **SETTINGS)
@given(st.binary(max_size=300))
def test_fuzz_gps_csv_random_bytes(data):
    read_bytes_as(data, "gps.csv")


@st.composite
def gpx_text(draw) -> bytes:
    pts = []
    for _ in range(draw(st.integers(0, 8))):
        attrs = []
        if draw(st.booleans()):
            attrs.append(f'lat="{draw(NUM)}"')
        if draw(st.booleans()):
            attrs.append(f'lon="{draw(NUM)}"')
        kids = ""
        if draw(st.booleans()):
            kids += f"<time>{draw(TS)}</time>"
        if draw(st.booleans()):
            kids += f"<speed>{draw(NUM)}</speed>"
        if draw(st.booleans()):
            kids += f"<course>{draw(NUM)}</course>"
        tag = draw(st.sampled_from(["trkpt", "trkpt", "rtept", "wpt"]))
        pts.append(f"<{tag} {' '.join(attrs)}>{kids}</{tag}>")
    body = "".join(pts)
    wrap = draw(st.sampled_from(["trkseg", "trk", "none", "both"]))
    if wrap in ("trkseg", "both"):
        body = f"<trkseg>{body}</trkseg>"
    if wrap in ("trk", "both"):
        body = f"<trk>{body}</trk>"
    ns = draw(st.sampled_from(["", ' xmlns="http://www.topografix.com/GPX/1/1"']))
    doc = f'<?xml version="1.0"?>\n<gpx version="1.1"{ns}>{body}</gpx>\n'.encode()
    if draw(st.integers(0, 4)) == 0:
        doc = doc[: draw(st.integers(0, len(doc)))]
    if draw(st.integers(0, 6)) == 0:
        doc = doc.replace(b"<gpx", b'<!DOCTYPE gpx [<!ENTITY e "x">]><gpx', 1)
    return doc


@settings(max_examples=200 * SCALE, **SETTINGS)
@given(gpx_text())
def test_fuzz_gpx_raises_only_mapfeat_errors(data):
    read_bytes_as(data, "track.gpx")


def test_gpx_known_answer():
    doc = (
        b'<gpx><trk><trkseg><trkpt lat="47.5" lon="8.5"><time>2020-01-01T00:00:01Z</time>'
        b'</trkpt><trkpt lat="47.6" lon="8.6"><time>2020-01-01T00:00:00Z</time></trkpt>'
        b"</trkseg></trk></gpx>"
    )
    df, counts = read_bytes_as(doc, "t.gpx")
    assert df["lat"].tolist() == [47.6, 47.5] and counts["unsorted"] == 1


# ----------------------------------------------------------------------------- maxspeed
MAXSPEED = st.one_of(
    st.text(max_size=20),
    st.builds(
        lambda n, unit, extra: f"{n}{unit}{extra}",
        st.one_of(st.integers(-5, 400).map(str), st.floats(0, 300).map(lambda v: f"{v:.1f}")),
        st.sampled_from(["", " mph", "mph", " km/h", " kmh", " knots", " MPH", "  "]),
        st.sampled_from(["", ";60", " @ (22:00-06:00)", ";", "@", " x"]),
    ),
    st.sampled_from(
        [
            "CH:urban",
            "DE:zone30",
            "FR:rural",
            "XX:nowhere",
            "walk",
            "none",
            "signals",
            "variable",
            "RU:motorway",
            ":",
            "CH:",
            "zone:30",
        ]
    ),  # fmt: skip
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(10**9), 10**9),
    st.none(),
)


@settings(max_examples=300 * SCALE, **SETTINGS)
@given(MAXSPEED)
def test_fuzz_maxspeed_never_raises_and_is_a_speed(value):
    try:
        v = parse_maxspeed(value)
    except MapfeatError:
        return
    assert isinstance(v, float)
    assert math.isnan(v) or v >= 0


@settings(max_examples=100 * SCALE, **SETTINGS)
@given(st.integers(0, 300))
def test_maxspeed_known_answers(n):
    assert parse_maxspeed(str(n)) == n
    assert parse_maxspeed(f"{n} mph") == pytest.approx(n * 1.609344)
    assert parse_maxspeed(f"{n};{n + 10}") == n


# ------------------------------------------------------------------------------ matcher
LON0, LAT0 = 8.54, 47.37
DLAT = 1.0 / 111_195.0  # degrees per metre north
DLON = DLAT / math.cos(math.radians(LAT0))


@st.composite
def small_graph(draw) -> RoadGraph:
    """A jittered grid of 2x2..4x4 nodes ~120 m apart with a random connected set of roads."""
    nx, ny = draw(st.integers(2, 4)), draw(st.integers(2, 4))
    spacing = draw(st.floats(60, 200))
    jitter = draw(st.lists(st.floats(-0.2, 0.2), min_size=2 * nx * ny, max_size=2 * nx * ny))
    pos = {}
    for i in range(nx):
        for j in range(ny):
            k = i * ny + j
            pos[k] = (
                LON0 + (i + jitter[2 * k]) * spacing * DLON,
                LAT0 + (j + jitter[2 * k + 1]) * spacing * DLAT,
            )
    cand = [(i * ny + j, (i + 1) * ny + j) for i in range(nx - 1) for j in range(ny)]
    cand += [(i * ny + j, i * ny + j + 1) for i in range(nx) for j in range(ny - 1)]
    # a spanning tree (connected), plus a random subset of the other links
    order = draw(st.permutations(cand))
    parent = list(range(nx * ny))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    keep = []
    for a, b in order:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
            keep.append((a, b))
        elif draw(st.booleans()):
            keep.append((a, b))
    import shapely

    rows = []
    for a, b in keep:
        (x0, y0), (x1, y1) = pos[a], pos[b]
        mid = [] if draw(st.booleans()) else [((x0 + x1) / 2 + draw(st.floats(-1, 1)) * 20 * DLON,
                                               (y0 + y1) / 2 + draw(st.floats(-1, 1)) * 20 * DLAT)]  # fmt: skip
        rows.append(
            {
                "u": a + 1,
                "v": b + 1,
                "geometry": shapely.LineString([pos[a], *mid, pos[b]]),
                "oneway": False,
                "highway": "residential",
            }
        )
    return RoadGraph.from_tables(pd.DataFrame(rows))


@st.composite
def walk(draw, graph: RoadGraph) -> pd.DataFrame:
    """Fixes along a random walk over the graph's directed edges, with GPS noise."""
    e = draw(st.integers(0, len(graph.edge_id) - 1))
    n_edges = draw(st.integers(1, 8))
    step = draw(st.floats(3, 40))
    noise = draw(st.floats(0, 8))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    xs, ys = [], []
    for _ in range(n_edges):
        length = float(graph.edge_len_xy[e])
        offs = np.arange(0.0, length, step)
        x, y, _h = graph.interpolate(np.full(len(offs), e), offs)
        xs.extend(np.atleast_1d(x))
        ys.extend(np.atleast_1d(y))
        v = int(graph.edge_v[e])
        out = graph.out_edges[graph.out_offsets[v] : graph.out_offsets[v + 1]]
        if len(out) == 0:
            break
        e = int(out[draw(st.integers(0, len(out) - 1))])
    xs = np.asarray(xs) + rng.normal(0, noise, len(xs)) if noise else np.asarray(xs)
    ys = np.asarray(ys) + rng.normal(0, noise, len(ys)) if noise else np.asarray(ys)
    lon, lat = graph.to_lonlat(xs, ys)
    dt_s = draw(st.sampled_from([0.2, 1.0, 2.0, 5.0]))
    ts = pd.Timestamp("2020-01-01", tz="UTC") + pd.to_timedelta(np.arange(len(xs)) * dt_s, "s")
    return pd.DataFrame({"ts": ts.astype("datetime64[us, UTC]"), "lat": lat, "lon": lon})


@settings(max_examples=40 * SCALE, **SETTINGS)
@given(st.data())
def test_fuzz_matcher_rows_and_connected_routes(data):
    graph = data.draw(small_graph())
    trace = data.draw(walk(graph))
    res = match_trace(graph, trace, MatchConfig())
    m = res.matched
    assert len(m) == len(trace)
    assert (m["ts"].to_numpy() == trace["ts"].to_numpy()).all()
    assert m["edge_id"].notna().any()  # fixes lie on the roads: something matches
    idx = {int(eid): i for i, eid in enumerate(graph.edge_id)}
    route = res.route
    for seg, r in route.groupby("segment"):
        r = r.sort_values("seq")
        assert r["seq"].tolist() == list(range(len(r)))
        e = np.array([idx[int(x)] for x in r["edge_id"]])
        assert (graph.edge_v[e[:-1]] == graph.edge_u[e[1:]]).all(), f"segment {seg}: gap"
        on = m.loc[(m["segment"] == seg) & m["edge_id"].notna(), "edge_id"].astype(int)
        assert set(on) <= set(r["edge_id"].astype(int)), "a matched edge is not on the route"
