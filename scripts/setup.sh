#!/usr/bin/env bash
# Create .venv and install mapfeat with its dev tools. Idempotent: a second run is quick.
# torch's version is pinned, not its build: pip takes it from its configured sources (PyPI on
# Linux: the CUDA build; a local wheel folder may hold the CPU build). A torch already in
# .venv at this version is kept, so install the build you want first (README, Set-up).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null
.venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".[dev,ray,video]"
