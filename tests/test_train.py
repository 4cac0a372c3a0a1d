"""Tests of mapfeat.train: encodings, drivelets, route maps, model branches, objective,
adversarial steps, configs, and a short CLI training run on a small synthetic store.

The synthetic store is written through ``Store.write``. Its drives follow known rules, so
that targets can be checked exactly: the steering at t + 0.5 s is ``2 ×
future_heading_10m_deg`` at t, the speed at t + 0.5 s is ``0.9 × speed_limit_kmh`` at t,
and frame pixels encode the row index (red) and the future heading (green/blue).
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest

torch = pytest.importorskip("torch")

from mapfeat.errors import ConfigError, StoreError  # noqa: E402
from mapfeat.train.config import (  # noqa: E402
    TrainConfig,
    config_from_dict,
    dump_config,
    load_config,
    parse_overrides,
)
from mapfeat.train.data import (  # noqa: E402
    DriveletDataset,
    encode_map14,
    encode_map56,
    reduce_other_roads,
    split_drives,
)
from mapfeat.train.model import Discriminator, build_model  # noqa: E402
from mapfeat.train.objective import (  # noqa: E402
    Objective,
    comfort_loss,
    discriminator_loss,
    generator_adversarial_loss,
)
from mapfeat.train.routemap import RouteMapRenderer  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PIPELINES = ROOT / "pipelines"
T0_US = 1_700_000_000_000_000
STEP_US = 100_000


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """One torch thread: on a shared 2-core machine OpenMP spin-waiting with 2 threads can
    make every step several times slower. Restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _png(rgb: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    return buf.getvalue()


def _sine_graph(length_m: float = 3000.0, amp: float = 40.0, wave: float = 300.0):
    """A fake RoadGraph: one long winding road (edge 0) split in 2 edges, ids 10 and 11."""
    x = np.arange(0.0, length_m + 1.0, 2.0)
    y = amp * np.sin(2 * math.pi * x / wave)
    xy = np.column_stack([x, y])
    mid = len(xy) // 2
    geom = np.concatenate([xy[: mid + 1], xy[mid:]])
    offsets = np.array([0, mid + 1, len(geom)])
    ids = np.array([10, 11])
    return SimpleNamespace(
        geom_offsets=offsets,
        geom_xy=geom,
        edge_reverse=np.array([-1, -1]),
        edge_index=lambda e: np.array([{10: 0, 11: 1}.get(int(v), -1) for v in e]),
        edge_id=ids,
    )


def _drive_tables(drive: int, steps: int, seg_break: int | None = None):
    rng = np.random.default_rng(drive)
    t = np.arange(steps)
    ts = T0_US + drive * 10**9 + t * STEP_US
    phase = rng.uniform(0, 2 * math.pi)
    fh10 = 30.0 * np.sin(2 * math.pi * t / 80.0 + phase)
    limit = np.where((t // 60 + drive) % 2 == 0, 30.0, 50.0)
    steer = np.empty(steps)
    speed = np.empty(steps)
    steer[5:], steer[:5] = 2.0 * fh10[:-5], 2.0 * fh10[0]
    speed[5:], speed[:5] = 0.9 * limit[:-5], 0.9 * limit[0]
    segment = np.zeros(steps, dtype=np.int32)
    if seg_break is not None:
        segment[seg_break:] = 1
    s_m = (t * 1.0).astype(np.float64)  # 10 m/s along the road
    if seg_break is not None:
        s_m[seg_break:] -= s_m[seg_break]
    dist = np.where(t % 50 < 40, 40.0 - (t % 50), np.nan)
    other = [[-90.0, 45.0] if i % 3 else None for i in range(steps)]
    feats = pd.DataFrame(
        {
            "ts": pd.to_datetime(ts, unit="us", utc=True),
            "segment": segment,
            "s_m": s_m,
            "edge_id": np.full(steps, 10, dtype=np.int64),
            "dist_intersection_m": dist,
            "dist_traffic_light_m": np.nan,
            "dist_pedestrian_crossing_m": dist * 2,
            "dist_yield_sign_m": np.nan,
            "speed_limit_kmh": limit,
            "free_flow_speed_kmh": limit * 0.8,
            "curvature_1pm": np.abs(fh10) / 1000.0,
            "turn_number": np.where(np.isfinite(dist), 2, 0).astype(np.int16),
            "our_road_heading_deg": np.where(np.isfinite(dist), 90.0, np.nan),
            "other_roads_heading_deg": other,
            "future_heading_1m_deg": fh10 / 10,
            "future_heading_5m_deg": fh10 / 2,
            "future_heading_10m_deg": fh10,
            "future_heading_20m_deg": fh10 * 1.5,
            "future_heading_50m_deg": fh10 * 2,
        }
    )
    can = pd.DataFrame(
        {"ts": pd.to_datetime(ts, unit="us", utc=True), "steering_deg": steer, "speed_kmh": speed}
    )
    images = []
    for i in range(steps):
        img = np.zeros((16, 32, 3), dtype=np.uint8)
        img[..., 0] = i % 256
        img[:, :16, 1] = np.uint8(128 + 3 * fh10[i])
        img[:, 16:, 2] = np.uint8(128 + 2 * (limit[i] - 40))
        images.append(_png(img))
    frames = pd.DataFrame(
        {"ts": pd.to_datetime(ts, unit="us", utc=True), "camera": "front", "image": images}
    )
    route = pd.DataFrame(
        {"segment": [0, 0, 1, 1], "seq": [0, 1, 0, 1], "edge_id": [10, 11, 10, 11]}
    )
    if seg_break is None:
        route = route[route.segment == 0]
    return feats, can, frames, route, steer, speed


def make_store(root: Path, n_drives: int = 5, steps: int = 160, frames: bool = True) -> dict:
    """Write a synthetic store; returns the true CAN arrays per drive id."""
    from mapfeat.store import Store

    store = Store(root)
    truth = {}
    for d in range(n_drives):
        did = f"{d:04d}"
        feats, can, fr, route, steer, speed = _drive_tables(
            d, steps, seg_break=steps // 2 if d == 0 else None
        )
        store.write("features", did, feats, {"fingerprint": "test"})
        store.write("can", did, can, {"fingerprint": "test"})
        store.write("route", did, route, {"fingerprint": "test"})
        if frames:
            store.write("frames", did, fr, {"fingerprint": "test"})
        truth[did] = (feats["ts"].to_numpy(), steer, speed)
    return truth


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("train_store")
    truth = make_store(root)
    return root, truth


def small_config(**over) -> TrainConfig:
    base = {
        "data.image_width": 32,
        "data.image_height": 16,
        "data.route_map_size": 16,
        "data.route_map_extent_m": 64.0,
        "model.camera": True,
        "model.route_map": True,
        "model.map_features": True,
        "model.cnn_channels": [8, 16],
        "model.cnn_blocks": [1, 1],
        "model.route_channels": [8, 8],
        "model.fusion_width": 32,
        "split.val_fraction": 0.2,
        "split.test_fraction": 0.2,
        "trainer.device": "cpu",
    }
    base.update(over)
    return TrainConfig().replace(base)


# --------------------------------------------------------------------------- encodings


def test_map14_encoding_hand_values():
    tbl = pa.table(
        {
            "dist_intersection_m": pa.array([0.5, 4.0, None, 250.0], pa.float32()),
            "dist_traffic_light_m": pa.array([None, 1.0, 2.0, 0.0], pa.float32()),
            "dist_pedestrian_crossing_m": pa.array([10.0, None, None, None], pa.float32()),
            "dist_yield_sign_m": pa.array([None] * 4, pa.float32()),
            "speed_limit_kmh": pa.array([50.0, 30.0, None, 120.0], pa.float32()),
            "free_flow_speed_kmh": pa.array([40.0, None, 20.0, 100.0], pa.float32()),
            "curvature_1pm": pa.array([0.01, 0.1, None, 0.0], pa.float32()),
            "turn_number": pa.array([2, 0, None, 1], pa.int16()),
        }
    )
    m = encode_map14(tbl)
    assert m.shape == (4, 8) and m.dtype == np.float32
    np.testing.assert_allclose(m[:, 0], [1.0, 0.25, 0.0, 1 / 250], rtol=1e-6)
    np.testing.assert_allclose(m[:, 1], [0.0, 1.0, 0.5, 1.0], rtol=1e-6)
    np.testing.assert_allclose(m[:, 2], [0.1, 0, 0, 0], rtol=1e-6)
    np.testing.assert_allclose(m[:, 3], 0.0)
    np.testing.assert_allclose(m[:, 4], [0.5, 0.3, 0.0, 1.2], rtol=1e-6)
    np.testing.assert_allclose(m[:, 6], [0.2, 1.0, 0.0, 0.0], rtol=1e-6)
    np.testing.assert_allclose(m[:, 7], [0.5, 0.0, 0.0, 0.25], rtol=1e-6)


def test_other_roads_reductions():
    col = pa.array([[-90.0, 45.0, 170.0], [], None, [10.0, -10.0], [-30.0]], pa.list_(pa.float32()))
    near = reduce_other_roads(col, "nearest_straight")
    np.testing.assert_allclose(near, [45.0, np.nan, np.nan, 10.0, -30.0])
    mean = reduce_other_roads(pa.array([[80.0, 100.0], [170.0, -170.0]]), "circular_mean")
    np.testing.assert_allclose(np.abs(mean), [90.0, 180.0], atol=1e-4)
    tbl = pa.table(
        {
            "our_road_heading_deg": pa.array([90.0, None]),
            "other_roads_heading_deg": pa.array([[-90.0, 45.0], None]),
            **{f"future_heading_{d}m_deg": pa.array([-180.0, 0.0]) for d in (1, 5, 10, 20, 50)},
        }
    )
    m = encode_map56(tbl)
    np.testing.assert_allclose(m[0], [0.5, 0.25, -1, -1, -1, -1, -1])
    np.testing.assert_allclose(m[1], 0.0)


# --------------------------------------------------------------------------- split, data


def test_split_deterministic_disjoint_and_seeded():
    ids = [f"{i:05d}" for i in range(20)]
    cfg = TrainConfig().split
    a, b = split_drives(ids, cfg), split_drives(list(reversed(ids)), cfg)
    assert a == b
    assert sorted(a["train"] + a["val"] + a["test"]) == ids
    assert len(a["val"]) == 4 and len(a["test"]) == 4
    assert not set(a["train"]) & set(a["val"] + a["test"])
    other = split_drives(ids, TrainConfig().replace({"split.seed": 7}).split)
    assert other != a
    two = split_drives(["x", "y"], cfg)
    assert len(two["train"]) == 1 and len(two["test"]) == 1 and two["val"] == []
    assert split_drives(["x"], cfg) == {"train": ["x"], "val": [], "test": []}
    three = split_drives(["x", "y", "z"], cfg)
    assert len(three["train"]) == 1 and len(three["val"]) == 1 and len(three["test"]) == 1


def test_dataset_targets_frames_history_and_breaks(store_dir):
    root, truth = store_dir
    cfg = small_config(**{"model.route_map": False})
    ds = DriveletDataset(root, ["0000", "0001"], cfg, progress=False)
    o, k = cfg.data.drivelet_steps, cfg.data.frames_per_step
    # normalisation from exactly these drives' CAN values
    allsteer = np.concatenate([truth["0000"][1], truth["0001"][1]])
    assert ds.norm["steering_deg"]["mean"] == pytest.approx(allsteer.mean())
    assert ds.norm["steering_deg"]["std"] == pytest.approx(allsteer.std())
    b = ds.__getitems__(range(len(ds)))
    assert b["frames"].shape == (len(ds), o + k - 1, 3, 16, 32)
    assert b["map14"].shape == (len(ds), o, 20, 8) and b["map56"].shape == (len(ds), o, 7)
    assert b["target"].shape == (len(ds), o, 2, 2)
    rows = b["index"].numpy()
    # targets: steering 0.5 s and 1 s ahead, de-normalised, equal the CAN truth
    st = ds.norm["steering_deg"]
    for h, hsteps in enumerate((5, 10)):
        got = b["target"][..., h, 0].numpy() * st["std"] + st["mean"]
        np.testing.assert_allclose(got, ds.steering[rows + hsteps], atol=1e-3)
    # frames: red channel holds the row index within the drive; the k frames of step j
    # are rows j-k+1..j (for drive 0001 rows are offset by drive 0000's length)
    local = rows[:, 0] - ds.row_offsets[ds.drive_index[rows[:, 0]]]
    red = b["frames"][:, :, 0, 0, 0].numpy().astype(int)
    np.testing.assert_array_equal(red[:, 0], (local - (k - 1)) % 256)
    np.testing.assert_array_equal(red[:, -1], (local + o - 1) % 256)
    # drive 0000 breaks into two segments at row 80: no drivelet crosses it, and none
    # starts before k-1 rows into a segment or ends within 10 rows of its end
    d0 = rows[ds.drive_index[rows[:, 0]] == 0]
    seg = (d0 >= 80).astype(int)
    assert (seg == seg[:, :1]).all()
    assert ((d0 % 80) >= k - 1).all() and ((d0 % 80) <= 80 - 1 - 10).all()
    # history is clipped at the segment start (repeats the first row)
    first = np.flatnonzero(rows[:, 0] == k - 1)[0]
    hist = b["map14"][first, 0].numpy()
    np.testing.assert_allclose(hist[: 20 - k], np.repeat(ds.map14[0][None], 20 - k, axis=0))
    np.testing.assert_allclose(hist[-1], ds.map14[k - 1])


def test_dataloader_workers_and_stride(store_dir):
    from mapfeat.train.trainer import _collate

    root, _ = store_dir
    cfg = small_config(**{"model.route_map": False})
    ds = DriveletDataset(root, ["0002"], cfg, progress=False)
    loader = torch.utils.data.DataLoader(ds, batch_size=8, num_workers=1, collate_fn=_collate)
    got = next(iter(loader))
    want = ds.__getitems__(range(8))
    assert set(got) == set(want)
    assert all(torch.equal(got[k], want[k]) for k in want)
    # stride 3 keeps every third start of each run; max_drivelets an even subset
    s3 = DriveletDataset(root, ["0002"], cfg.replace({"data.stride": 3}), progress=False)
    np.testing.assert_array_equal(s3.starts, ds.starts[::3])
    few = DriveletDataset(root, ["0002"], cfg.replace({"data.max_drivelets": 10}), progress=False)
    assert len(few) == 10 and set(few.starts) <= set(ds.starts)
    assert few.starts[0] == ds.starts[0] and few.starts[-1] == ds.starts[-1]


def test_corrupt_frame_is_a_one_line_error(tmp_path):
    from mapfeat.store import Store

    make_store(tmp_path, n_drives=1, steps=40)
    store = Store(tmp_path)
    frames = store.read("frames", "0000")
    frames.loc[7, "image"] = b"not a png"
    store.write("frames", "0000", frames, {"fingerprint": "bad"})
    with pytest.raises(StoreError, match="drive 0000 camera front: frame 7 cannot be decoded"):
        DriveletDataset(tmp_path, ["0000"], small_config(**{"model.route_map": False}))


def test_dataset_rejects_store_without_features(tmp_path):
    from mapfeat.train.data import check_store, connect

    with pytest.raises(StoreError, match="no features"):
        check_store(connect(tmp_path), small_config(**{"model.route_map": False}))


# --------------------------------------------------------------------------- route map


def test_route_map_heading_up_geometry():
    # a road due east with a crossing road 30 m ahead; the car drives east at s = 100 m
    geom = np.array([[0.0, 0.0], [400.0, 0.0], [130.0, -100.0], [130.0, 100.0]])
    g = SimpleNamespace(geom_offsets=np.array([0, 2, 4]), geom_xy=geom, edge_reverse=None)
    r = RouteMapRenderer(g, size=32, extent_m=96.0)  # 3 m per pixel, car at row 24, col 16
    img = r.render(np.array([0]), np.array([100.0, np.nan]))
    assert img.shape == (2, 2, 32, 32) and img.dtype == np.uint8
    route, roads = img[0, 1] > 0, img[0, 0] > 0
    # heading-up: the eastward route is the vertical centre column, ahead (rows 0..24)
    assert route[:, 16].sum() >= 30 and route.sum() == route[:, 16].sum()
    # the crossing road, 30 m ahead, is a horizontal line at row 24 - 10 = 14
    cross = np.flatnonzero(roads.sum(axis=1) >= 30)
    assert list(cross) == [14]
    assert not img[1].any()  # NaN position: blank image
    # driving west on the same road flips it: the crossing is now behind (row 34: off image)
    rev = SimpleNamespace(
        geom_offsets=np.array([0, 2, 4]),
        geom_xy=np.array([[400.0, 0.0], [0.0, 0.0], [130.0, -100.0], [130.0, 100.0]]),
        edge_reverse=None,
    )
    img2 = RouteMapRenderer(rev, 32, 96.0).render(np.array([0]), np.array([300.0]))
    assert list(np.flatnonzero((img2[0, 0] > 0).sum(axis=1) >= 30)) == []
    left_turn = RouteMapRenderer(rev, 32, 96.0).render(np.array([0]), np.array([240.0]))
    assert list(np.flatnonzero((left_turn[0, 0] > 0).sum(axis=1) >= 30)) == [24 - 10]


# --------------------------------------------------------------------------- overfitting


def _overfit(cfg: TrainConfig, batch: dict, disc=None, max_steps: int = 400, lr: float = 1e-2):
    """Fit one batch until G's loss (or, with D, its accuracy term) falls by 90%.

    Returns the fraction by which it fell (stops as soon as it reaches 90%).
    """
    torch.manual_seed(0)
    model, _ = build_model(cfg)
    norm = {"steering_deg": {"mean": 0, "std": 1}, "speed_kmh": {"mean": 0, "std": 1}}
    obj = Objective(cfg, norm)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    key = "accuracy" if disc is not None else "total"
    first = None
    for _ in range(max_steps):
        terms = obj.generator_terms(model(batch), batch["target"], disc)
        value = float(terms[key].detach())
        first = value if first is None else first
        if value <= 0.1 * first:
            break
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
    assert disc is None or "human" in terms
    return 1 - value / first


@pytest.mark.parametrize("branch", ["camera", "route_map", "map_features", "comfort", "human_like"])
def test_each_branch_overfits_a_tiny_batch(store_dir, branch):
    root, _ = store_dir
    over = {"model.camera": False, "model.route_map": False, "model.map_features": False}
    if branch in ("camera", "route_map", "map_features"):
        over[f"model.{branch}"] = True
    else:
        over.update({"model.map_features": True, f"objective.{branch}": True})
    cfg = small_config(**over)
    renderer = RouteMapRenderer(_sine_graph(), 16, 64.0) if cfg.model.route_map else None
    ds = DriveletDataset(root, ["0001"], cfg, renderer=renderer, progress=False)
    idx = np.linspace(0, len(ds) - 1, 8).round().astype(int)
    batch = ds.__getitems__(idx)
    # with D fixed, −log D(B̂) is bounded below by 0 and need not fall by 90%: for the
    # human-like model, judge the accuracy part of G's objective
    disc = build_model(cfg)[1] if branch == "human_like" else None
    drop = _overfit(cfg, batch, disc)
    assert drop >= 0.9, f"{branch}: loss fell by only {drop:.0%}"


# --------------------------------------------------------------------------- objective


def test_comfort_loss_hand_computed():
    s = torch.tensor([0.0, 1.0, 4.0, 9.0, 16.0])  # second differences 2, 2, 2 -> 6
    v = torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0])  # 1, -2, 1 -> 4
    pred = torch.stack([s, v], dim=-1)[None]  # [1, O=5, 2]
    # (6 + 0.5 * 4) / (1/10)^2 = 800
    assert float(comfort_loss(pred, lam=0.5, f_hz=10.0)) == pytest.approx(800.0)
    # batch mean; a straight line has no comfort cost; f = 5 Hz divides by 0.04
    line = torch.stack([torch.arange(5.0), 3 * torch.arange(5.0)], dim=-1)[None]
    both = torch.cat([pred, line])
    assert float(comfort_loss(both, lam=0.5, f_hz=10.0)) == pytest.approx(400.0)
    assert float(comfort_loss(pred, lam=1.0, f_hz=5.0)) == pytest.approx(10 * 25)
    # the Objective applies ζ1 and uses only the 0.5 s head; units=physical rescales
    cfg = TrainConfig().replace(
        {"objective.comfort": True, "objective.zeta1": 0.1, "objective.lambda_speed": 0.5}
    )
    norm = {"steering_deg": {"mean": 5.0, "std": 2.0}, "speed_kmh": {"mean": 1.0, "std": 3.0}}
    p4 = torch.stack([pred, torch.zeros_like(pred)], dim=2)  # [1, O, n_h=2, 2]
    terms = Objective(cfg, norm).generator_terms(p4, p4.clone())
    assert float(terms["comfort"]) == pytest.approx(800.0)
    assert float(terms["total"]) == pytest.approx(80.0)
    phys = Objective(cfg.replace({"objective.units": "physical"}), norm).generator_terms(p4, p4)
    assert float(phys["comfort"]) == pytest.approx((2 * 6 + 0.5 * 3 * 4) * 100)


def test_accuracy_and_comfort_share_units_on_z_scores():
    """On z-scores, accuracy / comfort must be the ratio it has in degrees and km/h.

    Known small errors (10° of steering, 2 km/h of speed, far below one std) and known
    second differences: in physical units SmoothL1 (β = 1°, 1 km/h) is |e| − 0.5, so the
    paper's ratio is fixed by hand; the normalised objective must give the same ratio, per
    channel, and its terms must be the physical ones divided by the std.
    """
    std_s, std_v = 85.0, 18.0
    norm = {
        "steering_deg": {"mean": 10.0, "std": std_s},
        "speed_kmh": {"mean": 30.0, "std": std_v},
    }
    cfg = TrainConfig().replace({"objective.comfort": True, "data.horizon2_s": 0.0})
    o = cfg.data.drivelet_steps
    steps = torch.arange(float(o))
    for ch, std, err in ((0, std_s, 10.0), (1, std_v, 2.0)):
        truth = torch.zeros(1, o, 1, 2)
        pred = truth.clone()
        pred[0, :, 0, ch] = err + 0.1 * steps**2  # error >= err, second difference 0.2
        # hand: accuracy Σ_o (|e_o| − 0.5); comfort (O − 2) · 0.2 / 0.01
        acc_phys = float(((err + 0.1 * steps**2) - 0.5).sum())
        com_phys = (o - 2) * 0.2 * 100.0
        z = (pred - torch.tensor([10.0, 30.0])) / torch.tensor([std_s, std_v])
        zt = (truth - torch.tensor([10.0, 30.0])) / torch.tensor([std_s, std_v])
        terms = Objective(cfg, norm).generator_terms(z, zt)
        assert float(terms["accuracy"]) * std == pytest.approx(acc_phys, rel=1e-4)
        assert float(terms["comfort"]) * std == pytest.approx(com_phys, rel=1e-4)
        ratio = float(terms["accuracy"]) / float(terms["comfort"])
        assert ratio == pytest.approx(acc_phys / com_phys, rel=1e-4)
        phys = Objective(cfg.replace({"objective.units": "physical"}), norm)
        pt = phys.generator_terms(z, zt)
        assert float(pt["accuracy"]) == pytest.approx(acc_phys, rel=1e-4)
    # SmoothL1 keeps torch's definition at β = 1 and its quadratic zone below β
    from mapfeat.train.objective import smooth_l1

    e = torch.tensor([[-3.0, 0.25], [0.5, 2.0]])
    ref = torch.nn.functional.smooth_l1_loss(e, torch.zeros_like(e), reduction="none")
    assert torch.allclose(smooth_l1(e, 1.0), ref)
    got = smooth_l1(e, torch.tensor([1.0, 0.5]))
    assert torch.allclose(got, torch.tensor([[2.5, 0.0625], [0.125, 1.75]]))


def test_adversarial_steps_move_d_and_g_the_right_way(store_dir):
    from mapfeat.train.trainer import train_step

    root, _ = store_dir
    cfg = small_config(
        **{
            "model.camera": False,
            "model.route_map": False,
            "objective.human_like": True,
            "objective.zeta2": 100.0,
            "objective.d_lr": 1e-3,
        }
    )
    ds = DriveletDataset(root, ["0002"], cfg, progress=False)
    batch = ds.__getitems__(range(16))
    torch.manual_seed(1)
    model, disc = build_model(cfg)
    obj = Objective(cfg, ds.norm)
    opt_g = torch.optim.Adam(model.parameters(), lr=1e-3)
    opt_d = torch.optim.Adam(disc.parameters(), lr=cfg.objective.d_lr)
    for _ in range(3):
        with torch.no_grad():
            pred0 = model(batch)
            d_before = float(obj.discriminator_terms(pred0, batch["target"], disc))
        d_snapshot = {k: v.clone() for k, v in disc.state_dict().items()}
        # D's step alone (a G step with lr 0 leaves G untouched)
        for gr in opt_g.param_groups:
            gr["lr"] = 0.0
        train_step(model, disc, opt_g, opt_d, obj, batch)
        with torch.no_grad():
            d_after = float(obj.discriminator_terms(model(batch), batch["target"], disc))
        assert d_after < d_before, "D's BCE must fall on its step"
        # G's step alone (D frozen at lr 0): −log D(B̂) must fall
        for gr in opt_g.param_groups:
            gr["lr"] = 1e-3
        for gr in opt_d.param_groups:
            gr["lr"] = 0.0
        with torch.no_grad():
            h_before = float(generator_adversarial_loss(disc(obj.drivelet(model(batch)))))
        d_state = {k: v.clone() for k, v in disc.state_dict().items()}
        train_step(model, disc, opt_g, opt_d, obj, batch)
        with torch.no_grad():
            h_after = float(generator_adversarial_loss(disc(obj.drivelet(model(batch)))))
        assert h_after < h_before, "G's −log D(B̂) must fall on its step"
        assert all(torch.equal(d_state[k], v) for k, v in disc.state_dict().items())
        assert any(not torch.equal(d_snapshot[k], v) for k, v in disc.state_dict().items())
        for gr in opt_d.param_groups:
            gr["lr"] = cfg.objective.d_lr


def test_discriminator_shape_and_loss_values():
    disc = Discriminator(5, 10)
    n_linear = sum(isinstance(m, torch.nn.Linear) for m in disc.modules())
    assert n_linear == 3
    assert disc(torch.zeros(4, 5, 2)).shape == (4,)
    z = torch.zeros(3)
    assert float(discriminator_loss(z, z)) == pytest.approx(2 * math.log(2))
    assert float(generator_adversarial_loss(torch.full((2,), 2.0))) == pytest.approx(
        math.log(1 + math.exp(-2.0))
    )


# --------------------------------------------------------------------------- configs


@pytest.mark.parametrize("path", sorted(PIPELINES.glob("model*.toml")), ids=lambda p: p.stem)
def test_pipeline_configs_round_trip(path, tmp_path):
    cfg = load_config(path)
    out = tmp_path / "c.toml"
    dump_config(cfg, out)
    assert load_config(out) == cfg
    assert cfg.name


def test_table1_configs_add_one_module_each():
    cfgs = [load_config(p) for p in sorted(PIPELINES.glob("model*.toml"))]
    assert len(cfgs) == 5
    flags = [
        (
            c.model.camera,
            c.model.route_map,
            c.model.map_features,
            c.objective.comfort,
            c.objective.human_like,
        )
        for c in cfgs
    ]
    assert flags == [
        (True, False, False, False, False),
        (True, True, False, False, False),
        (True, True, True, False, False),
        (True, True, True, True, False),
        (True, True, True, True, True),
    ]
    c5 = cfgs[-1]
    assert (c5.data.drivelet_steps, c5.data.frames_per_step, c5.trainer.batch_size) == (5, 3, 16)
    assert (c5.objective.lambda_speed, c5.objective.zeta1, c5.objective.zeta2) == (1.0, 0.1, 1.0)
    assert c5.trainer.lr == 1e-4 and c5.objective.d_lr == 1e-4


def test_config_round_trip_non_defaults(tmp_path):
    cfg = TrainConfig().replace(
        {
            "name": 'quote " and ü',
            "data": {"drivelet_steps": 7, "camera": "left", "horizon2_s": 0.0},
            "model.cnn_channels": [64, 128, 256, 512],
            "model.cnn_blocks": [3, 4, 6, 3],
            "objective.loss": "l1",
            "trainer.lr": 3.5e-5,
        }
    )
    text = dump_config(cfg, tmp_path / "x.toml")
    assert load_config(tmp_path / "x.toml") == cfg
    assert config_from_dict(__import__("tomllib").loads(text)) == cfg
    assert cfg.data.horizons == (5,)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[model]\ncamra = true\n", r"unknown key 'camra' in \[model\]"),
        ("[modle]\n", "unknown key 'modle'"),
        ("[trainer]\nbatch_size = 'big'\n", r"\[trainer\] batch_size must be an integer"),
        ("[trainer]\nbatch_size = 0\n", "batch_size must be >= 1"),
        ("[objective]\ncomfort = true\n[data]\ndrivelet_steps = 2\n", "comfort needs"),
        ("[data]\nimage_width = 4\n", "smaller than the camera CNN"),
        ("[model]\ncamera = false\n", "at least one of"),
        ("[data]\nhorizon_s = 0.55\n", "multiple of step_s"),
        ("[model]\ncnn_channels = [8]\n", "same length"),
        ("not toml ===", "not valid TOML"),
    ],
)
def test_bad_configs_are_one_line_errors(tmp_path, text, match):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match) as err:
        load_config(p)
    assert "\n" not in str(err.value).strip() and str(p) in str(err.value)


