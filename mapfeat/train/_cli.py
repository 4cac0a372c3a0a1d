"""``mapfeat train --store STORE --config FILE --out RUN``."""

from __future__ import annotations

import argparse
import sys

__all__ = ["HELP", "add_arguments", "run"]

HELP = "train a driving model from the store's samples and frames"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--store", required=True, help="feature store directory")
    parser.add_argument(
        "--config",
        help="training config (TOML, e.g. pipelines/model5_human_like.toml); "
        "optional with --resume",
    )
    parser.add_argument("--out", required=True, help="run folder to write")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its last checkpoint (a run killed before its "
        "first checkpoint starts afresh, with its own config.toml when --config is not given)",
    )
    parser.add_argument("--epochs", type=int, help="total epochs (overrides trainer.epochs)")
    parser.add_argument(
        "--device", choices=("cpu", "cuda", "auto"), help="overrides trainer.device (auto)"
    )
    parser.add_argument("--graph", help="road-graph folder (needed by the route-map branch)")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a config value (TOML syntax), repeatable, e.g. --set trainer.batch_size=8",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from mapfeat.errors import ConfigError
    from mapfeat.train.config import load_config, parse_overrides
    from mapfeat.train.trainer import train

    if args.epochs is not None and args.epochs < 1:
        raise ConfigError(f"--epochs must be >= 1, got {args.epochs}")
    overrides = parse_overrides(args.set)
    config = load_config(args.config, overrides) if args.config else None
    if config is None and overrides:
        raise ConfigError("--set needs --config")
    out = train(
        args.store,
        config,
        args.out,
        resume=args.resume,
        epochs=args.epochs,
        device=args.device,
        graph=args.graph,
        progress=not args.quiet,
    )
    print(f"mapfeat train: run written to {out}", file=sys.stderr)
    return 0
