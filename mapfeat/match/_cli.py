"""``mapfeat match``: map-match the GPS traces of a store, or one trace file."""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

from mapfeat._batchcli import add_batch_arguments, batch_drives

__all__ = ["HELP", "add_arguments", "run", "write_single"]

HELP = "map-match every GPS trace in the store (or one --gps file) onto the road graph"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``mapfeat match``.

    Parameters
    ----------
    parser
        The verb's sub-parser.
    """
    parser.add_argument(
        "--graph",
        required=True,
        metavar="DIR",
        help="graph folder (mapfeat graph): a path or a URI (file:///..., s3://...)",
    )
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--store", metavar="STORE", help="feature store: match every drive's gps")
    src.add_argument(
        "--gps", metavar="FILE", help="one trace (.csv, .gpx or .parquet) instead of a store"
    )
    parser.add_argument(
        "--out", metavar="OUTDIR", help="with --gps: folder for matched.parquet and route.parquet"
    )
    parser.add_argument(
        "--can",
        metavar="FILE",
        help="with --gps: the drive's CAN log (.csv or .parquet: ts, steering_deg, speed_kmh) "
        "for dead reckoning between the fixes",
    )
    parser.add_argument(
        "--no-odometry",
        action="store_true",
        help="ignore the CAN log and the GPS speed (the fixes alone place the car)",
    )
    add_batch_arguments(parser, redo="re-match drives that are current")
    parser.add_argument(
        "--sigma-z", type=float, metavar="M", help="GPS noise sigma in m (default: estimated)"
    )
    parser.add_argument(
        "--search-radius", type=float, metavar="M", help="candidate radius without accuracy_m"
    )


def _config(args: argparse.Namespace):
    from mapfeat.match.config import MatchConfig

    kw = {}
    if args.sigma_z is not None:
        kw["sigma_z"] = args.sigma_z
    if args.search_radius is not None:
        kw["search_radius_m"] = args.search_radius
    if getattr(args, "no_odometry", False):
        kw["odometry"] = False
    return MatchConfig(**kw)


def write_single(result, out_dir: str | os.PathLike, drive_id: str) -> Path:
    """Write a ``MatchResult`` as ``OUTDIR/matched.parquet`` and ``OUTDIR/route.parquet``.

    Both files are written to a temporary folder beside ``OUTDIR`` and moved into place
    only when both are complete, so a failure leaves no partial output.

    Parameters
    ----------
    result
        The match result.
    out_dir
        Output folder (created if absent).
    drive_id
        Value of the ``drive_id`` column (the store tables' key).

    Returns
    -------
    pathlib.Path
        The output folder.
    """
    import pyarrow.parquet as pq

    from mapfeat._outdir import read_marker, write_marker
    from mapfeat.errors import InputError, OutputDirError
    from mapfeat.store import conform

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    # an existing matched/route file is replaced only when our marker says we wrote it
    names = ("matched.parquet", "route.parquet")
    marker = read_marker(out) if out.is_dir() else None
    if marker is not None and marker["kind"] != "match":
        raise OutputDirError(
            f"{out}: holds a mapfeat {marker['kind']} output; choose another --out"
        )
    for name in names:
        if (out / name).exists() and (marker is None or name not in marker["entries"]):
            raise OutputDirError(
                f"{out / name}: exists and was not written by mapfeat match; refusing to "
                "overwrite: move it away or choose another --out"
            )
    parent = out.parent if str(out.parent) else Path(".")
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=parent))
    try:
        for name, df in (("matched", result.matched), ("route", result.route)):
            df = df.copy()
            df.insert(0, "drive_id", drive_id)
            tbl = conform(name, df, where=f"{out / name}.parquet")
            pq.write_table(tbl, tmp / f"{name}.parquet", compression="zstd")
        if not out.exists():
            write_marker(tmp, "match")
            os.replace(tmp, out)
        else:
            for name in ("route", "matched"):
                os.replace(tmp / f"{name}.parquet", out / f"{name}.parquet")
            write_marker(out, "match", entries=names)
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def run(args: argparse.Namespace) -> int:
    """Run ``mapfeat match``.

    Parameters
    ----------
    args
        Parsed arguments.

    Returns
    -------
    int
        0 when every drive is done; 1 when some failed and others were done; 2 when all
        failed (see the ``errors`` table).
    """
    from mapfeat.errors import InputError

    config = _config(args)
    if args.gps is not None:
        if not args.out:
            raise InputError("--gps needs --out OUTDIR")
        from mapfeat.graph import RoadGraph
        from mapfeat.io import notes, read_gps
        from mapfeat.match.trace import Matcher

        df, counts = read_gps(args.gps)
        for note in notes(counts, str(args.gps)):  # epoch unit, zone, dropped years, no times
            print(f"match: note: {note}", file=sys.stderr)
        can = None
        if args.can is not None:
            from mapfeat.io import read_can

            can, _ = read_can(args.can)
        graph = RoadGraph.load(args.graph)
        res = Matcher(graph, config).match(df, can)
        write_single(res, args.out, Path(args.gps).stem)
        st = res.stats
        print(
            f"match: {st['fixes']} fixes, {st.get('unmatched', st['fixes'])} unmatched, "
            f"{st.get('segments', 0)} segment(s) -> {args.out}",
            file=sys.stderr,
        )
        return 0
    if args.out or args.can:
        raise InputError(
            "--out and --can go with --gps; with --store the results go into the store, "
            "and each drive's can partition is read from it"
        )
    from mapfeat.match.store_job import match_store

    drives = batch_drives(args)
    rows = match_store(
        args.store,
        args.graph,
        config,
        drives=drives,
        engine=args.engine,
        workers=args.workers,
        force=args.force,
        ray_address=args.ray_address,
    )
    counts = {s: sum(r.get("status") == s for r in rows) for s in ("ok", "skipped", "error")}
    print(
        f"match: {counts['ok']} drives done, {counts['skipped']} current, {counts['error']} failed",
        file=sys.stderr,
    )
    for r in rows:
        if r.get("status") == "error":
            print(f"mapfeat match: drive {r['drive_id']}: {r.get('reason')}", file=sys.stderr)
    if counts["error"]:
        return 1 if counts["error"] < len(rows) else 2
    return 0