def test_overrides_parse_and_apply():
    over = parse_overrides(["trainer.epochs=3", "model.camera=false", "data.camera=left"])
    assert over == {"trainer.epochs": 3, "model.camera": False, "data.camera": "left"}
    cfg = load_config(PIPELINES / "model5_human_like.toml", over)
    assert cfg.trainer.epochs == 3 and not cfg.model.camera and cfg.data.camera == "left"
    with pytest.raises(ConfigError, match="unknown key"):
        load_config(PIPELINES / "model5_human_like.toml", {"trainer.epoch": 1})


# --------------------------------------------------------------------------- CLI + run


def _cli(*args: str) -> int:
    from mapfeat.cli import main

    return main(list(args))


def test_cli_two_step_training_resume_and_predict(store_dir, tmp_path, capsys):
    from mapfeat.train.trainer import load_run, predict

    root, truth = store_dir
    cfg = small_config(
        **{
            "model.route_map": False,
            "objective.comfort": True,
            "objective.human_like": True,
            "trainer.max_steps_per_epoch": 2,
            "trainer.batch_size": 4,
            "trainer.log_every": 1,
        }
    )
    conf = tmp_path / "c.toml"
    dump_config(cfg, conf)
    run = tmp_path / "run"
    args = ["train", "--store", str(root), "--config", str(conf), "--out", str(run), "--quiet"]
    assert _cli(*args) == 0
    for name in ("config.toml", "split.json", "norm.json", "run.json", "log.jsonl"):
        assert (run / name).is_file(), name
    assert load_config(run / "config.toml") == cfg
    lines = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    steps = [x for x in lines if x["event"] == "step"]
    assert [x["global_step"] for x in steps] == [1, 2]
    assert all(math.isfinite(x["loss"]) and "d_loss" in x and "comfort" in x for x in steps)
    epoch = [x for x in lines if x["event"] == "epoch"]
    assert len(epoch) == 1 and "val_mae_steering_deg" in epoch[0]
    state = torch.load(run / "checkpoints" / "epoch_001.pt", weights_only=True)
    assert {"model", "disc", "opt_g", "opt_d", "epoch"} <= set(state)
    split = json.loads((run / "split.json").read_text())
    assert sorted(split["train"] + split["val"] + split["test"]) == sorted(truth)
    # norm from the training split only
    train_steer = np.concatenate([truth[d][1] for d in split["train"]])
    norm = json.loads((run / "norm.json").read_text())
    assert norm["steering_deg"]["mean"] == pytest.approx(train_steer.mean())

    # refusing to overwrite; resuming to 2 epochs adds one checkpoint
    assert _cli(*args) == 2
    assert "not empty" in capsys.readouterr().err
    assert _cli(*args, "--resume", "--epochs", "2") == 0
    assert (run / "checkpoints" / "epoch_002.pt").is_file()
    lines = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [x["global_step"] for x in lines if x["event"] == "step"] == [1, 2, 3, 4]

    model, cfg2, split2, norm2 = load_run(run)
    assert cfg2.trainer.epochs == 2 and split2 == split and norm2 == norm
    df = predict(run, root, progress=False)
    assert list(df.columns[:8]) == [
        "drive_id",
        "ts",
        "ts_target",
        "segment",
        "steering_pred",
        "speed_pred",
        "steering_true",
        "speed_true",
    ]
    assert {"steering_pred_1s", "speed_true_1s"} <= set(df.columns)
    assert set(df["drive_id"]) == set(split["test"])
    assert str(df["ts"].dtype) == "datetime64[us, UTC]"
    # the true values are the CAN values 0.5 s and 1 s after ts
    did = split["test"][0]
    ts, steer, speed = truth[did]
    sub = df[df.drive_id == did]
    pos = np.searchsorted(ts, sub["ts"].to_numpy())
    np.testing.assert_allclose(sub["steering_true"], steer[pos + 5], atol=1e-3)
    np.testing.assert_allclose(sub["speed_true_1s"], speed[pos + 10], atol=1e-3)
    assert np.isfinite(sub["steering_pred"]).all()
    assert len(sub) == len(ts) - 2 - 10  # k-1 rows of frames at the start, 1 s at the end


