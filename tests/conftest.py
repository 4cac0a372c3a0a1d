"""Shared fixtures. Real data lives in ../shared/data beside the checkout (CI has it, a
user's clone does not): tests that need it use ``shared_data`` and skip with a reason."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of ../shared/data; skips the test where it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared real data not found at {SHARED_DATA} (only beside the dev checkout)")
    return SHARED_DATA
