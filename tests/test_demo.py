"""`mapfeat demo --quick`: the whole flow end to end, checked on its report files."""

from __future__ import annotations

import re

import pandas as pd
import pytest

from mapfeat.evaluate.report import NUMBER_PATTERN


@pytest.fixture(scope="module")
def quick_demo(tmp_path_factory):
    from mapfeat.cli import main

    out = tmp_path_factory.mktemp("demo") / "d"
    rc = main(["demo", "--quick", "--out", str(out)])
    assert rc == 0
    return out


@pytest.mark.slow
def test_demo_quick_writes_the_report(quick_demo, capsys):
    report = quick_demo / "report"
    for name in ("report.md", "metrics.csv", "qualitative.png"):
        assert (report / name).is_file(), name
    assert list(report.glob("diagnosis_*.png")), "no diagnosis chart"
    text = (report / "report.md").read_text()
    runs = sorted(p.name for p in (quick_demo / "runs").iterdir())
    assert len(runs) == 5
    for r in runs:
        assert f"`{r}`" in text
    assert "## PID baseline" in text and "## Error diagnosis" in text


@pytest.mark.slow
def test_demo_report_numbers_are_in_metrics_csv(quick_demo):
    report = quick_demo / "report"
    text = (report / "report.md").read_text()
    csv_text = (report / "metrics.csv").read_text()
    md = {t.lstrip("-") for t in re.findall(NUMBER_PATTERN, text)}
    csv = {t.lstrip("-") for t in re.findall(NUMBER_PATTERN, csv_text)}
    assert md, "report.md holds no number"
    assert md <= csv, sorted(md - csv)[:10]
    metrics = pd.read_csv(report / "metrics.csv", keep_default_na=False)
    shown = metrics[metrics["display"] != ""]
    assert {"A_s", "A_v", "C_lat", "C_lon", "H"} <= set(shown["metric"])


def test_demo_refuses_a_foreign_folder(tmp_path, capsys):
    from mapfeat.cli import main

    (tmp_path / "keep.txt").write_text("mine")
    rc = main(["demo", "--quick", "--out", str(tmp_path)])
    assert rc == 2
    assert (tmp_path / "keep.txt").read_text() == "mine"
    assert "not a mapfeat demo folder" in capsys.readouterr().err