def test_resumed_run_equals_uninterrupted_run(store_dir, tmp_path):
    from mapfeat.train.trainer import train

    root, _ = store_dir
    cfg = small_config(
        **{
            "model.camera": False,
            "model.route_map": False,
            "objective.human_like": True,
            "trainer.max_steps_per_epoch": 3,
            "trainer.batch_size": 4,
            "trainer.epochs": 2,
            "trainer.lr": 1e-3,
        }
    )
    train(root, cfg, tmp_path / "a", progress=False)
    train(root, cfg, tmp_path / "b", epochs=1, progress=False)
    train(root, None, tmp_path / "b", resume=True, epochs=2, progress=False)
    a = torch.load(tmp_path / "a" / "checkpoints" / "epoch_002.pt", weights_only=True)
    b = torch.load(tmp_path / "b" / "checkpoints" / "epoch_002.pt", weights_only=True)
    for part in ("model", "disc"):
        assert a[part].keys() == b[part].keys()
        assert all(torch.equal(a[part][k], b[part][k]) for k in a[part])
    first = torch.load(tmp_path / "b" / "checkpoints" / "epoch_001.pt", weights_only=True)
    assert not all(torch.equal(first["model"][k], b["model"][k]) for k in b["model"])
    # a different config on resume is refused
    with pytest.raises(ConfigError, match="differs"):
        train(root, cfg.replace({"trainer.lr": 5e-3}), tmp_path / "b", resume=True)


