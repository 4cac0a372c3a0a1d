"""``mapfeat match``: map-match the GPS traces of a store, or one trace file."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

from mapfeat._batchcli import add_batch_arguments, batch_drives

__all__ = ["HELP", "add_arguments", "run", "write_single", "read_config"]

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
        "--config",
        metavar="TOML",
        help="matcher settings: tables named by phase ([emission], [transition], [stops], "
        "[odometry], [can], ...; see docs/match.md); recorded in the outputs' lineage",
    )
    parser.add_argument(
        "--sigma-z", type=float, metavar="M", help="GPS noise sigma in m (default: estimated)"
    )
    parser.add_argument(
        "--search-radius", type=float, metavar="M", help="candidate radius without accuracy_m"
    )


def read_config(path: str | os.PathLike):
    """Read a ``MatchConfig`` from a TOML file of tables named by phase.

    Parameters
    ----------
    path
        The file, e.g. ``[emission]\nsigma_z = 4.0\n[odometry]\nenabled = false``.

    Returns
    -------
    MatchConfig
        The configuration (fields left out keep their defaults).

    Raises
    ------
    ConfigError
        If the file is missing, not TOML, or names an unknown table or setting.
    """
    import tomllib

    from mapfeat.errors import ConfigError
    from mapfeat.match.config import MatchConfig

    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise ConfigError(f"{path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not TOML: {exc}") from None
    return MatchConfig.from_dict(data, where=str(path))


def _config(args: argparse.Namespace):
    from dataclasses import replace

    from mapfeat.match.config import MatchConfig

    config = read_config(args.config) if getattr(args, "config", None) else MatchConfig()
    if args.sigma_z is not None:
        config = replace(config, emission=replace(config.emission, sigma_z=args.sigma_z))
    if args.search_radius is not None:
        config = replace(
            config, candidates=replace(config.candidates, search_radius_m=args.search_radius)
        )
    if getattr(args, "no_odometry", False):
        config = replace(config, odometry=replace(config.odometry, enabled=False))
    return config


def write_single(result, out_dir: str | os.PathLike, drive_id: str, lineage=None) -> Path:
    """Write a ``MatchResult`` as ``OUTDIR/matched.parquet`` and ``OUTDIR/route.parquet``
    (and ``OUTDIR/lineage.json`` with ``lineage``).

    The files are written to a temporary folder beside ``OUTDIR`` and moved into place
    only when all are complete, so a failure leaves no partial output.

    Parameters
    ----------
    result
        The match result.
    out_dir
        Output folder (created if absent).
    drive_id
        Value of the ``drive_id`` column (the store tables' key).
    lineage
        What the outputs were made from (inputs, configuration, warnings), or ``None``.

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
    if lineage is not None:
        names = (*names, "lineage.json")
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
        if lineage is not None:
            text = json.dumps(lineage, indent=2, default=str) + "\n"
            (tmp / "lineage.json").write_text(text, encoding="utf-8")
        if not out.exists():
            write_marker(tmp, "match", entries=names)
            os.replace(tmp, out)
        else:
            for name in ("lineage.json", "route.parquet", "matched.parquet"):
                if name in names:
                    os.replace(tmp / name, out / name)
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
        res = Matcher(graph, config).match(df, can)  # off the graph: MatchError
        st = res.stats
        lineage = {
            "inputs": {"gps": str(args.gps), "can": args.can, "graph": str(args.graph)},
            "config_file": args.config,
            "params": config.to_dict(),
            "notes": list(st.get("warnings", [])),
        }
        write_single(res, args.out, Path(args.gps).stem, lineage)
        matched = st["fixes"] - st.get("unmatched", st["fixes"])
        share = matched / st["fixes"] if st["fixes"] else 0.0
        print(
            f"match: {st['fixes']} fixes, {matched} matched ({share:.0%}), "
            f"{st.get('segments', 0)} segment(s) -> {args.out}",
            file=sys.stderr,
        )
        for w in st.get("warnings", []):
            print(f"mapfeat match: warning: {w}", file=sys.stderr)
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
        for w in r.get("warnings") or ():
            print(f"mapfeat match: drive {r['drive_id']}: warning: {w}", file=sys.stderr)
    if counts["error"]:
        return 1 if counts["error"] < len(rows) else 2
    return 0
