"""``mapfeat extract``: the 15 map features on the 0.1 s grid for every matched drive."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import sys

from mapfeat._batchcli import add_batch_arguments, batch_drives

__all__ = ["HELP", "add_arguments", "run"]

HELP = "compute the 15 map features on the 0.1 s grid for every matched drive"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``mapfeat extract``.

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
    parser.add_argument("--store", required=True, metavar="STORE", help="feature store")
    add_batch_arguments(parser, redo="recompute drives that are current")
    parser.add_argument(
        "--config",
        metavar="FILE",
        default=None,
        help="extract.toml: any ExtractConfig field as `name = value` (recorded in the "
        "features' lineage); --mode, --odometry and --free-flow given here override it",
    )
    parser.add_argument(
        "--mode",
        choices=("causal", "offline"),
        default=None,
        help="causal (default): point-in-time features, a row at t from the logs up to t "
        "(the 'features' table); offline: positions smoothed with the whole drive (the "
        "'features_offline' table)",
    )
    parser.add_argument(
        "--odometry",
        choices=("on", "off"),
        default=None,
        help="use CAN speed for the position between fixes (default on)",
    )
    parser.add_argument(
        "--free-flow",
        choices=("geometry", "fleet"),
        default=None,
        help="free-flow speed: the median speed of the store's other drives per edge "
        "(leave-one-out; road geometry where they have too few samples; the default), or "
        "road geometry and the limit everywhere",
    )


@contextlib.contextmanager
def _ray_address(address: str | None):
    """Point the Ray engine at ``address`` for the job (as ``$RAY_ADDRESS``, which the
    engine and Ray read), restoring the environment afterwards."""
    if not address:
        yield
        return
    old = os.environ.get("RAY_ADDRESS")
    os.environ["RAY_ADDRESS"] = address
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("RAY_ADDRESS", None)
        else:
            os.environ["RAY_ADDRESS"] = old


def run(args: argparse.Namespace) -> int:
    """Run ``mapfeat extract``.

    Parameters
    ----------
    args
        Parsed arguments.

    Returns
    -------
    int
        0 when every drive is done, 1 when some failed (see the ``errors`` table).
    """
    from mapfeat.extract.config import ExtractConfig
    from mapfeat.extract.store_job import _check, extract_store, feature_table

    drives = batch_drives(args)
    config = ExtractConfig.from_toml(args.config) if args.config else ExtractConfig()
    given = {"mode": args.mode, "free_flow": args.free_flow}
    if args.odometry is not None:
        given["odometry"] = args.odometry == "on"
    config = dataclasses.replace(config, **{k: v for k, v in given.items() if v is not None})
    with _ray_address(args.ray_address):
        rows = extract_store(
            args.store,
            args.graph,
            config,
            drives=drives,
            engine=args.engine,
            workers=args.workers,
            force=args.force,
        )
    _check(rows)
    counts = {s: sum(r.get("status") == s for r in rows) for s in ("ok", "skipped", "error")}
    n_rows = sum(int(r.get("rows", 0)) for r in rows)
    print(
        f"extract: {counts['ok']} drives done ({n_rows} rows), {counts['skipped']} current, "
        f"{counts['error']} failed; table {feature_table(config)}",
        file=sys.stderr,
    )
    for r in rows:
        if r.get("status") == "error":
            print(f"extract: drive {r['drive_id']}: {r.get('reason')}", file=sys.stderr)
    return 1 if counts["error"] else 0
