"""Stage code versions: a hash of the modules a stage runs decides what a re-run redoes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import mapfeat
from mapfeat import _codehash
from mapfeat.cli import main

PKG = Path(mapfeat.__file__).resolve().parent


def _codes_of(copy_root: Path) -> dict[str, str]:
    """Stage codes as a fresh interpreter computes them from the package copy in ``copy_root``."""
    env = {**os.environ, "PYTHONPATH": str(copy_root), "PYTHONDONTWRITEBYTECODE": "1"}
    code = (
        "import json, mapfeat; from mapfeat._codehash import stage_code, STAGE_ENTRIES;"
        f"assert mapfeat.__file__.startswith({str(copy_root)!r}), mapfeat.__file__;"
        "print(json.dumps({s: stage_code(s) for s in STAGE_ENTRIES}))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        cwd=copy_root,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout)


@pytest.fixture(scope="module")
def pkg_copy(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("pkg")
    shutil.copytree(PKG, root / "mapfeat", ignore=shutil.ignore_patterns("__pycache__"))
    return root


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, f"{old!r} not in {path}"
    path.write_text(text.replace(old, new, 1))


def _codes_after_edit(pkg_copy: Path, rel: str) -> dict[str, str]:
    target = pkg_copy / "mapfeat" / rel
    original = target.read_text()
    try:
        target.write_text(original + "\n_UNUSED_CONSTANT = 1\n")
        return _codes_of(pkg_copy)
    finally:
        target.write_text(original)


def test_a_code_change_in_the_matcher_re_matches(pkg_copy):
    before = _codes_of(pkg_copy)
    # the HMM runs in matching, and in extraction exactly where extraction imports it
    # (the causal features run the online matcher)
    after = _codes_after_edit(pkg_copy, "match/hmm.py")
    assert after["match"] != before["match"]
    extract_runs_hmm = "mapfeat.match.hmm" in _codehash.stage_modules("extract")
    assert (after["extract"] != before["extract"]) == extract_runs_hmm
    assert after["ingest"] == before["ingest"]


def test_comments_docstrings_and_other_stages_change_nothing(pkg_copy):
    before = _codes_of(pkg_copy)
    hmm = pkg_copy / "mapfeat" / "match" / "hmm.py"
    trainer = pkg_copy / "mapfeat" / "train" / "trainer.py"
    saved = {p: p.read_text() for p in (hmm, trainer)}
    try:
        # a docstring reworded, a comment added, a function's layout changed
        text = saved[hmm].replace('"""', '"""Reworded. ', 1)
        hmm.write_text(text.replace("\nimport ", "\n# a comment\nimport ", 1) + "\n\n")
        trainer.write_text(saved[trainer] + "\n_TRAINER_ONLY = 2\n")
        after = _codes_of(pkg_copy)
    finally:
        for p, text in saved.items():
            p.write_text(text)
    assert after == before


def test_an_extractor_change_changes_the_extract_code(pkg_copy):
    before = _codes_of(pkg_copy)
    target = pkg_copy / "mapfeat" / "extract" / "features.py"
    original = target.read_text()
    try:
        target.write_text(original + "\n_UNUSED_CONSTANT = 3\n")
        after = _codes_of(pkg_copy)
    finally:
        target.write_text(original)
    assert after["extract"] != before["extract"]
    assert after["match"] == before["match"]


def test_stage_modules_follow_imports_inside_functions():
    mods = _codehash.stage_modules("match")
    # store_job imports the matcher inside a function; it must still be covered
    assert "mapfeat.match.trace" in mods or "mapfeat.match.lattice" in mods
    assert "mapfeat.match.hmm" in mods
    assert not any(m.startswith("mapfeat.train") for m in mods)


@pytest.fixture(scope="module")
def small_store(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("codehash")
    assert main(["simulate", "--out", str(root / "sim"), "--minutes", "0.5", "--no-frames",
                 "--drives", "2", "--seed", "5", "--quiet", "--no-truth-features"]) == 0  # fmt: skip
    assert main(["graph", "--osm", str(root / "sim" / "town.osm"), "--out", str(root / "g")]) == 0
    assert main(["ingest", "--src", str(root / "sim"), "--store", str(root / "s")]) == 0
    assert main(["match", "--graph", str(root / "g"), "--store", str(root / "s")]) == 0
    assert main(["extract", "--graph", str(root / "g"), "--store", str(root / "s")]) == 0
    return {"store": root / "s", "graph": root / "g"}


def test_rerun_skips_until_the_stage_code_changes(small_store, monkeypatch):
    from mapfeat.extract.store_job import extract_store
    from mapfeat.match.store_job import match_store

    store, graph = small_store["store"], small_store["graph"]
    assert {r["status"] for r in match_store(store, graph)} == {"skipped"}
    # a new commit or a docs edit (the git-derived version the store records) is no code change
    for where in ("mapfeat.store.store.code_version", "mapfeat.store.code_version"):
        monkeypatch.setattr(where, lambda: "0.1.0+gdocs-only-commit")
    assert {r["status"] for r in extract_store(store, graph)} == {"skipped"}
    # a change in the matcher's code re-matches every drive
    real = _codehash.stage_code
    monkeypatch.setattr(
        "mapfeat.match.store_job.stage_code",
        lambda stage: real(stage) + ("-edited" if stage == "match" else ""),
    )
    statuses = [r["status"] for r in match_store(store, graph)]
    assert statuses and "skipped" not in statuses
