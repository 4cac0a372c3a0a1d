"""Bit rot in a gps partition: how many single-bit flips are caught, how many read back.

Writes one gps partition (``--rows`` fixes) with ``Store.write``, then, ``--flips`` times,
flips one random bit inside its data pages (the column chunks' byte ranges from the
footer: page headers and page data) and records what each reader sees:

- ``read raises``: ``Store.read`` (pyarrow, page CRC-32 verified) fails;
- ``read same``: it returns the original values (the bit was in a page header field no
  value depends on, e.g. page statistics);
- ``read silent``: it returns *different* values without an error (silent corruption);
- ``duckdb raises`` / ``duckdb silent``: the same for DuckDB's reader (the views);
- ``check`` / ``verify``: :meth:`Store.check` (content hash in the sidecar) and the deep
  check of ``mapfeat verify`` report the partition damaged.

The same flips are applied to the file as the store wrote it before page checksums
(``write_page_checksum=False``, no content hash) for comparison.

    .venv/bin/python benchmarks/bench_bitrot.py [--flips 300] [--rows 3000] [--seed 0]
"""

from __future__ import annotations

import argparse
import random
import sys
import tempfile
import time
from pathlib import Path

import duckdb
import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from mapfeat.errors import StoreError
from mapfeat.store import Store


def _gps(n: int, seed: int) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    return pd.DataFrame(
        {
            "ts": pd.Timestamp("2024-05-01T08:00:00Z") + pd.to_timedelta(np.arange(n) * 0.1, "s"),
            "lat": 48.1 + np.cumsum(rng.normal(0, 1e-5, n)),
            "lon": 11.5 + np.cumsum(rng.normal(0, 1e-5, n)),
            "speed_kmh": rng.uniform(0, 60, n),
            "heading_deg": rng.uniform(0, 360, n),
            "accuracy_m": rng.uniform(1, 10, n),
        }
    )


def _ranges(path: Path) -> list[tuple[int, int]]:
    md = pq.ParquetFile(path).metadata
    out = []
    for rg in range(md.num_row_groups):
        for c in range(md.num_columns):
            cc = md.row_group(rg).column(c)
            start = cc.dictionary_page_offset if cc.has_dictionary_page else cc.data_page_offset
            out.append((start, start + cc.total_compressed_size))
    return out


def _same(a: pd.DataFrame, b: pd.DataFrame) -> bool:
    if len(a) != len(b) or list(a.columns) != list(b.columns):
        return False
    return all(a[c].equals(b[c]) for c in a.columns)


def _duck(path: Path):
    return duckdb.connect().sql(f"SELECT * FROM read_parquet('{path}')").to_arrow_table()


def _trial(store: Store, path: Path, good: bytes, ranges, rng, base: pd.DataFrame, ref) -> dict:
    a, b = rng.choice(ranges)
    pos = rng.randrange(a, b)
    bad = bytearray(good)
    bad[pos] ^= 1 << rng.randrange(8)
    path.write_bytes(bytes(bad))
    out = {}
    try:
        back = store.read("gps", "d")
        out["read"] = "same" if _same(back, base) else "silent"
    except StoreError:
        out["read"] = "raises"
    try:
        out["duckdb"] = "same" if _duck(path).equals(ref) else "silent"
    except duckdb.Error:
        out["duckdb"] = "raises"
    out["check"] = store.check("gps", "d") is not None
    out["verify"] = store.check("gps", "d", deep=True) is not None
    return out


def _old_style(store: Store, path: Path, df: pd.DataFrame) -> None:
    """Rewrite the partition as the store wrote it before: no page CRCs, no hash."""
    tbl = pq.read_table(path)
    pq.write_table(tbl, path, compression="zstd", store_schema=True, write_statistics=True)
    (path.parent / "_manifest.json").unlink()


def run(flips: int, rows: int, seed: int) -> dict[str, dict[str, int]]:
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label in ("now", "before"):
            store = Store(Path(tmp) / label)
            path = Path(store.write("gps", "d", _gps(rows, seed), {"fingerprint": "f"}))
            base = store.read("gps", "d")
            if label == "before":
                _old_style(store, path, base)
            good = path.read_bytes()
            ref = _duck(path)
            ranges = _ranges(path)
            rng = random.Random(seed)
            counts: dict[str, int] = {}
            for _ in range(flips):
                r = _trial(store, path, good, ranges, rng, base, ref)
                for k in ("read", "duckdb"):
                    counts[f"{k} {r[k]}"] = counts.get(f"{k} {r[k]}", 0) + 1
                for k in ("check", "verify"):
                    counts[f"{k} detects"] = counts.get(f"{k} detects", 0) + int(r[k])
            counts["file bytes"] = len(good)
            results[label] = counts
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flips", type=int, default=300)
    ap.add_argument("--rows", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = run(args.flips, args.rows, args.seed)
    keys = [
        "read raises",
        "read same",
        "read silent",
        "duckdb raises",
        "duckdb same",
        "duckdb silent",
        "check detects",
        "verify detects",
        "file bytes",
    ]
    print(f"{args.flips} single-bit flips in the data pages of a {args.rows}-fix gps partition")
    print(f"{'':16} {'now':>8} {'before':>8}")
    for k in keys:
        print(f"{k:16} {res['now'].get(k, 0):>8} {res['before'].get(k, 0):>8}")
    print(f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
