"""The ``mapfeat`` console script.

Each verb lives in its stage as a small module exposing ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``. Those modules import their heavy
dependencies inside ``run`` so that ``mapfeat --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from mapfeat.errors import MapfeatError

__all__ = ["main", "VERBS"]

# verb -> module implementing it (the verb names are a fixed public interface).
VERBS: dict[str, str] = {
    "graph": "mapfeat.graph._cli",
    "simulate": "mapfeat.simulate._cli",
    "ingest": "mapfeat.store._cli_ingest",
    "match": "mapfeat.match._cli",
    "extract": "mapfeat.extract._cli",
    "query": "mapfeat.store._cli_query",
    "train": "mapfeat.train._cli",
    "evaluate": "mapfeat.evaluate._cli",
    "demo": "mapfeat.demo",
    "verify": "mapfeat.store._cli_verify",
    "import": "mapfeat.io._cli_import",
    "export": "mapfeat.io._cli_export",
    "view": "mapfeat.view._cli",
}


def _load(module: str):
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        # Only a missing verb module means "not built"; a missing dependency is a real error.
        if exc.name and module.startswith(exc.name):
            return None
        raise


def build_parser() -> argparse.ArgumentParser:
    from mapfeat import __version__

    parser = argparse.ArgumentParser(
        prog="mapfeat",
        description="Map-feature pipeline and feature store for learning driving models.",
    )
    parser.add_argument("--version", action="version", version=f"mapfeat {__version__}")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for verb, module in VERBS.items():
        mod = _load(module)
        if mod is None:
            p = sub.add_parser(verb, help="(not built yet)", add_help=True)
            p.set_defaults(_run=_not_built(verb))
            p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
            continue
        p = sub.add_parser(verb, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def _not_built(verb: str):
    def run(args: argparse.Namespace) -> int:
        print(f"mapfeat {verb}: not built yet", file=sys.stderr)
        return 2

    return run


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "verb", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args._run(args) or 0)
    except MapfeatError as exc:
        print(f"mapfeat {args.verb}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"mapfeat {args.verb}: interrupted", file=sys.stderr)
        return 130


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


if __name__ == "__main__":
    sys.exit(main())
