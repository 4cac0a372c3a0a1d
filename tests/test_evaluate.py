"""Evaluation metrics, diagnosis, PID baseline and report on hand-built inputs whose
answers are known in closed form."""

from __future__ import annotations

import re

import duckdb
import numpy as np
import pandas as pd
import pytest

from mapfeat.errors import InputError
from mapfeat.evaluate import EvalConfig, RunPredictions, evaluate_predictions
from mapfeat.evaluate.diagnosis import diagnose, road_attributes
from mapfeat.evaluate.humanlike import fit_human_clusters, human_likeness, window_starts
from mapfeat.evaluate.metrics import accuracy, comfort, mse_1s, prepare
from mapfeat.evaluate.pid import PIDGains, fit_pid, pid_filter
from mapfeat.evaluate.report import NUMBER_PATTERN
from mapfeat.evaluate.scenarios import scenario_masks

T0 = pd.Timestamp("2026-03-01 08:00", tz="UTC")


def _ts(n: int, start: float = 0.0) -> pd.Series:
    return pd.Series(T0 + pd.to_timedelta(start + np.arange(n) * 0.1, unit="s"))


def _table(drive: str, n: int, s_true, v_true, s_pred, v_pred, start: float = 0.0) -> pd.DataFrame:
    return pd.DataFrame(
        {
            "drive_id": drive,
            "ts": _ts(n, start),
            "steering_true": np.broadcast_to(s_true, n).astype(float),
            "speed_true": np.broadcast_to(v_true, n).astype(float),
            "steering_pred": np.broadcast_to(s_pred, n).astype(float),
            "speed_pred": np.broadcast_to(v_pred, n).astype(float),
        }
    )


# ----------------------------------------------------------------------------- A, C, MSE


def test_accuracy_is_mean_absolute_error():
    s_true = np.array([0.0, 10.0, -10.0, 5.0])
    df = _table(
        "a",
        4,
        s_true,
        50.0,
        s_true + np.array([1.0, -3.0, 2.0, 0.0]),
        50.0 + np.array([4, 0, 0, -2.0]),
    )
    acc = accuracy(prepare(df))
    assert acc["A_s"] == pytest.approx(6.0 / 4)
    assert acc["A_v"] == pytest.approx(6.0 / 4)
    assert acc["n"] == 4
    mask = np.array([True, True, False, False])
    assert accuracy(prepare(df), mask)["A_s"] == pytest.approx(2.0)


def test_comfort_of_a_parabola_and_no_differences_across_breaks():
    # x = a t² has second difference 2 a dt², so C = 2a exactly inside a sequence.
    a_s, a_v = 3.0, 0.5
    t = np.arange(30) * 0.1
    parts = [
        _table("d1", 30, 0.0, 0.0, a_s * t**2, a_v * t**2),
        # same drive after a 5 s gap, restarting far away: a difference across the gap
        # would be huge
        _table("d1", 30, 0.0, 0.0, 500 + a_s * t**2, 90 - a_v * t**2, start=8.0),
        # another drive, again discontinuous with the first
        _table("d2", 30, 0.0, 0.0, -400 + a_s * t**2, a_v * t**2),
    ]
    prep = prepare(pd.concat(parts))
    c = comfort(prep, 0.1)
    assert c["C_lat"] == pytest.approx(2 * a_s)
    assert c["C_lon"] == pytest.approx(2 * a_v)
    assert c["C_lat_human"] == 0.0  # the human signal is constant
    assert c["n_triples"] == 3 * 28
    assert len(np.unique(prep.seq)) == 3


def test_comfort_human_on_the_same_triples():
    t = np.arange(20) * 0.1
    df = _table("x", 20, 2.0 * t**2, 1.0 * t**2, 0.0, 0.0)
    c = comfort(prepare(df), 0.1)
    assert c["C_lat_human"] == pytest.approx(4.0)
    assert c["C_lon_human"] == pytest.approx(2.0)
    assert c["C_lat"] == 0.0


def test_mse_one_second_only_when_present():
    df = _table("x", 4, 0.0, 0.0, 0.0, 0.0)
    assert mse_1s(prepare(df)) == {}
    df["steering_pred_1s"] = [1.0, 2.0, 3.0, np.nan]
    df["steering_true_1s"] = [0.0, 0.0, 0.0, 0.0]
    df["speed_pred_1s"] = [2.0, 2.0, 2.0, 2.0]
    df["speed_true_1s"] = [0.0, 0.0, 0.0, 0.0]
    m = mse_1s(prepare(df))
    assert m["MSE_s_1s"] == pytest.approx((1 + 4 + 9) / 3)
    assert m["MSE_v_1s"] == pytest.approx(4.0)


