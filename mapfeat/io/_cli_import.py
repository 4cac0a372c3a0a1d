"""``mapfeat import FORMAT SRC --out DIR``: a real dataset into the ingest layout.

Formats: ``comma2k19`` (a segment folder), ``drive360`` (a Drive360 CSV), ``csv`` (any CSV
with a column map, units and a time zone). Each writes ``DIR/drives/<drive_id>/`` and
prints one line per choice it made (units, clock offsets, time zone); then
``mapfeat ingest --src DIR --store STORE`` follows.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["HELP", "add_arguments", "run"]

HELP = "turn a real dataset (comma2k19 segment, Drive360 CSV, any CSV) into the ingest layout"


def _size(text: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    try:
        size = (int(w), int(h))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not WIDTHxHEIGHT, e.g. 320x240") from None
    if not sep or min(size) < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not WIDTHxHEIGHT, e.g. 320x240")
    return size


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="source folder to write (DIR/drives/<id>/)")
    p.add_argument("--force", action="store_true", help="replace drive folders that exist")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="format", metavar="FORMAT", required=True)
    c = sub.add_parser(
        "comma2k19",
        help="one comma2k19 segment folder (processed_log/, global_pose/, video.hevc)",
        description="Import one comma2k19 segment: GNSS fixes (utc_timestamp in ms), CAN "
        "speed and steering (boot clock put on UTC from the GNSS pairs), frames from "
        "video.hevc (PyAV, the mapfeat[video] extra) or frame times only.",
    )
    c.add_argument(
        "segment",
        metavar="SEGMENT_DIR",
        help="a segment folder (Chunk_1/<route>/40), or a route folder: each numbered segment",
    )
    _common(c)
    c.add_argument(
        "--drive-id", default=None, help="drive id (default: <route>--<segment>, made safe)"
    )
    c.add_argument("--fps", type=float, default=10.0, help="frames kept per second (default 10)")
    c.add_argument("--no-video", action="store_true", help="frame times only, no decoding")
    c.add_argument("--image-size", type=_size, default=None, metavar="WxH", help="resize frames")
    c.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality 1..95 (default 90)")

    d = sub.add_parser(
        "drive360",
        help="a Drive360 CSV (one drive per chapter; here* features as a reference version)",
        description="Import a Drive360 CSV: one drive per chapter with GPS (HERE map-matched "
        "position), CAN, frame paths, and the here* map features as the reference feature "
        "version 'drive360' (features/drive360/ in the store after ingest).",
    )
    d.add_argument("csv", metavar="CSV")
    _common(d)
    d.add_argument("--images", default=None, help="folder the cameraFront paths are relative to")
    d.add_argument(
        "--start",
        default=None,
        help="time of each chapter's first row when the CSV has no ts column (ISO-8601 with zone)",
    )
    d.add_argument("--prefix", default="", help="put before each chapter to make its drive id")

    g = sub.add_parser(
        "csv",
        help="any CSV with a column map (--columns ts=Time,lat=Lat,...), --speed-unit, --tz",
        description="Import any CSV drive log. Fields: ts, lat, lon (required), speed, "
        "heading, accuracy, steering, drive. Epoch s/ms/us/ns are detected by magnitude; "
        "times without a UTC offset need --tz.",
    )
    g.add_argument("file", metavar="FILE")
    _common(g)
    g.add_argument(
        "--columns",
        required=True,
        help="FIELD=COLUMN,...: e.g. ts=Time,lat=Latitude,lon=Longitude,speed=Speed",
    )
    g.add_argument("--speed-unit", choices=("mph", "kmh", "mps"), default=None)
    g.add_argument(
        "--tz",
        default=None,
        metavar="ZONE",
        help="IANA zone of times without offset, e.g. Europe/Zurich",
    )
    g.add_argument("--drive-id", default=None, help="drive id (default: the file name, made safe)")
    g.add_argument("--sep", default=",", help="field separator (default ',')")


def _report(fmt: str, out: str, drives: dict, notes: list[str]) -> None:
    for note in notes:
        print(f"import {fmt}: {note}")
    for did, rows in drives.items():
        shown = ", ".join(f"{k} {v}" for k, v in rows.items())
        print(f"import {fmt}: drive {did!r}: {shown} rows")
    print(
        f"import {fmt}: {len(drives)} drive(s) written to {out}; next: mapfeat ingest --src {out} --store STORE"
    )


def run(args: argparse.Namespace) -> int:
    if args.format == "comma2k19":
        from mapfeat.errors import InputError
        from mapfeat.io.comma2k19 import Comma2k19Config, import_comma2k19, segment_dirs

        cfg = Comma2k19Config(
            fps=args.fps,
            video=not args.no_video,
            image_size=args.image_size,
            jpeg_quality=args.jpeg_quality,
        )
        segs = segment_dirs(args.segment)
        if args.drive_id and len(segs) > 1:
            raise InputError(
                f"--drive-id names one drive, but {args.segment} holds {len(segs)} segments"
            )
        drives, notes = {}, []
        for seg in segs:
            res = import_comma2k19(
                seg, args.out, drive_id=args.drive_id, config=cfg, force=args.force
            )
            drives[res["drive_id"]] = res["rows"]
            prefix = f"{seg.name}: " if len(segs) > 1 else ""
            notes += [prefix + n for n in res["notes"]]
        _report("comma2k19", args.out, drives, notes)
    elif args.format == "drive360":
        from mapfeat.io.drive360 import DEFAULT_START, import_drive360

        res = import_drive360(
            args.csv,
            args.out,
            images=args.images,
            start=args.start or DEFAULT_START,
            prefix=args.prefix,
            force=args.force,
        )
        _report("drive360", args.out, res["drives"], res["notes"])
    else:
        from mapfeat.io.csvimport import import_csv

        res = import_csv(
            args.file,
            args.out,
            columns=args.columns,
            speed_unit=args.speed_unit,
            tz=args.tz,
            drive_id=args.drive_id,
            sep=args.sep,
            force=args.force,
        )
        _report("csv", args.out, res["drives"], res["notes"])
    sys.stdout.flush()
    return 0
