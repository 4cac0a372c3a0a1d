"""Options shared by the per-drive batch verbs (``mapfeat match``, ``mapfeat extract``)."""

from __future__ import annotations

import argparse

from mapfeat.errors import InputError

__all__ = ["add_batch_arguments", "batch_drives"]


def add_batch_arguments(parser: argparse.ArgumentParser, *, redo: str) -> None:
    """Register ``--drives``, ``--engine``, ``--workers``, ``--ray-address`` and ``--force``.

    Parameters
    ----------
    parser
        The verb's sub-parser.
    redo
        What ``--force`` redoes, for its help text (e.g. "re-match drives that are current").
    """
    parser.add_argument(
        "--drives", metavar="ID,...", help="comma-separated drive ids (default: every drive)"
    )
    parser.add_argument("--engine", choices=("local", "ray"), default="local", help="batch engine")
    parser.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="worker processes (default: cores); with --engine ray, the number of Ray actors "
        "(default: the cluster's CPUs)",
    )
    parser.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="with --engine ray: the Ray cluster (ray://HOST:10001, HOST:6379 or auto); "
        "default $RAY_ADDRESS, else a local Ray is started",
    )
    parser.add_argument("--force", action="store_true", help=redo)


def batch_drives(args: argparse.Namespace) -> list[str] | None:
    """Validate the batch options; return the ``--drives`` list (``None``: every drive)."""
    drives = None
    if args.drives:
        drives = [d.strip() for d in args.drives.split(",") if d.strip()]
        if not drives:
            raise InputError("--drives: no drive id given")
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be >= 1, got {args.workers}")
    if args.ray_address and args.engine != "ray":
        raise InputError("--ray-address goes with --engine ray")
    return drives
