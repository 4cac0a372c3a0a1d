"""``mapfeat graph``: build a road graph folder from OSM or an external edges file."""

from __future__ import annotations

import argparse

__all__ = ["HELP", "add_arguments", "run"]

HELP = "build a road graph from OpenStreetMap (--osm) or an edges file (--edges)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``mapfeat graph``.

    Parameters
    ----------
    parser
        The verb's sub-parser.
    """
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--osm", metavar="FILE", help=".osm, .osm.gz, .osm.bz2 or .osm.pbf")
    src.add_argument("--edges", metavar="FILE", help="GeoParquet, GeoJSON or GeoJSON-lines edges")
    parser.add_argument("--nodes", metavar="FILE", help="optional nodes file for --edges")
    parser.add_argument("--out", metavar="DIR", required=True, help="graph folder to write")
    parser.add_argument("--service", action="store_true", help="also keep highway=service roads")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Build and save the graph, then print a one-paragraph summary.

    Parameters
    ----------
    args
        Parsed options.

    Returns
    -------
    int
        0 on success (errors raise ``MapfeatError``, printed by the CLI).
    """
    from mapfeat.errors import InputError
    from mapfeat.graph.config import GraphConfig

    config = GraphConfig(service=args.service, progress=not args.quiet)
    if args.osm:
        if args.nodes:
            raise InputError("--nodes goes with --edges, not --osm")
        from mapfeat.graph.osm import build_graph

        graph = build_graph(args.osm, config)
    else:
        from mapfeat.graph.edges import import_edges

        graph = import_edges(args.edges, config, nodes=args.nodes)
    out = graph.save(args.out)
    c = graph.meta["counts"]
    print(
        f"graph {out}: {c['nodes']} nodes, {c['edges']} directed edges, "
        f"{c['road_km']:.2f} km of road, {c['intersections']} intersections, "
        f"{c['traffic_signals']} traffic signals, {c['crossing']} crossings, "
        f"{c['give_way']} give-way, {c['stop']} stop"
    )
    if c.get("degenerate_ways_skipped"):
        n = c["degenerate_ways_skipped"]
        print(f"  {n} way{'s' if n != 1 else ''} with fewer than two distinct nodes skipped")
    cut = [
        (c.get("loops_split", 0), "road{} from a node to itself cut in three"),
        (c.get("parallel_roads_split", 0), "road{} parallel to another cut in two"),
    ]
    said = [m.format("s" if n != 1 else "") for n, m in cut if n]
    if said:
        text = ", ".join(
            f"{n} {m}" for (n, _), m in zip([x for x in cut if x[0]], said, strict=True)
        )
        print(f"  {text}")
    if c.get("clipped_ways"):
        print(
            f"  {c['clipped_ways']} ways cut at the extract boundary ({c['missing_node_refs']} missing node refs)"
        )
    return 0