def test_cli_bad_inputs_leave_nothing(store_dir, tmp_path, capsys):
    root, _ = store_dir
    bad = tmp_path / "bad.toml"
    bad.write_text("[trainer]\nepocs = 1\n")
    run = tmp_path / "run"
    assert _cli("train", "--store", str(root), "--config", str(bad), "--out", str(run)) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown key 'epocs'" in err and len(err.splitlines()) == 1
    assert not run.exists()
    good = tmp_path / "good.toml"
    dump_config(small_config(**{"model.route_map": False}), good)
    empty = tmp_path / "empty_store"
    empty.mkdir()
    assert _cli("train", "--store", str(empty), "--config", str(good), "--out", str(run)) == 2
    assert "no features" in capsys.readouterr().err
    assert not run.exists()
    # route map without a graph
    rm = tmp_path / "rm.toml"
    dump_config(small_config(), rm)
    assert _cli("train", "--store", str(root), "--config", str(rm), "--out", str(run)) == 2
    assert "--graph" in capsys.readouterr().err
    assert not run.exists()


# --------------------------------------------------------------------------- simulated store


@pytest.fixture(scope="module")
def sim_store(tmp_path_factory) -> tuple[Path, Path]:
    """A small store made by the real pipeline: simulate → graph → ingest → match → extract."""
    from mapfeat.cli import main
    from mapfeat.simulate import SimConfig, simulate

    work = tmp_path_factory.mktemp("train_sim")
    sim, graph, store = work / "sim", work / "graph", work / "store"
    simulate(
        sim,
        SimConfig(seed=5, minutes=0.75, drives=3, image_width=64, image_height=32, progress=False),
    )
    for argv in (
        ["graph", "--osm", str(sim / "town.osm"), "--out", str(graph)],
        ["ingest", "--src", str(sim), "--store", str(store)],
        ["match", "--graph", str(graph), "--store", str(store)],
        ["extract", "--graph", str(graph), "--store", str(store)],
    ):
        assert main(argv) == 0, argv
    return store, graph


