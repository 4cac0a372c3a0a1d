"""``mapfeat verify --store STORE``: check every partition; list what is damaged or stale."""

from __future__ import annotations

import argparse
import sys

__all__ = ["HELP", "add_arguments", "run"]

HELP = "check every partition (page checksums, content hashes, inputs) and list what is wrong"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--store", required=True, help="store folder or URI")
    parser.add_argument(
        "--quick",
        action="store_true",
        help="compare content hashes only (decode pages only where no hash is recorded)",
    )
    parser.add_argument(
        "--no-quarantine",
        action="store_true",
        help="only report: do not record damaged partitions in the errors table",
    )


def run(args: argparse.Namespace) -> int:
    from mapfeat.errors import StoreError
    from mapfeat.store.store import Store
    from mapfeat.store.verify import verify_store

    store = Store(args.store)
    if not store.exists():
        raise StoreError(f"{args.store}: store not found")
    checked, findings = verify_store(
        store, deep=not args.quick, quarantine=not args.no_quarantine, progress=True
    )
    for f in findings:
        print(f)
    damaged = sum(f.kind == "damaged" for f in findings)
    stale = len(findings) - damaged
    tail = ""
    if damaged and not args.no_quarantine:
        tail = (
            " (damaged ones quarantined: `mapfeat ingest --force` rewrites inputs from the source)"
        )
    print(f"verify: {checked} partitions checked: {damaged} damaged, {stale} stale{tail}")
    if findings:
        print(f"mapfeat verify: {damaged} damaged, {stale} stale partition(s)", file=sys.stderr)
        return 1
    return 0
