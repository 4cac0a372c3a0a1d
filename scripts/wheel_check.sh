#!/usr/bin/env bash
# Build the wheel, install it in a fresh venv outside the checkout, and run mapfeat from
# there: `mapfeat demo --quick` and a store round trip. Proves the package carries its own
# data (schemas, pipeline configs). Run after scripts/setup.sh (it uses .venv's `build`).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
.venv/bin/python -m build --wheel --outdir "$WORK/dist" . >"$WORK/build.log" 2>&1 || {
  cat "$WORK/build.log"; exit 1; }
"$PY" -m venv "$WORK/venv"
pip_install() {
  "$WORK/venv/bin/python" -m pip install -q "$@" >"$WORK/pip.log" 2>&1 || { cat "$WORK/pip.log"; exit 1; }
}
pip_install --upgrade pip
pip_install "torch==2.13.0"  # the CPU build (see scripts/setup.sh)
pip_install "$WORK"/dist/mapfeat-*.whl
cd "$WORK"  # nothing of the checkout is importable from here
"$WORK/venv/bin/python" - <<'PY'
import pathlib, sys
import mapfeat
where = pathlib.Path(mapfeat.__file__).resolve()
assert "site-packages" in where.parts, f"mapfeat imported from {where}, not the wheel"
print(f"wheel check: mapfeat {mapfeat.__version__} from {where.parent}")
PY
"$WORK/venv/bin/mapfeat" demo --quick --out "$WORK/demo"
test -s "$WORK/demo/report/report.md"
"$WORK/venv/bin/python" - "$WORK/store" <<'PY'
import sys

import pandas as pd

from mapfeat.store import Store

store = Store(sys.argv[1])
gps = pd.DataFrame({
    "ts": pd.to_datetime([0, 1, 2], unit="s", utc=True),
    "lat": [47.37, 47.3701, 47.3702],
    "lon": [8.54, 8.5401, 8.5402],
})
store.write("gps", "w1", gps, manifest={"fingerprint": "wheel-check"})
back = store.read("gps", "w1")
assert back["lat"].tolist() == gps["lat"].tolist(), back
assert store.manifest("gps", "w1")["fingerprint"] == "wheel-check"
print(f"wheel check: store round trip ({len(back)} rows, schema from the package)")
PY
echo "wheel check: passed"