def test_model5_trains_on_a_simulated_store_and_predicts(sim_store, tmp_path):
    from mapfeat.store import open_store
    from mapfeat.train.trainer import predict

    store, graph = sim_store
    run = tmp_path / "run5"
    argv = [
        "train",
        "--store",
        str(store),
        "--config",
        str(PIPELINES / "model5_human_like.toml"),
        "--out",
        str(run),
        "--graph",
        str(graph),
        "--set",
        "trainer.max_steps_per_epoch=2",
        "--set",
        "trainer.log_every=1",
        "--quiet",
    ]
    assert _cli(*argv) == 0
    info = json.loads((run / "run.json").read_text())
    assert info["graph"] == str(graph.resolve()) and info["store"] == str(store.resolve())
    lines = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    steps = [x for x in lines if x["event"] == "step"]
    assert len(steps) == 2 and all({"comfort", "human", "d_loss"} <= set(x) for x in steps)
    split = json.loads((run / "split.json").read_text())
    assert len(split["test"]) == 1 and len(split["val"]) == 1 and len(split["train"]) == 1
    df = predict(run, store, progress=False)
    assert len(df) > 100 and set(df.drive_id) == set(split["test"])
    # steering_true / speed_true are the samples' CAN values at ts + 0.5 s
    con = open_store(store)
    truth = con.sql(
        "SELECT drive_id, ts, steering_deg, speed_kmh FROM samples WHERE drive_id = ?",
        params=[split["test"][0]],
    ).df()
    m = df.merge(
        truth.rename(columns={"ts": "ts_target"}), on=["drive_id", "ts_target"], how="left"
    )
    np.testing.assert_allclose(m["steering_true"], m["steering_deg"], atol=1e-3)
    np.testing.assert_allclose(m["speed_true"], m["speed_kmh"], atol=1e-3)
    assert np.isfinite(df[["steering_pred", "speed_pred", "steering_pred_1s"]]).all().all()
    # the route maps of this store show the route under the car: channel 1 has pixels
    # in the column of the car on nearly every step
    from mapfeat.graph import RoadGraph
    from mapfeat.train.data import DriveletDataset
    from mapfeat.train.routemap import RouteMapRenderer

    cfg = load_config(run / "config.toml")
    ds = DriveletDataset(
        store,
        split["test"],
        cfg,
        norm=json.loads((run / "norm.json").read_text()),
        renderer=RouteMapRenderer(RoadGraph.load(graph), 32, 96.0),
        progress=False,
    )
    near_car = ds.routemap[:, 1, 20:26, 14:19].reshape(len(ds.routemap), -1).max(axis=1)
    assert (near_car > 0).mean() > 0.95
