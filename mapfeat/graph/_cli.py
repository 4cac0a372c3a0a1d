"""``mapfeat graph``: build a road graph folder from OSM or an external edges file."""

from __future__ import annotations

import argparse

__all__ = ["HELP", "add_arguments", "run"]

HELP = "build a road graph from OpenStreetMap (--osm), an edges file (--edges) or osmnx GraphML (--graphml)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``mapfeat graph``.

    Parameters
    ----------
    parser
        The verb's sub-parser.
    """
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--osm", metavar="FILE", help=".osm, .osm.gz, .osm.bz2 or .osm.pbf")
    src.add_argument(
        "--edges",
        metavar="FILE",
        help="edges: GeoParquet, GeoJSON(-lines), shapefile, GeoPackage (ours or osmnx's), any CRS",
    )
    src.add_argument("--graphml", metavar="FILE", help="an osmnx GraphML file (ox.save_graphml)")
    parser.add_argument(
        "--nodes",
        metavar="FILE",
        help="nodes file for --edges (default: a GeoPackage's nodes layer)",
    )
    parser.add_argument("--layer", metavar="NAME", help="edges layer of a multi-layer --edges file")
    parser.add_argument("--nodes-layer", metavar="NAME", help="nodes layer of a multi-layer file")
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
    if not args.edges:
        for opt in ("nodes", "layer", "nodes_layer"):
            if getattr(args, opt):
                flag = "--" + opt.replace("_", "-")
                raise InputError(
                    f"{flag} goes with --edges, not --{'osm' if args.osm else 'graphml'}"
                )
    if args.service and not args.osm:
        raise InputError("--service goes with --osm (an import keeps every edge it is given)")
    if args.osm:
        from mapfeat.graph.osm import build_graph

        graph = build_graph(args.osm, config)
    elif args.graphml:
        from mapfeat.graph.edges import import_graphml

        graph = import_graphml(args.graphml, config)
    else:
        from mapfeat.graph.edges import import_edges

        graph = import_edges(
            args.edges, config, nodes=args.nodes, layer=args.layer, nodes_layer=args.nodes_layer
        )
    out = graph.save(args.out)
    c = graph.meta["counts"]
    print(
        f"graph {out}: {c['nodes']} nodes, {c['edges']} directed edges, "
        f"{c['road_km']:.2f} km of road, {c['intersections']} intersections, "
        f"{c['traffic_signals']} traffic signals, {c['crossing']} crossings, "
        f"{c['give_way']} give-way, {c['stop']} stop"
    )
    src = graph.meta.get("source") or {}
    if src.get("kind") in ("edges", "graphml"):
        what = f"{src.get('format')}" + (f" layer {src['layer']!r}" if src.get("layer") else "")
        crs = f", reprojected from {src['crs']} to WGS84" if src.get("reprojected") else ", WGS84"
        every = src.get("layout") == "every direction a row"
        lay = "rows (every direction a row)" if every else "rows"
        print(
            f"  read {c.get('input_rows')} {lay} from {what}{crs}; "
            f"{c.get('reverse_edges_added', 0)} reverse edges added"
        )
        if src.get("u_v_from_line_ends"):
            print(
                "  no u/v columns: line ends at the same point (to 1e-7 deg) are one node"
                + (
                    f"; {c['nodes_not_at_a_line_end']} nodes of the nodes file at no line end"
                    if c.get("nodes_not_at_a_line_end")
                    else ""
                )
            )
        unused = [f"{x} (edges)" for x in src.get("unused_edge_columns") or []]
        unused += [f"{x} (nodes)" for x in src.get("unused_node_columns") or []]
        if unused:
            print(f"  columns not used: {', '.join(unused)}")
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
