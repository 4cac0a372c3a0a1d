"""No command deletes a user's files: output folders are replaced only when provably ours.

The helper (:mod:`mapfeat._outdir`) is tested on hand-made folders, then every command
that replaces a folder (``demo``, ``evaluate``, ``simulate``, ``graph``) on a folder of the
user's that the old checks took for their own (a ``sim`` entry, a ``report.md``, a
``simulate.json``, a ``meta.json``): each must refuse with one line, before any work,
and leave every file as it was.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

import mapfeat.simulate
from mapfeat import _outdir as od
from mapfeat.cli import main
from mapfeat.errors import MapfeatError, OutputDirError

TINY_TOWN = Path(__file__).resolve().parents[1] / "mapfeat" / "data" / "tiny_town.osm"


def _tree(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` with its bytes (None for folders)."""
    return {
        str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None)
        for p in sorted(root.rglob("*"))
    }


def _one_line_error(capsys, verb: str) -> str:
    err = capsys.readouterr().err.strip()
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"mapfeat {verb}: error: "), err
    return lines[0]


@pytest.fixture
def user_folder(tmp_path) -> Path:
    """A folder of the user's: precious files beside names a command writes."""
    d = tmp_path / "mine"
    (d / "sim").mkdir(parents=True)
    (d / "sim" / "notes.txt").write_text("precious sim notes")
    (d / "report.md").write_text("# my own report\n")
    (d / "simulate.json").write_text("{}")
    (d / "meta.json").write_text("{}")
    (d / "thesis.tex").write_text("years of work")
    return d


class _Stop(MapfeatError):
    """Raised by a stand-in for the first slow stage: the command got past its checks."""


@pytest.fixture
def no_simulation(monkeypatch):
    """Replace the simulator so that a command that gets that far stops at once."""
    calls = []

    def fake(out, config=None):
        calls.append(Path(out))
        raise _Stop(f"{out}: simulation reached")

    monkeypatch.setattr(mapfeat.simulate, "simulate", fake)
    return calls


# ------------------------------------------------------------------ the helper


def test_claim_marks_a_new_folder_with_kind_run_id_and_entries(tmp_path):
    out = tmp_path / "a" / "run"
    run_id = od.claim_output_dir(out, "train", entries=["config.toml", "checkpoints"])
    marker = json.loads((out / od.MARKER).read_text())
    assert marker["tool"] == "mapfeat" and marker["kind"] == "train"
    assert marker["run_id"] == run_id and len(run_id) > 12
    assert marker["entries"] == ["checkpoints", "config.toml"]
    assert os.listdir(out) == [od.MARKER]
    assert od.claim_output_dir(out, "train", entries=["x"]) != run_id  # a fresh id each run


def test_check_refuses_a_user_folder_and_leaves_it(user_folder):
    before = _tree(user_folder)
    with pytest.raises(OutputDirError, match="not empty and is not a .*refusing to overwrite"):
        od.check_output_dir(user_folder, "demo")
    with pytest.raises(OutputDirError, match="not empty"):
        od.claim_output_dir(user_folder, "demo", entries=["sim"])
    assert _tree(user_folder) == before


