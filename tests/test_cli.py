"""The console script: every public verb is listed, built, and answers --help."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

from mapfeat.cli import VERBS, main

# The verbs whose names outside tools rely on, in this order, then the later ones.
FIXED_VERBS = [
    "graph",
    "simulate",
    "ingest",
    "match",
    "extract",
    "query",
    "train",
    "evaluate",
    "demo",
]
LATER_VERBS = ["verify", "import", "export", "view"]
ALL_VERBS = FIXED_VERBS + LATER_VERBS


def test_verbs_are_the_public_verbs():
    assert list(VERBS) == ALL_VERBS


@pytest.mark.parametrize("verb", ALL_VERBS)
def test_every_verb_module_imports(verb):
    # an import error is a failure here, never a silent "not built yet"
    mod = importlib.import_module(VERBS[verb])
    assert callable(mod.run) and callable(mod.add_arguments) and mod.HELP


def test_help_lists_every_verb():
    out = subprocess.run(
        [sys.executable, "-m", "mapfeat.cli", "--help"], capture_output=True, text=True, check=True
    ).stdout
    for verb in ALL_VERBS:
        assert f"    {verb}" in out


@pytest.mark.parametrize("verb", ALL_VERBS)
def test_each_verb_has_help(verb, capsys):
    with pytest.raises(SystemExit) as exc:
        main([verb, "--help"])
    assert exc.value.code == 0
    assert "usage: mapfeat" in capsys.readouterr().out


def test_no_verb_is_a_usage_error(capsys):
    assert main([]) == 2
    assert "usage: mapfeat" in capsys.readouterr().err
