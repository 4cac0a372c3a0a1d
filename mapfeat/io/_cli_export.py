"""``mapfeat export --store STORE --format drive360|geojson|gpx --out FILE|DIR [--drive ID]``."""

from __future__ import annotations

import argparse

__all__ = ["HELP", "add_arguments", "run"]

HELP = "export drives: features as Drive360 CSV; matched routes and fixes as GeoJSON or GPX"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--store", required=True, help="store folder or URI")
    parser.add_argument("--format", required=True, choices=("drive360", "geojson", "gpx"))
    parser.add_argument(
        "--out",
        required=True,
        help="output file with a suffix (.csv, .geojson, .gpx: all drives in one file), or a "
        "folder (existing, or a new path without a suffix: one file per drive)",
    )
    parser.add_argument(
        "--drive",
        action="append",
        default=None,
        metavar="ID",
        help="drive to export (repeat, or comma-separated; default: every drive)",
    )
    parser.add_argument(
        "--graph", default=None, help="graph folder: GeoJSON routes follow its edge geometry"
    )


def run(args: argparse.Namespace) -> int:
    from mapfeat.errors import StoreError
    from mapfeat.io.export import export_drives
    from mapfeat.store import Store

    store = Store(args.store)
    if not store.exists():
        raise StoreError(f"{args.store}: no store here")
    ids = None
    if args.drive:
        ids = [d.strip() for arg in args.drive for d in arg.split(",") if d.strip()]
    graph = None
    if args.graph:
        from mapfeat.graph import RoadGraph

        graph = RoadGraph.load(args.graph)
    paths = export_drives(store, args.format, args.out, ids, graph=graph)
    for p in paths:
        print(f"export: wrote {p}")
    return 0
