"""Baselines of the report (training mean, persistence, gradient-boosted trees on the map
features) on a small store written through ``Store.write`` whose drives follow a known
rule: the steering at t + 0.5 s is ``2 × future_heading_10m_deg`` at t and the speed at
t + 0.5 s is ``0.9 × speed_limit_kmh`` at t, so the CAN value at t is the rule 5 steps
earlier."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from mapfeat.errors import InputError
from mapfeat.evaluate import RunPredictions, evaluate_predictions
from mapfeat.evaluate.baselines import Baseline, run_baselines
from mapfeat.evaluate.metrics import accuracy, prepare

T0_US = 1_700_000_000_000_000
N = 400


def _drive(d: int) -> tuple[pd.DataFrame, pd.DataFrame, np.ndarray, np.ndarray]:
    t = np.arange(N)
    ts = pd.to_datetime(T0_US + d * 10**9 + t * 100_000, unit="us", utc=True)
    fh = 30 * np.sin(2 * np.pi * t / (90 + 7 * d) + d)
    limit = np.where((t // 60 + d) % 2 == 0, 50.0, 80.0)
    dist = np.where(t % 50 < 40, 40.0 - (t % 50), np.nan)
    feats = pd.DataFrame(
        {
            "ts": ts,
            "segment": np.zeros(N, np.int32),
            "s_m": t * 1.0,
            "edge_id": np.full(N, 10, np.int64),
            "dist_intersection_m": dist,
            "dist_traffic_light_m": np.nan,
            "dist_pedestrian_crossing_m": np.nan,
            "dist_yield_sign_m": np.nan,
            "speed_limit_kmh": limit,
            "free_flow_speed_kmh": limit - 5,
            "curvature_1pm": np.abs(fh) / 1000,
            "turn_number": np.zeros(N, np.int16),
            "our_road_heading_deg": np.nan,
            "other_roads_heading_deg": [[] for _ in range(N)],
            "future_heading_1m_deg": fh / 10,
            "future_heading_5m_deg": fh / 2,
            "future_heading_10m_deg": fh,
            "future_heading_20m_deg": fh * 1.5,
            "future_heading_50m_deg": fh * 2,
        }
    )
    rule_s, rule_v = 2 * fh, 0.9 * limit  # the values 0.5 s later
    steer = np.r_[np.full(5, rule_s[0]), rule_s[:-5]]
    speed = np.r_[np.full(5, rule_v[0]), rule_v[:-5]]
    can = pd.DataFrame({"ts": ts, "steering_deg": steer, "speed_kmh": speed})
    return feats, can, steer, speed


@pytest.fixture(scope="module")
def store_and_run(tmp_path_factory):
    pytest.importorskip("sklearn")
    from mapfeat.store import Store
    from mapfeat.train.config import TrainConfig, dump_config

    root = tmp_path_factory.mktemp("bl")
    st = Store(root / "store")
    can_by_drive = {}
    train_vals = []
    for d in range(4):
        did = f"{d:04d}"
        feats, can, steer, speed = _drive(d)
        st.write("features", did, feats, {"fingerprint": "test"})
        st.write("can", did, can, {"fingerprint": "test"})
        can_by_drive[did] = can
        if d < 3:
            train_vals.append((steer, speed))
    run = root / "run"
    run.mkdir()
    cfg = TrainConfig().replace({"model.camera": False, "model.map_features": True})
    dump_config(cfg, run / "config.toml")
    (run / "split.json").write_text(
        json.dumps({"train": ["0000", "0001", "0002"], "val": [], "test": ["0003"]})
    )
    s = np.concatenate([v[0] for v in train_vals])
    v = np.concatenate([v[1] for v in train_vals])
    norm = {
        "steering_deg": {"mean": float(s.mean()), "std": float(s.std())},
        "speed_kmh": {"mean": float(v.mean()), "std": float(v.std())},
    }
    (run / "norm.json").write_text(json.dumps(norm))
    return st, run, norm, can_by_drive


def _test_rows(can: pd.DataFrame) -> pd.DataFrame:
    """Prediction rows of drive 0003 as a run would give them (the rule's truth)."""
    feats, _, _, _ = _drive(3)
    k = np.arange(20, N - 5)  # steps with 2 s of history and a target 0.5 s later
    return pd.DataFrame(
        {
            "drive_id": "0003",
            "ts": feats["ts"].iloc[k].to_numpy(),
            "steering_true": 2 * feats["future_heading_10m_deg"].to_numpy()[k],
            "speed_true": 0.9 * feats["speed_limit_kmh"].to_numpy()[k],
            "steering_pred": 0.0,
            "speed_pred": 0.0,
        }
    )


def test_each_baseline_against_its_definition(store_and_run):
    from mapfeat.store import open_store

    st, run, norm, can = store_and_run
    rows = _test_rows(can["0003"])
    con = open_store(st.root)
    try:
        mean, pers, gbt = run_baselines(con, run, rows)
    finally:
        con.close()
    assert [b.name for b in (mean, pers, gbt)] == [
        "baseline_train_mean",
        "baseline_persistence",
        "baseline_gbt_map",
    ]
    # training mean: the constant of norm.json
    assert np.all(mean.predictions["steering_pred"] == norm["steering_deg"]["mean"])
    assert np.all(mean.predictions["speed_pred"] == norm["speed_kmh"]["mean"])
    # persistence: the CAN row at the same timestamp, read here from the CAN table itself
    c = can["0003"].set_index("ts")
    want = c.loc[pd.DatetimeIndex(rows["ts"])]
    np.testing.assert_allclose(pers.predictions["steering_pred"], want["steering_deg"])
    np.testing.assert_allclose(pers.predictions["speed_pred"], want["speed_kmh"])
    # the trees learn the rule from the map features: far better than the mean and
    # than repeating the current value (the future heading is what the rule uses)
    score = {}
    for b in (mean, pers, gbt):
        df = rows.drop(columns=["steering_pred", "speed_pred"]).merge(
            b.predictions, on=["drive_id", "ts"]
        )
        score[b.name] = accuracy(prepare(df))
    assert score["baseline_gbt_map"]["A_s"] < 0.15 * score["baseline_train_mean"]["A_s"]
    assert score["baseline_gbt_map"]["A_s"] < 0.5 * score["baseline_persistence"]["A_s"]
    assert score["baseline_gbt_map"]["A_v"] < 1.0  # speed = 0.9 x limit, piecewise constant
    assert gbt.flags == {"map_features": True}


def test_baselines_in_the_report_tables_and_csv(store_and_run, tmp_path):
    from mapfeat.store import open_store

    st, run, _, can = store_and_run
    rows = _test_rows(can["0003"])
    noisy = rows.assign(
        steering_pred=rows["steering_true"] + np.random.default_rng(0).normal(0, 5, len(rows)),
        speed_pred=rows["speed_true"] + 1.0,
    )
    con = open_store(st.root)
    try:
        bl = run_baselines(con, run, noisy)
        res = evaluate_predictions(
            [RunPredictions("model", noisy, {"map_features": True})],
            con,
            tmp_path / "r",
            baselines=bl,
            figures=False,
        )
    finally:
        con.close()
    text = (tmp_path / "r" / "report.md").read_text()
    for b in bl:
        assert f"| `{b.name}` |" in text
        assert (tmp_path / "r" / "predictions" / f"{b.name}.parquet").is_file()
    assert "privileged" in text
    m = res.metrics.set_index(["run", "subset", "metric"])["value"]
    for name in ("baseline_train_mean", "baseline_persistence", "baseline_gbt_map"):
        for k in ("A_s", "A_v", "C_lat", "C_lon", "H"):
            assert np.isfinite(float(m[(name, "S", k)])), (name, k)
    assert float(m[("baseline_train_mean", "S", "C_lat")]) == 0.0  # a constant
    # the run against the map-feature baseline carries an interval
    assert ("baseline_gbt_map", "model", "S", "A_s") in res.intervals


def test_baseline_rows_must_cover_the_evaluated_rows(tmp_path):
    rows = _test_rows(None)
    short = Baseline("baseline_train_mean", rows.iloc[5:].reset_index(drop=True), {})
    with pytest.raises(InputError, match="baseline_train_mean: no prediction"):
        evaluate_predictions(
            [RunPredictions("m", rows)], None, tmp_path / "r", baselines=[short], figures=False
        )
    assert not (tmp_path / "r").exists()
    from mapfeat.train.config import TrainConfig, dump_config

    dump_config(TrainConfig(), tmp_path / "config.toml")  # a run folder without split.json
    with pytest.raises(InputError, match="split.json: not found"):
        run_baselines(None, tmp_path, rows)
