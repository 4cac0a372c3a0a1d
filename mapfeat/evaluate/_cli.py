"""``mapfeat evaluate``: metrics, scenario tables, error diagnosis, PID baseline, report."""

from __future__ import annotations

import argparse
import sys

__all__ = ["HELP", "add_arguments", "run"]

HELP = "evaluate trained runs on their test split: report.md, metrics.csv and PNG plots"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--store", required=True, help="feature store folder")
    parser.add_argument("--run", required=True, help="run folder written by `mapfeat train`")
    parser.add_argument(
        "--out",
        required=True,
        help="report folder to write: absent, empty, or an earlier report (then replaced); "
        "any other folder is refused",
    )
    parser.add_argument(
        "--compare",
        nargs="+",
        default=[],
        metavar="RUN",
        help="more run folders: the paper's Table-1 layout over all runs",
    )
    parser.add_argument(
        "--pid-reference",
        default=None,
        metavar="RUN",
        help="smooth every other run with a PID loop tuned to this run's comfort",
    )
    parser.add_argument(
        "--truth",
        default=None,
        metavar="SIM",
        help="the `mapfeat simulate` output the drives come from: adds the human's "
        "comfort on the noise-free commands",
    )


def run(args: argparse.Namespace) -> int:
    from mapfeat.evaluate import evaluate

    res = evaluate(
        args.store,
        args.run,
        args.out,
        compare=tuple(args.compare),
        pid_reference=args.pid_reference,
        truth=args.truth,
    )
    print(f"report: {res.out / 'report.md'}", file=sys.stderr)
    return 0
