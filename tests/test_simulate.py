"""The simulator (issue 4): town file, drives, sensors, frames, truth, CLI errors.

Checks use independent references: the OSM file parsed here with ElementTree, the road
graph the graph stage builds from it, haversine distances, the light plans written to
``lights.parquet``, and image statistics of decoded PNGs.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from pyproj import Geod

from mapfeat.cli import main
from mapfeat.simulate import SimConfig, simulate

R_EARTH = 6_371_008.8


def _hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != ".mapfeat-output.json"  # holds a fresh run id
    }


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "out"
    simulate(out, SimConfig(seed=2, minutes=4, drives=2, frames=False, progress=False))
    return out


@pytest.fixture(scope="module")
def osm(sim):
    """Nodes (id -> (lat, lon, tags)) and ways (list of (node ids, tags)) of town.osm."""
    root = ET.parse(sim / "town.osm").getroot()
    nodes = {
        int(n.get("id")): (
            float(n.get("lat")),
            float(n.get("lon")),
            {t.get("k"): t.get("v") for t in n.findall("tag")},
        )
        for n in root.iter("node")
    }
    ways = [
        (
            [int(nd.get("ref")) for nd in w.findall("nd")],
            {t.get("k"): t.get("v") for t in w.findall("tag")},
        )
        for w in root.iter("way")
    ]
    return nodes, ways


@pytest.fixture(scope="module")
def graph(sim):
    from mapfeat.graph import GraphConfig, build_graph

    return build_graph(sim / "town.osm", GraphConfig(progress=False))


def _haversine(lat1, lon1, lat2, lon2):
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dp, dl = p2 - p1, np.radians(lon2 - lon1)
    a = np.sin(dp / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return 2 * R_EARTH * np.arcsin(np.sqrt(a))


def _drives(sim: Path) -> list[str]:
    return sorted(p.name for p in (sim / "drives").iterdir())


# ------------------------------------------------------------------ determinism


def test_same_seed_gives_byte_identical_output(sim, tmp_path):
    again = tmp_path / "again"
    simulate(again, SimConfig(seed=2, minutes=4, drives=2, frames=False, progress=False))
    a, b = _hashes(sim), _hashes(again)
    assert a == b
    assert {"town.osm", "drives/drive_000/gps.csv", "truth/drive_001/positions.parquet"} <= set(a)
    other = tmp_path / "other"
    simulate(other, SimConfig(seed=3, minutes=1, drives=1, frames=False, progress=False))
    c = _hashes(other)
    assert c["drives/drive_000/can.csv"] != a["drives/drive_000/can.csv"]


# ------------------------------------------------------------------ the town file


def test_town_has_the_tags_real_mappers_write(osm):
    nodes, ways = osm
    classes = {t["highway"] for _, t in ways}
    assert {
        "residential",
        "tertiary",
        "secondary",
        "primary",
        "motorway",
        "motorway_link",
    } <= classes
    assert any(t.get("junction") == "roundabout" for _, t in ways)
    assert all("maxspeed" in t for _, t in ways)
    speeds = {int(t["maxspeed"]) for _, t in ways}
    assert {30, 50, 80, 120} <= speeds
    assert any(t.get("oneway") == "yes" and t["highway"] == "residential" for _, t in ways)
    assert all(t.get("oneway") == "yes" for _, t in ways if t["highway"] == "motorway")
    assert sum("name" in t for _, t in ways) > 10
    ntags = [t for _, _, t in nodes.values() if t]
    kinds = {t["highway"] for t in ntags}
    assert {"traffic_signals", "crossing", "give_way"} <= kinds
    assert {t.get("crossing") for t in ntags if t["highway"] == "crossing"} >= {"marked", "zebra"}
    assert all(
        t.get("direction") in ("forward", "backward") for t in ntags if t["highway"] == "give_way"
    )
    lat = np.array([v[0] for v in nodes.values()])
    lon = np.array([v[1] for v in nodes.values()])
    assert abs(np.median(lat) - 47.37) < 0.02 and abs(np.median(lon) - 8.54) < 0.03


def test_rural_roads_wind_with_radius_under_100m(osm):
    nodes, ways = osm
    radii = []
    for nd, t in ways:
        if t["maxspeed"] != "80" or t["highway"] == "motorway_link":
            continue
        lat = np.array([nodes[n][0] for n in nd])
        lon = np.array([nodes[n][1] for n in nd])
        x = np.radians(lon - lon.mean()) * R_EARTH * math.cos(math.radians(lat.mean()))
        y = np.radians(lat - lat.mean()) * R_EARTH
        a = np.hypot(x[1:-1] - x[:-2], y[1:-1] - y[:-2])
        b = np.hypot(x[2:] - x[1:-1], y[2:] - y[1:-1])
        c = np.hypot(x[2:] - x[:-2], y[2:] - y[:-2])
        cross = np.abs(
            (x[1:-1] - x[:-2]) * (y[2:] - y[:-2]) - (y[1:-1] - y[:-2]) * (x[2:] - x[:-2])
        )
        ok = cross > 1e-6
        radii.append(a[ok] * b[ok] * c[ok] / (2 * cross[ok]))  # circumradius
    radii = np.concatenate(radii)
    assert radii.min() < 100.0
    assert (radii < 100.0).sum() > 20  # whole winding sections, not one kink


def test_graph_is_strongly_connected_and_truth_routes_lie_on_its_edges(sim, osm, graph):
    import networkx as nx

    assert nx.is_strongly_connected(graph.to_networkx())
    nodes, _ = osm
    for d in _drives(sim):
        route = pd.read_csv(sim / "truth" / d / "route.csv")
        assert (route["seq"].to_numpy() == np.arange(len(route))).all()
        ids = route["node_id"].to_numpy()
        lat = np.array([nodes[n][0] for n in ids])
        lon = np.array([nodes[n][1] for n in ids])
        x, y = graph.to_xy(lon, lat)
        mx, my = (x[:-1] + x[1:]) / 2, (y[:-1] + y[1:]) / 2
        c = graph.nearest_edges(mx, my, 0.5)
        _, _, head = graph.interpolate(c.edge, c.offset)
        want = np.arctan2(y[1:] - y[:-1], x[1:] - x[:-1])[c.point]
        same_dir = np.cos(head - want) > 0.99
        covered = np.zeros(len(mx), bool)
        covered[c.point[same_dir]] = True
        assert covered.all(), f"{d}: route segments {np.flatnonzero(~covered)[:5]} off the graph"


def _road_types(osm_path: Path) -> dict[tuple[int, int], str]:
    """(a, b) node pair -> road type (``highway``, or ``roundabout``), both directions."""
    out = {}
    for w in ET.parse(osm_path).getroot().iter("way"):
        tags = {t.get("k"): t.get("v") for t in w.findall("tag")}
        kind = "roundabout" if tags.get("junction") == "roundabout" else tags["highway"]
        ids = [int(nd.get("ref")) for nd in w.findall("nd")]
        for a, b in zip(ids[:-1], ids[1:], strict=True):
            out[a, b] = out[b, a] = kind
    return out


def test_ten_minute_drives_cover_every_road_type(tmp_path):
    out = tmp_path / "cover"
    simulate(out, SimConfig(seed=3, minutes=10, drives=2, frames=False, progress=False))
    types = _road_types(out / "town.osm")
    every = set(types.values())
    assert {"residential", "tertiary", "secondary", "primary", "motorway"} <= every
    assert {"motorway_link", "roundabout"} <= every
    for d in _drives(out):
        ids = pd.read_csv(out / "truth" / d / "route.csv")["node_id"].to_numpy()
        driven = {types[int(a), int(b)] for a, b in zip(ids[:-1], ids[1:], strict=True)}
        assert driven == every, f"{d} misses {sorted(every - driven)}"


def test_truth_features_follow_the_true_route(sim, graph):
    stood = 0
    for d in _drives(sim):
        p, _ = _positions(sim, d)
        f = pd.read_parquet(sim / "truth" / d / "features.parquet")
        assert len(f) == len(p) and (f["ts"].to_numpy() == p["ts"].to_numpy()).all()
        sg, sm = f["s_graph_m"].to_numpy(), p["s_m"].to_numpy()
        assert (np.diff(sg) >= -1e-6).all()
        assert np.abs((sg - sg[0]) - (sm - sm[0])).max() < 0.002 * sm[-1] + 0.5
        e = graph.edge_index(f["edge_id"].to_numpy())
        change = np.flatnonzero(np.diff(e) != 0)
        assert (graph.edge_v[e[change]] == graph.edge_u[e[change + 1]]).all()
        assert set(np.unique(f["speed_limit_kmh"])) <= {30.0, 50.0, 80.0, 120.0}
        # standing at a red light: the stop line is 6 m before the signal, the car 0.8 m
        # before the line, so the extractor's distance to the light is about 6.8 m
        wait = (p["speed_kmh"].to_numpy() < 0.1) & (f["dist_traffic_light_m"].to_numpy() < 12)
        if wait.any():
            stood += 1
            assert np.all(np.abs(f["dist_traffic_light_m"].to_numpy()[wait] - 6.8) < 1.0)
    assert stood >= 1


# ------------------------------------------------------------------ the driver


def _positions(sim, d):
    p = pd.read_parquet(sim / "truth" / d / "positions.parquet")
    t = (p["ts"] - p["ts"].iloc[0]).dt.total_seconds().to_numpy()
    return p, t


def _light_state(lights: pd.DataFrame, node: int, group: int, t_epoch: np.ndarray) -> np.ndarray:
    r = lights[(lights["node_id"] == node) & (lights["group"] == group)].iloc[0]
    rel = np.mod(np.mod(t_epoch - r["t0_epoch_s"], r["cycle_s"]) - r["green_start_s"], r["cycle_s"])
    return np.where(rel < r["green_s"], 0, np.where(rel < r["green_s"] + r["amber_s"], 1, 2))


def test_driver_stops_at_every_red_light(sim, osm):
    nodes, _ = osm
    reds_met = 0
    signals_passed = 0
    for d in _drives(sim):
        p, _ = _positions(sim, d)
        ts = p["ts"].astype("int64").to_numpy() / 1e6
        s = p["s_m"].to_numpy()
        v = p["speed_kmh"].to_numpy()
        lights = pd.read_parquet(sim / "truth" / d / "lights.parquet")
        ids = pd.read_csv(sim / "truth" / d / "route.csv")["node_id"].to_numpy()
        lat = np.array([nodes[n][0] for n in ids])
        lon = np.array([nodes[n][1] for n in ids])
        _, _, seg = Geod(ellps="WGS84").inv(lon[:-1], lat[:-1], lon[1:], lat[1:])
        s_nodes = np.r_[0.0, np.cumsum(seg)]  # geodesic, as the simulator's s_m
        for k in range(1, len(ids)):
            if nodes[ids[k]][2].get("highway") != "traffic_signals":
                continue
            dx = (lon[k] - lon[k - 1]) * math.cos(math.radians(lat[k]))
            dy = lat[k] - lat[k - 1]
            group = 0 if abs(dx) >= abs(dy) else 1
            s_line = s_nodes[k] - 6.0
            state = _light_state(lights, ids[k], group, ts)
            if s[-1] > s_line:
                i = int(np.argmax(s >= s_line))
                signals_passed += 1
                assert state[i - 1] != 2, f"{d}: crossed the stop line of {ids[k]} on red"
            # close to the line on red and the light stays red 3 s more: it must stand
            near = np.flatnonzero((s < s_line) & (s > s_line - 3.0) & (state == 2))
            if len(near) and (state[near[0] : near[0] + 31] == 2).all():
                reds_met += 1
                assert v[near[0] : near[0] + 31].min() < 1.0, f"{d}: did not stop at {ids[k]}"
    assert signals_passed >= 2 and reds_met >= 1  # the fixture must exercise the rule


def test_driver_stops_for_pedestrians_it_can_see_in_time(sim, osm):
    nodes, _ = osm
    stops = passes = 0
    for d in _drives(sim):
        p, _ = _positions(sim, d)
        ts = p["ts"].astype("int64").to_numpy() / 1e6
        s, v = p["s_m"].to_numpy(), p["speed_kmh"].to_numpy()
        peds = pd.read_parquet(sim / "truth" / d / "pedestrians.parquet")
        start = peds["start"].astype("int64").to_numpy() / 1e6
        end = peds["end"].astype("int64").to_numpy() / 1e6
        ids = pd.read_csv(sim / "truth" / d / "route.csv")["node_id"].to_numpy()
        lat = np.array([nodes[n][0] for n in ids])
        lon = np.array([nodes[n][1] for n in ids])
        _, _, seg = Geod(ellps="WGS84").inv(lon[:-1], lat[:-1], lon[1:], lat[1:])
        s_nodes = np.r_[0.0, np.cumsum(seg)]
        for k in range(1, len(ids)):
            if nodes[ids[k]][2].get("highway") != "crossing" or s[-1] < s_nodes[k]:
                continue
            passes += 1
            s_wait = s_nodes[k] - 3.0  # where the car waits
            t_pass = ts[int(np.argmax(s >= s_wait))]
            mine = peds["node_id"].to_numpy() == ids[k]
            # someone on the crossing when the car passed, seen 7 s or more before
            seen_early = mine & (start - 1.5 <= t_pass - 7.0) & (end >= t_pass)
            assert not seen_early.any(), f"{d}: drove through crossing {ids[k]} while occupied"
            waiting = (s < s_wait) & (s > s_wait - 5.0) & (v < 1.0)
            for i in np.flatnonzero(waiting)[:1]:
                stops += bool((mine & (start - 1.5 <= ts[i]) & (end >= ts[i])).any())
    assert passes >= 5 and stops >= 1  # the fixture must exercise the rule


def test_driver_keeps_the_limit_times_its_factor(sim):
    for d in _drives(sim):
        p, _ = _positions(sim, d)
        f = pd.read_parquet(sim / "truth" / d / "features.parquet")
        factor = json.loads((sim / "truth" / d / "driver.json").read_text())["driver"][
            "speed_factor"
        ]
        over = p["speed_kmh"].to_numpy() - f["speed_limit_kmh"].to_numpy() * factor
        assert over.max() <= 1.0, f"{d}: {over.max():.2f} km/h over limit x factor"
        assert p["speed_kmh"].max() > 45  # it does leave town


def test_driving_is_comfortable(sim):
    for d in _drives(sim):
        p, t = _positions(sim, d)
        v = p["speed_kmh"].to_numpy() / 3.6
        psi = np.unwrap(np.radians(90.0 - p["heading_deg"].to_numpy()))
        yaw = np.gradient(psi, t)
        a_lat = np.abs(v * yaw)
        a_lon = np.gradient(v, t)
        jerk = np.gradient(a_lon, t)
        assert np.percentile(a_lat, 99) <= 3.5
        assert np.percentile(np.abs(a_lon), 99) <= 3.0
        assert np.percentile(np.abs(jerk), 99) <= 3.0
        assert v.max() > 10 and a_lat.max() > 0.5  # it does move and turn


def test_can_and_gps_follow_the_truth(sim):
    for d in _drives(sim):
        p, _ = _positions(sim, d)
        can = pd.read_csv(sim / "drives" / d / "can.csv")
        assert len(can) == len(p) and np.allclose(can["ts"].diff().iloc[1:], 0.1, atol=1e-3)
        assert np.abs(can["speed_kmh"] - p["speed_kmh"]).max() < 1.0
        assert can["steering_deg"].abs().max() > 45  # urban turns: wheel angle x ratio 15
        gps = pd.read_csv(sim / "drives" / d / "gps.csv")
        assert list(gps.columns) == ["ts", "lat", "lon", "accuracy_m"]
        tt = p["ts"].astype("int64").to_numpy() / 1e6
        lat = np.interp(gps["ts"], tt, p["lat"])
        lon = np.interp(gps["ts"], tt, p["lon"])
        err = _haversine(lat, lon, gps["lat"].to_numpy(), gps["lon"].to_numpy())
        assert 1.0 < np.median(err) < 8.0


def test_gps_error_model_statistics():
    from mapfeat.simulate.driver import Trajectory
    from mapfeat.simulate.sensors import gps_fixes

    n = 36_001  # one hour at 10 Hz, straight line at 10 m/s
    t = np.arange(n) * 0.1
    z = np.zeros(n)
    tr = Trajectory(t, 10 * t, z, z, z + 10, z, z, 10 * t, 10 * t, 0)
    cfg = SimConfig(gps_hz=1.0, gps_outages_per_hour=10.0, gps_outlier_prob=0.01)
    g = gps_fixes(tr, cfg, np.random.default_rng(0))
    ex, ey = g["x"] - 10 * g["t"], g["y"]
    err = np.hypot(ex, ey)
    assert 0.8 * 3600 < len(g["t"]) < 3600  # outages drop fixes
    assert 0.003 < np.mean(err > 15.0) < 0.03  # multipath outliers
    good = err < 12
    sd = np.std(ey[good])
    assert 2.5 < sd < 4.5  # sqrt(2.5^2 + 2^2) = 3.2 m per axis
    # the bias is slowly varying: the error 5 s apart is strongly correlated
    e = pd.Series(ey, index=np.round(g["t"]).astype(int)).reindex(np.arange(3601))
    r = e.autocorr(lag=5)
    assert 0.2 < r < 0.6  # 4 / (4 + 6.25) * exp(-5/60) = 0.36
    assert np.all(g["accuracy_m"] > 0)


# ------------------------------------------------------------------ frames


def test_frames_look_like_a_road(tmp_path):
    from PIL import Image

    from mapfeat.io import read_frames

    out = tmp_path / "f"
    cfg = SimConfig(seed=1, minutes=0.5, drives=1, image_width=64, image_height=32, progress=False)
    simulate(out, cfg)
    simulate(tmp_path / "f2", cfg)
    frames = "drives/drive_000/frames.parquet"
    assert _hashes(out)[frames] == _hashes(tmp_path / "f2")[frames]  # PNGs are deterministic
    df = read_frames(out / "drives" / "drive_000" / "frames.parquet").df
    assert len(df) == 300 and (df["camera"] == "front").all()
    imgs = np.stack([np.asarray(Image.open(io.BytesIO(b))) for b in df["image"]]).astype(float)
    assert imgs.shape[1:] == (32, 64, 3)
    sky = imgs[:, :4].mean(axis=(1, 2))  # top rows
    road = imgs[:, -8:, 24:40].mean(axis=(1, 2))  # bottom centre
    assert (sky[:, 2] > road[:, 2] + 30).mean() > 0.95  # bluer/brighter sky
    assert (np.abs(road[:, 1] - road[:, 0]) < 12).mean() > 0.9  # grey asphalt, not grass
    bright = (imgs.min(axis=3) > 200) & (np.arange(32)[None, :, None] > 16)
    assert (bright.sum(axis=(1, 2)) > 0).mean() > 0.3  # lane markings below the horizon
    assert np.abs(imgs[0] - imgs[-1]).mean() > 3.0  # the view changes as the car drives


def _straight_town():
    """One straight two-way 30 km/h street along +x with a zebra crossing at x = 15 m."""
    from mapfeat.simulate.geometry import LocalProjection
    from mapfeat.simulate.town import LightPlan, Town, Way

    xy = np.array([[-100.0, 0.0], [15.0, 0.0], [200.0, 0.0]])
    z = np.zeros(0)
    return Town(
        proj=LocalProjection(47.37, 8.54),
        node_ids=np.array([1, 2, 3], np.int64),
        xy=xy,
        lonlat=np.zeros((3, 2)),
        node_tags={2: {"highway": "crossing", "crossing": "zebra"}},
        ways=[Way(10, (1, 2, 3), {"highway": "residential", "maxspeed": "30"})],
        lights=LightPlan(z.astype(np.int64), z, z, np.zeros((0, 2)), np.zeros((0, 2))),
        give_way={},
        anchors={},
    )


def test_renderer_projects_the_road_where_a_pinhole_camera_sees_it():
    from mapfeat.simulate.render import CAMERA_HEIGHT_M, CAMERA_PITCH_DEG, Renderer

    W, H = 128, 64
    img = Renderer(_straight_town(), W, H).render(0.0, -1.75, 0.0).astype(int)
    grey = (np.abs(img[..., 0] - img[..., 2]) < 15) & (img[..., 1] < 140)
    yellow = (img[..., 0] > 180) & (img[..., 1] > 150) & (img[..., 2] < 90)
    assert grey[-1, W // 2] and grey[-1, W // 2 - 10]  # asphalt right under the camera
    # bottom row is 3.6 m ahead and spans 2.05 m either side: the right corner (y = -3.8)
    # is off the 6 m road, the left corner (y = +0.3) on it
    assert grey[-1, 0] and not grey[-1, W - 1]
    assert (img[0, :, 2] > img[0, :, 0] + 40).all()  # sky
    # the zebra band (x = 13..17 m ahead) appears on the rows a pinhole camera predicts
    f = (W / 2) / math.tan(math.radians(30.0))
    th = math.radians(CAMERA_PITCH_DEG)
    h = CAMERA_HEIGHT_M

    def row(F):
        return H / 2 + f * (h * math.cos(th) - F * math.sin(th)) / (
            F * math.cos(th) + h * math.sin(th)
        )

    rows = np.flatnonzero(yellow.any(axis=1))
    assert len(rows) > 0
    assert row(17.5) - 1 <= rows.min() and rows.max() <= row(12.5) + 1


def test_gps_rate_option(tmp_path):
    out = tmp_path / "g"
    rc = main(
        ["simulate", "--out", str(out), "--minutes", "0.5", "--drives", "1", "--gps-hz", "5"]
        + ["--no-frames", "--no-truth-features", "--quiet"]
    )
    assert rc == 0
    gps = pd.read_csv(out / "drives" / "drive_000" / "gps.csv")
    dt = np.diff(gps["ts"].to_numpy())
    assert np.median(dt) == pytest.approx(0.2, abs=1e-6)
    assert 100 < len(gps) <= 151
    assert not (out / "truth" / "drive_000" / "features.parquet").exists()


# ------------------------------------------------------------------ degenerate drives


def _drawn_drives(seed: int, minutes: float, drives: int) -> list:
    """What the simulator drives (after its guard) for ``drives`` drives of one seed."""
    from mapfeat.simulate import core
    from mapfeat.simulate.routes import road_network
    from mapfeat.simulate.town import build_town

    cfg = SimConfig(seed=seed, minutes=minutes, drives=drives, frames=False, progress=False)
    town = build_town(cfg)
    g = road_network(town)
    n = int(round(minutes * 600))
    return [core._draw_drive(town, g, cfg, d, cfg.start_epoch_s, n) for d in range(drives)]


def _longest_pinned_s(steering_deg: np.ndarray, ratio: float = 15.0) -> float:
    """Longest run (s, 10 Hz) of steering-wheel angle within 5 % of the lock (0.6 rad)."""
    p = np.abs(steering_deg) >= 0.95 * math.degrees(0.6) * ratio
    if not p.any():
        return 0.0
    e = np.diff(np.r_[0, p.astype(np.int8), 0])
    return float((np.flatnonzero(e == -1) - np.flatnonzero(e == 1)).max()) * 0.1


def test_seed_0_drive_6_drives_off_instead_of_circling(tmp_path):
    """Its route starts with a hairpin; pure pursuit once circled there at full lock."""
    out = tmp_path / "s0"
    simulate(
        out,
        SimConfig(seed=0, minutes=1, drives=7, frames=False, truth_features=False, progress=False),
    )
    info = json.loads((out / "truth" / "drive_006" / "driver.json").read_text())
    can = pd.read_csv(out / "drives" / "drive_006" / "can.csv")
    assert info["driven_m"] > 200  # it circled on 6 m before
    assert "redraws" not in info  # the pursuit itself recovers, the guard is not needed
    assert _longest_pinned_s(can["steering_deg"].to_numpy()) < 15.0
    ctrl = pd.read_parquet(out / "truth" / "drive_006" / "controls.parquet")
    assert len(ctrl) == len(can)
    assert np.abs(ctrl["steering_deg"] - can["steering_deg"]).max() < 1.5  # CAN = truth + noise
    assert np.abs(ctrl["speed_kmh"] - can["speed_kmh"]).max() < 1.0


def test_no_drive_circles_or_stalls_over_many_seeds():
    """30 seeds x 8 short drives: each gets along its route without pinned steering, and
    almost none needs a re-draw (the pursuit works; the guard is a safety net)."""
    from mapfeat.simulate.core import drive_is_degenerate

    redraws = n = 0
    for seed in range(30):
        for *_, traj, r in _drawn_drives(seed, 0.3, 8):
            n += 1
            redraws += r > 0
            assert drive_is_degenerate(traj, 18.0) is None
            assert traj.s[-1] >= 9.0, f"seed {seed}: {traj.s[-1]:.1f} m"
            assert _longest_pinned_s(np.degrees(traj.delta) * 15.0) < 15.0, f"seed {seed}"
    assert redraws <= 0.01 * n


def test_guard_names_what_is_wrong_and_redraws(tmp_path, monkeypatch):
    from types import SimpleNamespace

    from mapfeat.errors import SimulationError
    from mapfeat.simulate import core

    circling = SimpleNamespace(delta=np.full(600, -0.6), s=np.linspace(0.0, 6.0, 600))
    assert "pinned at the lock for 60 s" in core.drive_is_degenerate(circling, 60.0)
    stalled = SimpleNamespace(delta=np.zeros(600), s=np.linspace(0.0, 3.0, 600))
    assert "got only 3.0 m" in core.drive_is_degenerate(stalled, 60.0)
    uturn = np.r_[np.full(80, 0.6), np.zeros(520)]  # 8 s at full lock, then straight
    fine = SimpleNamespace(delta=uturn, s=np.linspace(0.0, 400.0, 600))
    assert core.drive_is_degenerate(fine, 60.0) is None

    cfg = SimConfig(seed=5, minutes=0.3, drives=1, frames=False, progress=False)
    plain = tmp_path / "plain"
    simulate(plain, cfg)
    real = core.drive_is_degenerate
    calls = []

    def reject_first(traj, duration_s, dt=0.1):
        calls.append(1)
        return "test rejection" if len(calls) == 1 else real(traj, duration_s, dt)

    monkeypatch.setattr(core, "drive_is_degenerate", reject_first)
    again = tmp_path / "again"
    simulate(again, cfg)
    info = json.loads((again / "truth" / "drive_000" / "driver.json").read_text())
    assert info["redraws"] == 1 and len(calls) == 2
    a = (plain / "drives" / "drive_000" / "can.csv").read_bytes()
    assert a != (again / "drives" / "drive_000" / "can.csv").read_bytes()

    monkeypatch.setattr(core, "drive_is_degenerate", lambda *a, **k: "always bad")
    with pytest.raises(SimulationError, match=r"drive_000: no usable drive in 20 draws"):
        simulate(tmp_path / "never", cfg)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again", "plain"]


# ------------------------------------------------------------------ varied parameters


def test_vary_sensors_draws_each_drive_away_from_the_defaults(tmp_path):
    base = SimConfig(seed=1, minutes=0.5, drives=2, frames=False, truth_features=False)
    out = tmp_path / "v"
    simulate(out, SimConfig(**{**base.to_dict(), "vary_sensors": 0.5, "progress": False}))
    drawn = []
    for d in ("drive_000", "drive_001"):
        info = json.loads((out / "truth" / d / "driver.json").read_text())
        sens = info["sensors"]
        for name in ("gps_sigma_m", "gps_bias_sigma_m", "gps_bias_tau_s"):
            assert 0.5 <= sens[name] / getattr(base, name) <= 1.5
        assert 7.5 <= sens["steering_ratio"] <= 22.5 and 1.35 <= sens["wheelbase_m"] <= 4.05
        drawn.append(sens)
        # the bicycle model ran with the drawn wheelbase and the CAN with the drawn
        # ratio: yaw rate = v tan(steering / ratio) / wheelbase, from the truth files
        pos = pd.read_parquet(out / "truth" / d / "positions.parquet")
        ctrl = pd.read_parquet(out / "truth" / d / "controls.parquet")
        psi = np.unwrap(np.radians(90.0 - pos["heading_deg"].to_numpy()))
        v = pos["speed_kmh"].to_numpy() / 3.6
        dpsi = np.diff(psi)
        delta = np.radians(ctrl["steering_deg"].to_numpy()[1:] / sens["steering_ratio"])
        turning = np.abs(dpsi) > 0.004
        assert turning.sum() > 20
        wb = 0.5 * (v[:-1] + v[1:]) * np.tan(delta) * 0.1 / np.where(turning, dpsi, 1.0)
        assert np.median(wb[turning]) == pytest.approx(sens["wheelbase_m"], rel=0.02)
        # the GPS used the drawn noise: accuracy_m is its nominal sigma x [0.8, 1.25]
        gps = pd.read_csv(out / "drives" / d / "gps.csv")
        sigma = math.hypot(sens["gps_sigma_m"], sens["gps_bias_sigma_m"])
        ratio = gps["accuracy_m"].to_numpy() / sigma
        assert ratio.min() >= 0.8 - 0.06 / sigma and ratio.max() <= 1.25 + 0.06 / sigma
    assert drawn[0] != drawn[1]
    # off by default: no record, the defaults everywhere
    plain = tmp_path / "p"
    simulate(plain, SimConfig(**{**base.to_dict(), "progress": False}))
    assert "sensors" not in json.loads((plain / "truth" / "drive_000" / "driver.json").read_text())


def test_cli_vary_option(tmp_path, capsys):
    out = tmp_path / "o"
    rc = main(["simulate", "--out", str(out), "--vary", "1.5", "--no-frames", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "vary_sensors" in err and len(err.splitlines()) == 1
    assert not out.exists()
    rc = main(
        ["simulate", "--out", str(out), "--vary", "0.3", "--minutes", "0.2", "--drives", "1"]
        + ["--no-frames", "--no-truth-features", "--quiet"]
    )
    assert rc == 0
    info = json.loads((out / "truth" / "drive_000" / "driver.json").read_text())
    assert 0.7 <= info["sensors"]["steering_ratio"] / 15.0 <= 1.3


# ------------------------------------------------------------------ CLI errors


def test_cli_rejects_bad_minutes(tmp_path, capsys):
    out = tmp_path / "o"
    rc = main(["simulate", "--out", str(out), "--minutes", "0", "--no-frames", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "minutes" in err and len(err.splitlines()) == 1
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_cli_rejects_unwritable_folder(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    out = blocker / "sim"
    rc = main(["simulate", "--out", str(out), "--minutes", "0.2", "--no-frames", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "cannot write" in err and len(err.splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_cli_refuses_a_foreign_folder_and_leaves_no_temp(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    rc = main(["simulate", "--out", str(out), "--minutes", "0.2", "--no-frames", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "not a simulator output" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
