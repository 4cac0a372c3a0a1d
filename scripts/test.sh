#!/usr/bin/env bash
# The whole test suite, lint included. Run after scripts/setup.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
.venv/bin/ruff check .
.venv/bin/ruff format --check .
# -m selects the slow tests too (a plain `pytest` leaves them out).
.venv/bin/python -m pytest -q -p no:cacheprovider -m "slow or not slow" "$@"
