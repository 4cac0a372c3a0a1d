"""Package data: the bundled schemas and pipeline configs equal the repository's copies."""

from __future__ import annotations

from pathlib import Path

import pytest

import mapfeat
from mapfeat.demo import pipeline_configs
from mapfeat.store.schemas import SCHEMA_DIR, TABLES, load_schema

ROOT = Path(__file__).resolve().parents[1]
PKG = Path(mapfeat.__file__).resolve().parent

# (user-facing copy in the repository, bundled copy in the package, pattern)
PAIRS = [
    (ROOT / "data" / "schemas", PKG / "schemas", "*.json"),
    (ROOT / "pipelines", PKG / "pipelines", "*.toml"),
]


@pytest.mark.parametrize("repo_dir, pkg_dir, pattern", PAIRS, ids=["schemas", "pipelines"])
def test_bundled_copies_equal_the_repository_files(repo_dir, pkg_dir, pattern):
    if not repo_dir.is_dir():
        pytest.skip(f"{repo_dir} absent (an installed package, not a checkout)")
    repo = {p.name: p.read_bytes() for p in repo_dir.glob(pattern)}
    pkg = {p.name: p.read_bytes() for p in pkg_dir.glob(pattern)}
    assert repo, f"no {pattern} in {repo_dir}"
    assert sorted(repo) == sorted(pkg)
    differ = [name for name in repo if repo[name] != pkg[name]]
    assert not differ, f"{differ} differ between {repo_dir} and {pkg_dir}: copy one over the other"


def test_schemas_load_from_the_package():
    assert SCHEMA_DIR == PKG / "schemas"
    for table in TABLES:
        assert len(load_schema(table)) > 0


def test_pipeline_configs_are_the_five_bundled_models():
    names = [p.name for p in pipeline_configs()]
    assert len(names) == 5 and names == sorted(names)
    assert all(p.parent == PKG / "pipelines" for p in pipeline_configs())