def test_prepare_rejects_bad_tables():
    df = _table("x", 4, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(InputError, match="missing column"):
        prepare(df.drop(columns="speed_pred"), name="runs/m1")
    df.loc[2, "steering_pred"] = np.nan
    with pytest.raises(InputError, match="row 2: NaN"):
        prepare(df)
    dup = pd.concat([_table("x", 3, 0.0, 0.0, 0.0, 0.0)] * 2)
    with pytest.raises(InputError, match="drive x: duplicate"):
        prepare(dup)


def test_drive_ids_stay_strings():
    df = _table("00000042", 5, 0.0, 0.0, 0.0, 0.0)
    assert prepare(df).df["drive_id"].iloc[0] == "00000042"


# ----------------------------------------------------------------------------- H


def _blocks(levels_true, levels_pred, n=12):
    """One 1.2 s sequence per manoeuvre block (gaps between), constant within a block."""
    parts = []
    for i, (lt, lp) in enumerate(zip(levels_true, levels_pred, strict=True)):
        parts.append(_table("d", n, lt[0], lt[1], lp[0], lp[1], start=i * 10.0))
    return pd.concat(parts)


def test_window_starts_stay_inside_sequences():
    seq = np.array([0, 0, 0, 0, 0, 0, 1, 1, 1, 2, 2, 2, 2, 2])
    assert window_starts(seq, 5).tolist() == [0, 1, 9]


def test_human_likeness_counts_windows_in_the_human_cluster():
    kinds = [(-90.0, 30.0), (0.0, 50.0), (90.0, 30.0)]
    true = [kinds[i % 3] for i in range(12)]
    # blocks 0..5 predicted right, 6..11 predicted as the next kind
    pred = [true[i] if i < 6 else kinds[(i + 1) % 3] for i in range(12)]
    cfg = EvalConfig(h_clusters=3)
    prep = prepare(_blocks(true, pred), cfg)
    clusters = fit_human_clusters(prep, cfg)
    h = human_likeness(prep, clusters)
    # 12 rows per block -> 8 windows of 5 per block, all of one block's windows alike
    assert h["n_windows"] == 12 * 8
    assert h["H"] == pytest.approx(50.0)
    same = human_likeness(prep, clusters, pred_cols=("steering_true", "speed_true"))
    assert same["H"] == 100.0
    # subset by centre row: only the first block
    mask = np.zeros(len(prep.df), bool)
    mask[:12] = True
    assert human_likeness(prep, clusters, mask)["H"] == 100.0
    assert human_likeness(prep, clusters, mask)["n_windows"] == 8


def test_human_likeness_scales_with_human_statistics():
    # steering differences of 1 deg would dominate speed differences of 0.01 km/h without
    # scaling; z-scoring per signal makes the speed pattern count too.
    rng = np.random.default_rng(3)
    n = 400
    s = rng.normal(0, 1, n)
    v = 50 + 0.01 * np.sign(np.sin(np.arange(n) / 7.0))
    df = _table("d", n, s, v, s, v)
    prep = prepare(df, EvalConfig(h_clusters=4))
    cl = fit_human_clusters(prep, EvalConfig(h_clusters=4))
    assert cl.v_std == pytest.approx(np.std(v), rel=1e-6)
    assert human_likeness(prep, cl)["H"] == 100.0


# ----------------------------------------------------------------------------- diagnosis


def _features(n: int, **cols) -> pd.DataFrame:
    base = {
        "speed_limit_kmh": 50.0,
        "dist_traffic_light_m": np.nan,
        "dist_pedestrian_crossing_m": np.nan,
        "dist_intersection_m": np.nan,
        "curvature_1pm": 0.0,
        "future_heading_5m_deg": 0.0,
        "future_heading_10m_deg": 0.0,
        "future_heading_20m_deg": 0.0,
    }
    base.update(cols)
    return pd.DataFrame({k: np.broadcast_to(v, n).astype(float) for k, v in base.items()})


def test_intersection_phases_from_distance_and_time_since_passing():
    # 0.1 s steps at 10 m/s: 60 m before the node, pass it, then the next one is NULL
    d = np.r_[np.arange(60.0, 0.0, -1.0), np.full(80, np.nan)]
    n = len(d)
    df = _table("d", n, 0.0, 0.0, 0.0, 0.0)
    prep = prepare(df)
    a = road_attributes(_features(n, dist_intersection_m=d), prep.seq, prep.df["ts"])
    inter = a["intersection"].to_numpy()
    # d in (50, 60] (rows 0..9): none; [5, 50] (rows 10..55): approaching; < 5 (rows
    # 56..59): inside; passed at row 60, inside for 1 s (rows 60..70), departing until 5 s
    # after the pass (rows 71..110), then none.
    assert (inter[:10] == "none").all()
    assert (inter[10:56] == "approaching").all()
    assert (inter[56:71] == "inside").all()
    assert (inter[71:111] == "departing").all()
    assert (inter[111:] == "none").all()


def test_bends_speed_classes_and_near_objects():
    n = 8
    df = _table("d", n, 0.0, 0.0, 0.0, 0.0)
    prep = prepare(df)
    feats = _features(
        n,
        speed_limit_kmh=[30, 40, 50, 60, 70, 100, 110, 130],
        curvature_1pm=[0.02, 0.02, 0.0, 0.0, 0.001, 0.001, 0.0, 0.02],
        future_heading_20m_deg=[5, -5, 30, -30, 1, 2, np.nan, np.nan],
        future_heading_10m_deg=[0, 0, 0, 0, 0, 0, 40, -1],
        dist_traffic_light_m=[10, 39.9, 40, np.nan, 0, 100, 5, 5],
        dist_pedestrian_crossing_m=[np.nan, 0, 50, 20, 39, 41, np.nan, 1],
    )
    a = road_attributes(feats, prep.seq, prep.df["ts"])
    assert a["speed_limit"].tolist() == ["30", "30", "50", "50", "80", "80", "120", "120"]
    assert a["road"].tolist() == [
        "left",
        "right",
        "left",
        "right",
        "straight",
        "straight",
        "left",
        "right",
    ]
    assert a["traffic_light"].tolist() == [
        "near",
        "near",
        "far",
        "far",
        "near",
        "far",
        "near",
        "near",
    ]
    assert a["crossing"].tolist() == ["far", "near", "far", "near", "near", "far", "far", "near"]


def test_relative_error_rates_sum_to_one_hundred_per_attribute():
    # 10 rows at limit 30, all steering errors; 20 rows at 50, 5 speed errors; 10 at 80 clean
    s_err = np.r_[np.full(10, 12.0), np.zeros(30)]
    v_err = np.r_[np.zeros(10), np.full(5, 6.0), np.zeros(25)]
    df = _table("d", 40, 0.0, 50.0, s_err, 50.0 + v_err)
    prep = prepare(df)
    feats = _features(
        40, speed_limit_kmh=np.r_[np.full(10, 30.0), np.full(20, 50.0), np.full(10, 80.0)]
    )
    attrs = road_attributes(feats, prep.seq, prep.df["ts"])
    t = diagnose(prep, attrs, np.ones(40, bool)).set_index(["attribute", "subset"])
    assert t.loc[("speed_limit", "30"), "any_rate"] == 1.0
    assert t.loc[("speed_limit", "50"), "any_rate"] == 0.25
    assert t.loc[("speed_limit", "30"), "any_rel_pct"] == pytest.approx(100 * 1 / 1.25)
    assert t.loc[("speed_limit", "50"), "any_rel_pct"] == pytest.approx(100 * 0.25 / 1.25)
    assert t.loc[("speed_limit", "80"), "any_rel_pct"] == 0.0
    assert np.isnan(t.loc[("speed_limit", "120"), "any_rel_pct"])
    assert t.loc[("speed_limit", "30"), "steer_rel_pct"] == 100.0
    assert t.loc[("speed_limit", "50"), "speed_rel_pct"] == 100.0
    for attr in ("speed_limit", "traffic_light", "crossing", "road", "intersection"):
        assert np.nansum(t.loc[attr, "any_rel_pct"]) == pytest.approx(100.0)
    # exactly 10 deg / 5 km/h off is not an error (strictly more than)
    df2 = _table("d", 3, 0.0, 0.0, 10.0, 5.0)
    p2 = prepare(df2)
    t2 = diagnose(p2, road_attributes(_features(3), p2.seq, p2.df["ts"]), np.ones(3, bool))
    assert t2["any_errors"].sum() == 0


# ----------------------------------------------------------------------------- PID


def _pid_direct(r: np.ndarray, g: PIDGains, dt: float) -> np.ndarray:
    """The PID loop written out step by step (independent of the IIR form)."""
    y = np.zeros_like(r)
    y[0] = r[0]
    integral, e_prev = 0.0, 0.0
    for n in range(len(r)):
        e = r[n] - y[n]
        integral += e * dt
        u = g.kp * e + g.ki * integral + g.kd * (e - e_prev) / dt
        e_prev = e
        if n + 1 < len(r):
            y[n + 1] = y[n] + dt * u
    return y


@pytest.mark.parametrize(
    "gains", [PIDGains(3.0, 0.0, 0.0), PIDGains(2.0, 1.0, 0.05), PIDGains(8.0, 0.0, 0.1)]
)
def test_pid_filter_equals_the_step_by_step_loop(gains):
    rng = np.random.default_rng(1)
    r = np.cumsum(rng.normal(size=150)) + 7.0
    seq = np.r_[np.zeros(90, np.int64), np.ones(60, np.int64)]
    y = pid_filter(r, seq, gains, 0.1)
    want = np.r_[_pid_direct(r[:90], gains, 0.1), _pid_direct(r[90:], gains, 0.1)]
    np.testing.assert_allclose(y, want, atol=1e-9)


def test_pid_search_reaches_the_target_comfort():
    rng = np.random.default_rng(2)
    n = 600
    t = np.arange(n) * 0.1
    s = 40 * np.sin(t / 3)
    v = 50 + 10 * np.sin(t / 5)
    df = _table("d", n, s, v, s + rng.normal(0, 2, n), v + rng.normal(0, 1, n))
    prep = prepare(df)
    before = comfort(prep, 0.1)
    target_lat, target_lon = before["C_lat"] / 4, before["C_lon"] / 4
    res = fit_pid(prep, target_lat, target_lon)
    after = comfort(prepare(res.predictions), 0.1)
    assert after["C_lat"] == pytest.approx(target_lat, rel=0.05)
    assert after["C_lon"] == pytest.approx(target_lon, rel=0.05)
    assert res.c_lat == pytest.approx(after["C_lat"])


# ----------------------------------------------------------------------------- DuckDB


def _fake_store(feats: pd.DataFrame, tz: bool = True) -> duckdb.DuckDBPyConnection:
    con = duckdb.connect()
    f = feats.copy()
    if not tz:
        f["ts"] = f["ts"].dt.tz_localize(None)
    con.register("feat_df", f)
    con.execute("CREATE VIEW features AS SELECT * FROM feat_df")
    con.execute(
        "CREATE VIEW scenario_a AS SELECT * FROM features WHERE (dist_traffic_light_m < 40 "
        "OR dist_pedestrian_crossing_m < 40) AND speed_limit_kmh <= 50"
    )
    con.execute(
        "CREATE VIEW scenario_b AS SELECT * FROM features WHERE curvature_1pm > 0.01 AND "
        "speed_limit_kmh = 80 AND (dist_intersection_m > 100 OR dist_intersection_m IS NULL)"
    )
    con.execute("CREATE VIEW scenario_c AS SELECT * FROM features WHERE dist_intersection_m < 20")
    con.execute(
        "CREATE VIEW frames AS SELECT drive_id, ts, 'front' AS camera, NULL::BLOB AS image "
        "FROM features WHERE false"
    )
    return con


@pytest.mark.parametrize("tz", [True, False])
def test_scenario_masks_join_on_drive_and_time(tz):
    n = 50
    keys = pd.concat([_table("007", n, 0, 0, 0, 0), _table("8", n, 0, 0, 0, 0)])[["drive_id", "ts"]]
    keys = keys.reset_index(drop=True)
    feats = pd.concat(
        [keys, _features(2 * n, dist_intersection_m=np.tile(np.arange(n, 0, -1.0), 2))], axis=1
    )
    feats.loc[feats["drive_id"] == "8", "dist_intersection_m"] = np.nan
    # drive "007" is a string key: an integer 7 must not match it
    con = _fake_store(feats, tz)
    m = scenario_masks(con, keys)
    want = (feats["dist_intersection_m"] < 20).to_numpy()
    np.testing.assert_array_equal(m["C"], want)
    assert m["C"].sum() == 19
    assert not m["A"].any() and not m["B"].any()


def _two_runs(n_drives=3, n=400):
    rng = np.random.default_rng(5)
    base = []
    for d in range(n_drives):
        t = np.arange(n) * 0.1
        s = 60 * np.sin(t / 4 + d) + rng.normal(0, 1, n)
        v = 40 + 15 * np.sin(t / 9 + d)
        base.append(_table(f"{d:04d}", n, s, v, 0.0, 0.0))
    base = pd.concat(base, ignore_index=True)
    runs = []
    for name, noise, flags in (
        ("model1_camera", 6.0, {"camera": True}),
        (
            "model5_full",
            2.0,
            {"camera": True, "map_features": True, "comfort": True, "human_like": True},
        ),
    ):
        p = base.copy()
        p["steering_pred"] = p["steering_true"] + rng.normal(0, noise, len(p))
        p["speed_pred"] = p["speed_true"] + rng.normal(0, noise / 2, len(p))
        p["steering_pred_1s"] = p["steering_pred"]
        p["steering_true_1s"] = p["steering_true"]
        p["speed_pred_1s"] = p["speed_pred"]
        p["speed_true_1s"] = p["speed_true"]
        runs.append(RunPredictions(name, p, flags))
    k = n // 2
    d = np.tile(np.r_[np.arange(k, 0, -1.0), np.full(n - k, np.nan)], n_drives)
    feats = pd.concat(
        [
            base[["drive_id", "ts"]],
            _features(
                len(base),
                dist_intersection_m=d,
                dist_pedestrian_crossing_m=np.tile(
                    np.r_[np.full(n // 4, 30.0), np.full(n - n // 4, np.nan)], n_drives
                ),
                curvature_1pm=np.tile(
                    np.r_[np.zeros(k + 50 * (n > 200)), np.full(n - k - 50 * (n > 200), 0.02)],
                    n_drives,
                ),
                future_heading_20m_deg=np.tile(
                    np.r_[np.zeros(k + 50 * (n > 200)), np.full(n - k - 50 * (n > 200), 25.0)],
                    n_drives,
                ),
            ),
        ],
        axis=1,
    )
    return runs, feats


def test_report_numbers_all_in_metrics_csv(tmp_path):
    runs, feats = _two_runs()
    con = _fake_store(feats)
    out = tmp_path / "report"
    res = evaluate_predictions(runs, con, out, pid_reference="model5_full", store_label="st0re_42")
    for f in ("report.md", "metrics.csv", "diagnosis_model5_full.png", "qualitative.png"):
        assert (out / f).is_file(), f
    text = (out / "report.md").read_text()
    csv_text = (out / "metrics.csv").read_text()
    metrics = pd.read_csv(out / "metrics.csv", keep_default_na=False)
    csv_tokens = {t.lstrip("-") for t in re.findall(NUMBER_PATTERN, csv_text)}
    md_tokens = [t.lstrip("-") for t in re.findall(NUMBER_PATTERN, text)]
    assert len(md_tokens) > 50
    assert set(md_tokens) <= csv_tokens
    # each printed figure is its metric rounded
    shown = metrics[(metrics["display"] != "") & (metrics["subset"] != "meta")]
    for _, r in shown.iterrows():
        digits = len(r["display"].split(".")[1]) if "." in r["display"] else 0
        assert float(r["display"]) == pytest.approx(
            float(r["value"]), abs=0.51 * 10**-digits + 1e-12
        )
    # the Markdown table reports the metrics computed directly
    s = res.metrics.set_index(["run", "subset", "metric"])["value"]
    direct = accuracy(prepare(runs[0].predictions))
    assert float(s[("model1_camera", "S", "A_s")]) == pytest.approx(direct["A_s"])
    c_rows = (feats["dist_intersection_m"] < 20).sum()
    assert int(float(s[("model1_camera", "C", "n")])) == c_rows
    # the noisier run is less accurate, and PID smoothing reaches the reference comfort
    assert float(s[("model1_camera", "S", "A_s")]) > float(s[("model5_full", "S", "A_s")])
    assert float(s[("model1_camera+PID", "S", "C_lat")]) == pytest.approx(
        float(s[("model5_full", "S", "C_lat")]), rel=0.05
    )
    assert "One second ahead" in text
    assert "| `model1_camera` + PID |" in text


def test_report_is_atomic_on_failure(tmp_path):
    runs, feats = _two_runs(n_drives=1, n=60)
    out = tmp_path / "r"
    with pytest.raises(InputError, match="pid-reference nope"):
        evaluate_predictions(runs, _fake_store(feats), out, pid_reference="nope")
    bad = RunPredictions("m", runs[0].predictions.drop(columns="speed_true"))
    with pytest.raises(InputError, match="m: missing column"):
        evaluate_predictions([bad], None, out)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []
    # an existing folder that is not a report is never replaced
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="not a mapfeat report"):
        evaluate_predictions(runs[:1], None, out, figures=False)
    assert (out / "notes.txt").read_text() == "mine"
    (out / "notes.txt").unlink()
    evaluate_predictions(runs[:1], None, out, figures=False)
    evaluate_predictions(runs[:1], None, out, figures=False)  # replaces its own report
    assert sorted(p.name for p in out.iterdir()) == [
        ".mapfeat-output.json",
        "metrics.csv",
        "predictions",
        "report.md",
    ]
    back = pd.read_parquet(out / "predictions" / "model1_camera.parquet")
    assert back["drive_id"].iloc[0] == "0000" and len(back) == 60
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]


def test_runs_compared_on_common_rows(tmp_path):
    runs, feats = _two_runs(n_drives=2, n=120)
    short = RunPredictions("short", runs[1].predictions.iloc[10:].reset_index(drop=True), {})
    res = evaluate_predictions([runs[0], short], None, tmp_path / "r", figures=False)
    n = res.metrics.set_index(["run", "subset", "metric"])["value"]
    assert int(float(n[("model1_camera", "S", "n")])) == 2 * 120 - 10
    assert int(float(n[("short", "S", "n")])) == 2 * 120 - 10


def test_cli_bad_store_is_one_line(tmp_path, capsys):
    from mapfeat.cli import main

    rc = main(
        [
            "evaluate",
            "--store",
            str(tmp_path / "nostore"),
            "--run",
            str(tmp_path),
            "--out",
            str(tmp_path / "o"),
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert err[-1].startswith("mapfeat evaluate: error:") and "nostore" in err[-1]
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- end to end


def _png(level: int) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.full((16, 32, 3), level, np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def _write_store(root, n_drives: int = 5, n: int = 150) -> None:
    """A small store written through Store.write: steering follows the road 0.5 s ahead."""
    from mapfeat.store import Store

    st = Store(root)
    t0 = 1_700_000_000_000_000
    for d in range(n_drives):
        did = f"{d:04d}"
        t = np.arange(n)
        ts = pd.to_datetime(t0 + d * 10**9 + t * 100_000, unit="us", utc=True)
        fh = 30 * np.sin(2 * np.pi * t / 80 + d)
        dist = np.where(t % 50 < 40, 40.0 - (t % 50), np.nan)
        feats = pd.DataFrame(
            {
                "ts": ts,
                "segment": np.zeros(n, np.int32),
                "s_m": t * 1.0,
                "edge_id": np.full(n, 10, np.int64),
                "dist_intersection_m": dist,
                "dist_traffic_light_m": np.nan,
                "dist_pedestrian_crossing_m": dist * 2,
                "dist_yield_sign_m": np.nan,
                "speed_limit_kmh": 50.0,
                "free_flow_speed_kmh": 40.0,
                "curvature_1pm": np.abs(fh) / 1000,
                "turn_number": np.where(np.isfinite(dist), 2, 0).astype(np.int16),
                "our_road_heading_deg": np.where(np.isfinite(dist), 90.0, np.nan),
                "other_roads_heading_deg": [[-90.0] for _ in range(n)],
                "future_heading_1m_deg": fh / 10,
                "future_heading_5m_deg": fh / 2,
                "future_heading_10m_deg": fh,
                "future_heading_20m_deg": fh * 1.5,
                "future_heading_50m_deg": fh * 2,
            }
        )
        steer = np.r_[np.full(5, 2 * fh[0]), 2 * fh[:-5]]
        can = pd.DataFrame({"ts": ts, "steering_deg": steer, "speed_kmh": 45.0 + 0 * t})
        frames = pd.DataFrame(
            {"ts": ts, "camera": "front", "image": [_png(int(128 + 3 * f)) for f in fh]}
        )
        route = pd.DataFrame({"segment": [0], "seq": [0], "edge_id": [10]})
        for table, df in (("features", feats), ("can", can), ("route", route), ("frames", frames)):
            st.write(table, did, df, {"fingerprint": "test"})


def test_cli_evaluate_compare_and_pid_on_trained_runs(tmp_path, capsys):
    pytest.importorskip("torch")
    from mapfeat.cli import main
    from mapfeat.train.config import TrainConfig, dump_config

    store = tmp_path / "store"
    _write_store(store)
    base = {
        "data.image_width": 32,
        "data.image_height": 16,
        "model.cnn_channels": [8, 16],
        "model.cnn_blocks": [1, 1],
        "model.fusion_width": 16,
        "trainer.device": "cpu",
        "trainer.max_steps_per_epoch": 3,
        "trainer.batch_size": 4,
        "data.max_drivelets": 32,
    }
    runs = {}
    for name, over in (
        ("m1_cam", {}),
        ("m3_map", {"model.map_features": True, "objective.comfort": True}),
    ):
        dump_config(TrainConfig().replace({**base, **over}), tmp_path / f"{name}.toml")
        runs[name] = tmp_path / "runs" / name
        argv = ["train", "--store", str(store), "--config", str(tmp_path / f"{name}.toml")]
        assert main([*argv, "--out", str(runs[name]), "--quiet"]) == 0
    out = tmp_path / "report"
    argv = ["evaluate", "--store", str(store), "--run", str(runs["m1_cam"]), "--out", str(out)]
    rc = main([*argv, "--compare", str(runs["m3_map"]), "--pid-reference", str(runs["m3_map"])])
    assert rc == 0, capsys.readouterr().err
    text = (out / "report.md").read_text()
    assert "| `m1_cam` | ✓ |  |  |  |  |" in text
    assert "| `m3_map` | ✓ |  | ✓ | ✓ |  |" in text
    assert "| `m1_cam` + PID |" in text
    m = pd.read_csv(out / "metrics.csv", keep_default_na=False)
    md = {t.lstrip("-") for t in re.findall(NUMBER_PATTERN, text)}
    assert md <= {
        t.lstrip("-") for t in re.findall(NUMBER_PATTERN, (out / "metrics.csv").read_text())
    }
    # scenario C in the store is dist_intersection_m < 20: 19 of every 50 steps
    n_c = int(
        float(m[(m.run == "m1_cam") & (m.subset == "C") & (m.metric == "n")]["value"].iloc[0])
    )
    n_s = int(
        float(m[(m.run == "m1_cam") & (m.subset == "S") & (m.metric == "n")]["value"].iloc[0])
    )
    assert 0 < n_c < n_s
    assert (out / "qualitative.png").stat().st_size > 1000
    # the baselines are rows of the report's tables, fitted on the run's training drives
    for b in ("baseline_train_mean", "baseline_persistence", "baseline_gbt_map"):
        assert f"| `{b}` |" in text
        assert len(m[(m.run == b) & (m.subset == "S") & (m.metric == "H")]) == 1
    assert "### Differences with 95 % intervals" in text
    # --truth must be a simulator output: refused before any prediction, in one line
    capsys.readouterr()
    rc = main([*argv, "--truth", str(tmp_path / "nosim"), "--out", str(tmp_path / "r2")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "nosim" in err[-1] and "truth" in err[-1]
    assert not (tmp_path / "r2").exists()


def test_pid_leaves_an_already_smooth_prediction_alone():
    n = 300
    t = np.arange(n) * 0.1
    s = 40 * np.sin(t / 3)
    df = _table("d", n, s, 50.0, s, 50.0)  # smooth, perfect prediction
    prep = prepare(df)
    c = comfort(prep, 0.1)
    res = fit_pid(prep, 10 * c["C_lat"], 1.0)
    assert res.steering is None and res.speed is None
    np.testing.assert_array_equal(res.predictions["steering_pred"], df["steering_pred"])


# ----------------------------------------------------------------------------- intervals


def test_blocks_cut_each_drive_into_ten_second_pieces():
    from mapfeat.evaluate.bootstrap import block_ids

    df = pd.concat([_table("b", 250, 0, 0, 0, 0), _table("a", 120, 0, 0, 0, 0, start=3.0)])
    prep = prepare(df)  # sorted: drive "a" (12 s) first, then "b" (25 s)
    blk = block_ids(prep, 10.0)
    want = np.r_[np.repeat([0, 1], [100, 20]), np.repeat([2, 3, 4], [100, 100, 50])]
    np.testing.assert_array_equal(blk, want)
    with pytest.raises(Exception, match="boot_block_s"):
        EvalConfig(boot_block_s=5.0)


def test_block_bootstrap_covers_correlated_noise_and_sees_a_real_shift():
    from mapfeat.evaluate.bootstrap import BlockBootstrap

    n = 3000  # 300 s at 0.1 s: 30 blocks of 10 s
    rows = np.arange(n)
    blocks = rows // 100
    rng = np.random.default_rng(3)
    a = rng.normal(0, 1, n)
    # a constant shift: the interval is that shift, not noise
    iv = BlockBootstrap(blocks, 500, 0, 0.95).difference(a, a + 2.0, rows)
    assert (iv.diff, iv.lo, iv.hi) == pytest.approx((2.0, 2.0, 2.0))
    assert not iv.within_noise and iv.n_blocks == 30 and iv.n_units == n
    # zero-mean differences correlated over about 2 s (AR(1), phi = 0.95): 10 s blocks
    # keep the nominal coverage, resampling single steps does not
    cover_block = cover_step = 0
    reps = 40
    for r in range(reps):
        e = np.empty(n)
        e[0] = rng.normal()
        z = rng.normal(0, np.sqrt(1 - 0.95**2), n)
        for i in range(1, n):
            e[i] = 0.95 * e[i - 1] + z[i]
        cover_block += BlockBootstrap(blocks, 500, r, 0.95).difference(a, a + e, rows).within_noise
        cover_step += BlockBootstrap(rows, 500, r, 0.95).difference(a, a + e, rows).within_noise
    assert cover_block >= 0.85 * reps
    assert cover_step <= 0.7 * reps


def test_report_reads_differences_as_noise_or_not(tmp_path):
    rng = np.random.default_rng(11)
    n, parts = 600, []
    for d in range(3):
        t = np.arange(n) * 0.1
        parts.append(_table(f"{d}", n, 40 * np.sin(t / 3 + d), 50 + 10 * np.sin(t / 7), 0.0, 0.0))
    truth = pd.concat(parts, ignore_index=True)
    runs = []
    for name, bias in (("first", 0.0), ("same", 0.0), ("worse", 3.0)):
        p = truth.copy()
        p["steering_pred"] = p["steering_true"] + bias + rng.normal(0, 4, len(p))
        p["speed_pred"] = p["speed_true"] + rng.normal(0, 2, len(p))
        runs.append(RunPredictions(name, p))
    res = evaluate_predictions(runs, None, tmp_path / "r", figures=False)
    iv = res.intervals
    assert iv[("first", "same", "S", "A_s")].within_noise
    worse = iv[("same", "worse", "S", "A_s")]
    assert not worse.within_noise and worse.lo > 0.5
    text = (tmp_path / "r" / "report.md").read_text()
    assert "| `same` − `first` | S | A_s |" in text
    row = next(
        line for line in text.splitlines() if line.startswith("| `worse` − `same` | S | A_s")
    )
    assert row.endswith("| b higher (worse) |")
    assert "### Differences with 95 % intervals" in text
    csv_tokens = set(re.findall(NUMBER_PATTERN, (tmp_path / "r" / "metrics.csv").read_text()))
    md_tokens = set(re.findall(NUMBER_PATTERN, text))
    assert {t.lstrip("-") for t in md_tokens} <= {t.lstrip("-") for t in csv_tokens}


# ----------------------------------------------------------------------------- comfort reference


def test_human_comfort_on_the_simulator_truth(tmp_path):
    from mapfeat.evaluate.truth import attach_noise_free

    n, a = 200, 4.0
    t = np.arange(n + 5) * 0.1
    clean_s = a * t**2  # second difference 2 a dt^2: C = 2a
    clean_v = 30 + 0.5 * a * t**2
    sim = tmp_path / "sim"
    (sim / "truth" / "d0").mkdir(parents=True)
    ts_all = _ts(n + 5)
    pd.DataFrame({"ts": ts_all, "steering_deg": clean_s, "speed_kmh": clean_v}).to_parquet(
        sim / "truth" / "d0" / "controls.parquet"
    )
    rng = np.random.default_rng(0)
    # the logged human = truth 0.5 s later + CAN noise (0.2 deg, 0.1 km/h)
    logged_s = clean_s[5:] + rng.normal(0, 0.2, n)
    logged_v = clean_v[5:] + rng.normal(0, 0.1, n)
    pred = _table("d0", n, logged_s, logged_v, clean_s[5:], clean_v[5:])
    pred["ts_target"] = ts_all.iloc[5:].to_numpy()
    with_truth = attach_noise_free(pred, sim)
    c = comfort(prepare(with_truth), 0.1)
    assert c["C_lat_human_noise_free"] == pytest.approx(2 * a)
    assert c["C_lon_human_noise_free"] == pytest.approx(a)
    # noise alone: E|n1 - 2 n2 + n3| / dt^2 = sqrt(6) sigma sqrt(2/pi) / 0.01
    assert c["C_lat_human"] == pytest.approx(0.2 * np.sqrt(6 * 2 / np.pi) / 0.01, rel=0.15)
    assert c["C_lat_human_per_step2"] == pytest.approx(c["C_lat_human"] * 0.01)
    assert c["C_lat_per_step2"] == pytest.approx(2 * a * 0.01)
    res = evaluate_predictions(
        [RunPredictions("m", with_truth)], None, tmp_path / "r", figures=False
    )
    text = (tmp_path / "r" / "report.md").read_text()
    assert "| human (noise-free truth) | 8.00 | 4.00 | 0.0800 | 0.0400 |" in text
    m = res.metrics.set_index(["run", "subset", "metric"])["value"]
    assert float(m[("m", "S", "C_lat_human_noise_free")]) == pytest.approx(8.0)
    (sim / "truth" / "d0" / "controls.parquet").unlink()
    with pytest.raises(InputError, match=r"d0[/\\]controls.parquet: not found"):
        attach_noise_free(pred, sim)
    with pytest.raises(InputError, match="no truth/ folder"):
        attach_noise_free(pred, tmp_path / "r")