def test_check_refuses_another_kind_and_an_added_file(tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    (out / "report.md").write_text("ours")
    od.write_marker(out, "evaluate")
    od.check_output_dir(out, "evaluate")  # ours: fine
    with pytest.raises(OutputDirError, match="holds a mapfeat evaluate output"):
        od.check_output_dir(out, "simulate")
    (out / "notes.txt").write_text("added by the user")
    with pytest.raises(OutputDirError, match="'notes.txt', which mapfeat evaluate did not write"):
        od.check_output_dir(out, "evaluate")
    (out / "notes.txt").unlink()
    (out / "report.md.tmp").write_text("a write of ours cut short")
    od.check_output_dir(out, "evaluate")


@pytest.mark.parametrize("marker", ["not json", '{"kind": "evaluate"}', "[]", b"\xff\xfe"])
def test_a_broken_or_foreign_marker_proves_nothing(tmp_path, marker):
    out = tmp_path / "r"
    out.mkdir()
    (out / "report.md").write_text("x")
    p = out / od.MARKER
    p.write_bytes(marker) if isinstance(marker, bytes) else p.write_text(marker)
    with pytest.raises(OutputDirError, match="not empty"):
        od.check_output_dir(out, "evaluate")


def test_replace_swaps_only_our_own_folder_and_leaves_no_temp(tmp_path):
    out = tmp_path / "r"
    for text in ("first", "second"):
        tmp = tmp_path / f".r.tmp-{text}"
        tmp.mkdir()
        (tmp / "report.md").write_text(text)
        od.replace_output_dir(tmp, out, "evaluate")
    assert (out / "report.md").read_text() == "second"
    assert sorted(os.listdir(tmp_path)) == ["r"]
    assert sorted(os.listdir(out)) == [od.MARKER, "report.md"]


@pytest.mark.parametrize("where", [".", "cwd", "parent of cwd", "home", "/"])
def test_protected_places_are_refused_even_with_a_marker(tmp_path, monkeypatch, where):
    cwd = tmp_path / "work" / "here"
    cwd.mkdir(parents=True)
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.chdir(cwd)
    monkeypatch.setenv("HOME", str(home))
    path = {
        ".": Path("."),
        "cwd": cwd,
        "parent of cwd": tmp_path / "work",
        "home": home,
        "/": Path("/"),
    }[where]
    if path != Path("/"):
        od.write_marker(path, "demo", entries=[])
    with pytest.raises(OutputDirError, match="current folder|home folder|root"):
        od.check_output_dir(path, "demo")


def test_symlinked_output_is_refused(tmp_path):
    target = tmp_path / "target"
    target.mkdir()
    (tmp_path / "link").symlink_to(target)
    with pytest.raises(OutputDirError, match="symbolic link"):
        od.check_output_dir(tmp_path / "link", "graph")


def test_release_removes_only_what_that_run_wrote(tmp_path):
    out = tmp_path / "run"
    run_id = od.claim_output_dir(out, "train", entries=["config.toml"])
    (out / "config.toml").write_text("x")
    od.release_output_dir(out, "train", "some-other-run", remove_dir=True)
    assert (out / "config.toml").exists()  # not this run's marker: untouched
    (out / "mine.txt").write_text("user")
    od.release_output_dir(out, "train", run_id, remove_dir=True)
    assert (out / "mine.txt").exists() and (out / "config.toml").exists()
    (out / "mine.txt").unlink()
    od.release_output_dir(out, "train", run_id, remove_dir=True)
    assert not out.exists()


# ------------------------------------------------------------------ demo


def test_demo_refuses_a_folder_with_a_sim_entry_before_simulating(
    user_folder, capsys, no_simulation
):
    before = _tree(user_folder)
    rc = main(["demo", "--out", str(user_folder), "--quick"])
    line = _one_line_error(capsys, "demo")
    assert rc == 2 and "refusing to overwrite" in line and str(user_folder) in line
    assert no_simulation == []
    assert _tree(user_folder) == before


def test_demo_refuses_the_current_folder(tmp_path, monkeypatch, capsys, no_simulation):
    (tmp_path / "keep.txt").write_text("precious")
    (tmp_path / "sim").mkdir()
    monkeypatch.chdir(tmp_path)
    before = _tree(tmp_path)
    rc = main(["demo", "--out", ".", "--quick"])
    line = _one_line_error(capsys, "demo")
    assert rc == 2 and "current folder" in line
    assert no_simulation == [] and _tree(tmp_path) == before


def test_demo_clears_only_its_own_earlier_folder(tmp_path, capsys, no_simulation):
    out = tmp_path / "demo"
    od.claim_output_dir(out, "demo", entries=["sim", "graph", "store", "runs", "report"])
    (out / "sim").mkdir()
    (out / "sim" / "town.osm").write_text("old")
    (out / "runs").mkdir()
    rc = main(["demo", "--out", str(out), "--quick"])
    assert rc == 2 and "simulation reached" in capsys.readouterr().err
    assert no_simulation == [out / "sim"]
    assert os.listdir(out) == [od.MARKER]  # the old demo is gone, the new one marked
    # a file the user put into a demo folder makes it the user's again
    (out / "plot.png").write_bytes(b"mine")
    rc = main(["demo", "--out", str(out), "--quick"])
    assert rc == 2 and "'plot.png', which mapfeat demo did not write" in _one_line_error(
        capsys, "demo"
    )
    assert (out / "plot.png").read_bytes() == b"mine" and len(no_simulation) == 1


# ------------------------------------------------------------------ evaluate, simulate, graph


def test_evaluate_never_replaces_a_user_folder_holding_a_report_md(user_folder):
    from test_evaluate import _two_runs

    from mapfeat.evaluate import evaluate_predictions

    runs, _ = _two_runs(n_drives=1, n=60)
    before = _tree(user_folder)
    with pytest.raises(OutputDirError, match="not a mapfeat report"):
        evaluate_predictions(runs[:1], None, user_folder, figures=False)
    assert _tree(user_folder) == before


def test_evaluate_cli_refuses_before_predicting(user_folder, tmp_path, capsys):
    store = tmp_path / "store"
    store.mkdir()
    before = _tree(user_folder)
    rc = main(["evaluate", "--store", str(store), "--run", str(tmp_path / "nope"),
               "--out", str(user_folder)])  # fmt: skip
    line = _one_line_error(capsys, "evaluate")
    assert rc == 2 and "refusing to overwrite" in line  # not "run folder not found"
    assert _tree(user_folder) == before


def test_simulate_never_replaces_a_user_folder_holding_simulate_json(user_folder, capsys):
    before = _tree(user_folder)
    rc = main(["simulate", "--out", str(user_folder), "--minutes", "0.2", "--drives", "1",
               "--no-frames", "--quiet"])  # fmt: skip
    line = _one_line_error(capsys, "simulate")
    assert rc == 2 and "not a simulator output" in line
    assert _tree(user_folder) == before
    assert sorted(os.listdir(user_folder.parent)) == ["mine"]


def test_graph_never_replaces_a_user_folder_holding_meta_json(user_folder, capsys):
    before = _tree(user_folder)
    rc = main(["graph", "--osm", str(TINY_TOWN), "--out", str(user_folder)])
    line = _one_line_error(capsys, "graph")
    assert rc == 2 and "refusing to overwrite" in line
    assert _tree(user_folder) == before
    assert sorted(os.listdir(user_folder.parent)) == ["mine"]


def test_graph_replaces_its_own_output(tmp_path, capsys):
    out = tmp_path / "g"
    assert main(["graph", "--osm", str(TINY_TOWN), "--out", str(out)]) == 0
    first = json.loads((out / od.MARKER).read_text())
    assert first["kind"] == "graph" and "meta.json" in first["entries"]
    assert main(["graph", "--osm", str(TINY_TOWN), "--out", str(out)]) == 0
    assert json.loads((out / od.MARKER).read_text())["run_id"] != first["run_id"]
    assert sorted(os.listdir(tmp_path)) == ["g"]


def test_match_never_overwrites_a_user_matched_parquet(tmp_path, capsys):
    import numpy as np
    from test_match import make_graph, make_trace

    gdir = make_graph([(0, 0, 1, [(0, 0), (1000, 0)], False)]).save(tmp_path / "graph")
    x = np.arange(100, 600, 10.0)
    tr = make_trace(x, np.full(len(x), -2.0))
    csv = tmp_path / "trace.csv"
    tr.assign(ts=tr["ts"].astype("int64") / 1e6).to_csv(csv, index=False)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "matched.parquet").write_bytes(b"my own table")
    (mine / "notes.txt").write_text("precious")
    before = _tree(mine)
    rc = main(["match", "--graph", str(gdir), "--gps", str(csv), "--out", str(mine)])
    line = _one_line_error(capsys, "match")
    assert rc == 2 and "not written by mapfeat match" in line
    assert _tree(mine) == before
    # its own output is replaced; the user's files beside it stay
    (mine / "matched.parquet").unlink()
    for _ in range(2):
        assert main(["match", "--graph", str(gdir), "--gps", str(csv), "--out", str(mine)]) == 0
    assert sorted(os.listdir(mine)) == [
        od.MARKER,
        "lineage.json",
        "matched.parquet",
        "notes.txt",
        "route.parquet",
    ]
    assert (mine / "notes.txt").read_text() == "precious"
    # a graph folder is not a match output
    capsys.readouterr()
    rc = main(["match", "--graph", str(gdir), "--gps", str(csv), "--out", str(gdir)])
    assert rc == 2 and "holds a mapfeat graph output" in _one_line_error(capsys, "match")
