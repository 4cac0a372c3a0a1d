"""The console script: every SPEC §2 verb is listed and answers --help."""

from __future__ import annotations

import subprocess
import sys

import pytest

from mapfeat.cli import VERBS, main

SPEC_VERBS = [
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


def test_verbs_are_the_spec_verbs():
    assert list(VERBS) == SPEC_VERBS


def test_help_lists_every_verb():
    out = subprocess.run(
        [sys.executable, "-m", "mapfeat.cli", "--help"], capture_output=True, text=True, check=True
    ).stdout
    for verb in SPEC_VERBS:
        assert f"    {verb}" in out


@pytest.mark.parametrize("verb", SPEC_VERBS)
def test_each_verb_has_help(verb, capsys):
    with pytest.raises(SystemExit) as exc:
        main([verb, "--help"])
    assert exc.value.code == 0
    assert "usage: mapfeat" in capsys.readouterr().out


def test_no_verb_is_a_usage_error(capsys):
    assert main([]) == 2
    assert "usage: mapfeat" in capsys.readouterr().err
