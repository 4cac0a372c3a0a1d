"""``mapfeat ingest --src DIR --store STORE [--force]``: drive logs into the store."""

from __future__ import annotations

import argparse
import sys

__all__ = ["HELP", "add_arguments", "run"]

HELP = "copy drive logs (SRC/drives/<id>/gps|can|frames) into the store, validated"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--src", required=True, help="source folder holding drives/<drive_id>/")
    parser.add_argument("--store", required=True, help="store folder or URI (created if absent)")
    parser.add_argument(
        "--force", action="store_true", help="rewrite drives whose inputs did not change"
    )
    parser.add_argument(
        "--drives", default=None, help="comma-separated drive ids (default: every drive)"
    )
    parser.add_argument("--workers", type=int, default=None, help="worker processes")
    parser.add_argument("--engine", choices=("local", "ray"), default="local")
    parser.add_argument(
        "--tz",
        default=None,
        metavar="ZONE",
        help="IANA time zone of log times without a UTC offset, e.g. Europe/Zurich "
        "(default: such times are UTC, and a note says so)",
    )


def run(args: argparse.Namespace) -> int:
    from mapfeat.store.ingest import ingest

    drives = None
    if args.drives:
        drives = [d.strip() for d in args.drives.split(",") if d.strip()]
    rows = ingest(
        args.src,
        args.store,
        force=args.force,
        drives=drives,
        workers=args.workers,
        engine=args.engine,
        tz=args.tz,
    )
    ok = [r for r in rows if r["status"] == "ok"]
    skipped = [r for r in rows if r["status"] == "skipped"]
    failed = [r for r in rows if r["status"] == "error"]
    for r in failed:
        print(f"mapfeat ingest: drive {r['drive_id']!r}: {r.get('reason')}", file=sys.stderr)
    rejected = [r for r in ok if r.get("rejected")]
    for r in rejected:  # e.g. frames with a broken image: the other logs were written
        for why in r["rejected"].values():
            print(f"mapfeat ingest: rejected: {why}", file=sys.stderr)
    for r in ok:
        for note in r.get("notes", []):
            print(f"ingest: note: drive {r['drive_id']!r}: {note}")
    n_rows = sum(sum(r.get("rows", {}).values()) for r in ok)
    print(
        f"ingest: {len(rows)} drives: {len(ok)} written ({n_rows} rows), "
        f"{len(skipped)} unchanged, {len(failed)} failed"
        + (" (reasons on stderr; see also the errors table)" if failed else "")
    )
    if not rows:
        print("mapfeat ingest: error: no drive folders under drives/", file=sys.stderr)
        return 2
    if failed:
        return 2 if len(failed) == len(rows) else 1
    return 1 if rejected else 0
