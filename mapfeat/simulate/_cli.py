"""``mapfeat simulate``: the synthetic town and drives."""

from __future__ import annotations

import argparse

__all__ = ["HELP", "add_arguments", "run"]

HELP = "synthetic town (town.osm) plus drives in the ingest layout, with ground truth"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``mapfeat simulate``."""
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument(
        "--minutes", type=float, default=10.0, help="simulated minutes per drive (default 10)"
    )
    parser.add_argument("--drives", type=int, default=2, help="number of drives (default 2)")
    parser.add_argument(
        "--gps-hz", type=float, default=1.0, help="GPS fix rate in Hz, up to 10 (default 1)"
    )
    parser.add_argument(
        "--no-frames", action="store_true", help="do not render camera frames (much faster)"
    )
    parser.add_argument(
        "--image-size",
        default="128x64",
        metavar="WxH",
        help="camera frame size in pixels (default 128x64)",
    )
    parser.add_argument(
        "--no-truth-features",
        action="store_true",
        help="skip truth/<drive>/features.parquet",
    )
    parser.add_argument(
        "--vary",
        type=float,
        default=0.0,
        metavar="V",
        help="draw each drive's GPS noise, steering ratio and wheelbase within ±V "
        "(0.5: ±50 %%) of the defaults, recorded in its truth (default 0: off)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    """Run ``mapfeat simulate``; bad arguments raise a one-line ``ConfigError``."""
    from mapfeat.errors import ConfigError
    from mapfeat.simulate import SimConfig, simulate

    try:
        w, h = (int(v) for v in str(args.image_size).lower().split("x"))
    except ValueError:
        raise ConfigError(f"--image-size {args.image_size!r}: expected WxH, e.g. 128x64") from None
    cfg = SimConfig(
        seed=args.seed,
        minutes=args.minutes,
        drives=args.drives,
        gps_hz=args.gps_hz,
        frames=not args.no_frames,
        image_width=w,
        image_height=h,
        truth_features=not args.no_truth_features,
        vary_sensors=args.vary,
        progress=not args.quiet,
    )
    out = simulate(args.out, cfg)
    print(f"mapfeat simulate: wrote {out} ({cfg.drives} drives x {cfg.minutes:g} min)")
    return 0
