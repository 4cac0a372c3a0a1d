"""``mapfeat view``: offline HTML pages, a store index and one page per drive."""

from __future__ import annotations

import argparse
import sys

__all__ = ["HELP", "add_arguments", "run"]

HELP = "write offline HTML pages: a store index and one page per drive (map, features, frames)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--store", required=True, help="feature store folder or URI")
    parser.add_argument("--graph", required=True, help="graph folder the drives were matched on")
    parser.add_argument("--out", required=True, help="output folder (index.html, drives/)")
    parser.add_argument(
        "--drive",
        action="extend",
        nargs="+",
        default=None,
        metavar="ID",
        help="drive(s) to write pages for (repeatable; default: every drive with GPS)",
    )
    parser.add_argument(
        "--max-frames",
        type=int,
        default=None,
        metavar="N",
        help="camera frames per page at most (default 360, evenly spread in time)",
    )


def run(args: argparse.Namespace) -> int:
    from mapfeat.view import ViewConfig, write_view

    cfg = ViewConfig() if args.max_frames is None else ViewConfig(max_frames=args.max_frames)
    res = write_view(args.store, args.graph, args.out, args.drive, cfg)
    for d, why in res.failed.items():
        print(f"mapfeat view: drive {d}: {why}", file=sys.stderr)
    total = sum(res.sizes.values())
    print(
        f"view: {len(res.pages)} drive pages ({total / 1e6:.1f} MB, plus "
        f"{res.plotly_js.stat().st_size / 1e6:.1f} MB plotly.js shared), "
        f"{len(res.failed)} failed",
        file=sys.stderr,
    )
    print(res.index)
    if res.failed:
        return 1 if res.pages else 2
    return 0
