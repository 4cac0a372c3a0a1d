"""Integrity checks of the store: every partition's bytes, lineage and frame images.

:func:`verify_store` is ``mapfeat verify``: it reads every partition of every table and
reports what is **damaged** (a truncated file, a data page failing its CRC-32, bytes that
differ from the content hash in the sidecar manifest, a row count differing from the
manifest) and what is **stale** (a derived partition whose recorded input partition is
gone, damaged or was rewritten since). Damaged partitions are quarantined: recorded in the
``errors`` table under stage ``quarantine_<table>``, which the views leave out, until a
job writes them again.

:func:`check_frame_images` is what ingest runs on a drive's frames before writing them:
it parses each image's header (Pillow) and rejects a decompression bomb or an image far
larger than a camera frame, a file that is not a complete PNG/JPEG, or a truncated one.
"""

from __future__ import annotations

import dataclasses
import io
import sys

import pyarrow as pa
import pyarrow.parquet as pq

from mapfeat.errors import DriveLogError, StoreError
from mapfeat.store.layout import DATA_FILE, table_dir
from mapfeat.store.schemas import TABLES
from mapfeat.store.store import QUARANTINE_PREFIX, Store

__all__ = [
    "Finding",
    "FrameLimits",
    "verify_store",
    "check_frame_images",
    "DERIVED_TABLES",
]

#: Tables computed from other partitions (their manifests record them as ``inputs``).
DERIVED_TABLES: tuple[str, ...] = ("matched", "route", "features")


@dataclasses.dataclass(frozen=True)
class Finding:
    """One problem :func:`verify_store` found.

    Parameters
    ----------
    table
        Table of the partition (``errors`` for an error record).
    drive_id
        The drive (``stage=<s>/drive_id=<id>`` for an error record).
    kind
        ``"damaged"`` (the bytes are wrong: quarantined) or ``"stale"`` (a derived
        partition whose inputs are gone or changed: the job that writes it rebuilds it).
    reason
        One-line cause.
    """

    table: str
    drive_id: str
    kind: str
    reason: str

    def __str__(self) -> str:
        return f"{self.kind}: {self.table}/drive_id={self.drive_id}: {self.reason}"


def _error_records(store: Store) -> list[str]:
    """``stage=<s>/drive_id=<id>`` of every error record of a local store."""
    if store.remote is not None:
        return []
    root = table_dir(store.root, "errors")
    return sorted(
        f"{p.parent.parent.name}/{p.parent.name}"
        for p in root.glob(f"stage=*/drive_id=*/{DATA_FILE}")
    )


def verify_store(
    store: Store | str,
    *,
    deep: bool = True,
    quarantine: bool = True,
    progress: bool = False,
) -> tuple[int, list[Finding]]:
    """Check every partition of the store.

    Parameters
    ----------
    store
        The store (or its root).
    deep
        Decode every page against its checksum; ``False`` only compares each file's
        SHA-256 with its sidecar (partitions without a recorded hash are decoded anyway).
    quarantine
        Record damaged partitions in ``errors`` (stage ``quarantine_<table>``) and lift
        the quarantine of partitions that are whole again.
    progress
        Show a progress bar on stderr.

    Returns
    -------
    tuple
        Number of partitions checked, and the findings (damaged first, then stale).
    """
    from tqdm import tqdm

    st = store if isinstance(store, Store) else Store(store)
    held = st.quarantined()
    todo = [(t, d) for t in TABLES if t != "errors" for d in st.drive_ids(t)]
    damaged: list[Finding] = []
    stale: list[Finding] = []
    bad: set[tuple[str, str]] = set()
    bar = tqdm(todo, desc="verify", unit="part", file=sys.stderr, disable=not progress)
    for table, drive in bar:
        problem = st.check(table, drive, deep=deep)
        try:
            if problem is not None and quarantine:
                st.quarantine(table, drive, problem)
            elif quarantine and (table, drive) in held:
                st.clear_error(QUARANTINE_PREFIX + table, drive)
        except (StoreError, OSError) as exc:  # a read-only store: report all the same
            problem = f"{problem} (not quarantined: {exc})" if problem else None
        if problem is not None:
            bad.add((table, drive))
            damaged.append(Finding(table, drive, "damaged", problem))
    for table, drive in todo:
        if table in DERIVED_TABLES and (table, drive) not in bad:
            gone = st.stale_inputs(table, drive)
            if gone:
                why = "computed from inputs since " + ", ".join(gone)
                stale.append(Finding(table, drive, "stale", why))
    records = _error_records(st)
    for rec in records:
        try:
            pq.read_table(table_dir(st.root, "errors") / rec / DATA_FILE)
        except (OSError, pa.ArrowException) as exc:
            damaged.append(Finding("errors", rec, "damaged", str(exc).splitlines()[0]))
    return len(todo) + len(records), damaged + stale


# ------------------------------------------------------------------------ frame images


@dataclasses.dataclass(frozen=True)
class FrameLimits:
    """Largest camera frame ingest accepts.

    Parameters
    ----------
    max_pixels
        Width × height. The default (4096², 16.8 Mpx) takes 4K UHD frames (8.3 Mpx) and
        rejects decompression bombs long before they exhaust memory (a 20000² PNG is
        400 Mpx, 1.2 GB decoded as RGB, in a few hundred kB of file).
    max_side
        Longest side in pixels.
    """

    max_pixels: int = 4096 * 4096
    max_side: int = 8192


_PNG = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"


def _image_problem(blob: bytes, limits: FrameLimits) -> str | None:
    """Why one frame's bytes are not a usable image (header, size, completeness)."""
    import warnings

    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(blob)) as im:  # parses the header only
                w, h = im.size
                fmt = im.format
                if w <= 0 or h <= 0 or w * h > limits.max_pixels or max(w, h) > limits.max_side:
                    return (
                        f"{w}x{h} {fmt} image: larger than a camera frame "
                        f"(at most {limits.max_pixels} pixels, {limits.max_side} a side)"
                    )
                if fmt == "PNG":
                    im.verify()  # every chunk's CRC, and the chunks up to IEND
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        return f"decompression bomb: {str(exc).splitlines()[0]}"
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        text = str(exc).strip().splitlines()
        return f"unreadable image: {text[0] if text else type(exc).__name__}"
    if fmt == "PNG" and not blob.rstrip(b"\0").endswith(_PNG_END):
        return "truncated PNG (no IEND chunk)"
    if fmt == "JPEG" and not blob.rstrip(b"\0").endswith(b"\xff\xd9"):
        return "truncated JPEG (no end-of-image marker)"
    return None


def check_frame_images(df, where: str, limits: FrameLimits = FrameLimits()) -> None:  # noqa: B008
    """Raise :class:`DriveLogError` at the first frame whose image is unusable.

    Parameters
    ----------
    df
        Frames as read by :func:`mapfeat.io.read_frames` (``ts``, ``image`` bytes or
        NULL, optional ``path``).
    where
        What the message names first (``"drive 0042: frames"``).
    limits
        Largest frame accepted.

    Raises
    ------
    DriveLogError
        ``"<where>: row <i> (<path or ts>): <cause>"``.
    """
    images = df["image"].tolist() if "image" in df.columns else []
    paths = df["path"].tolist() if "path" in df.columns else [None] * len(images)
    for i, blob in enumerate(images):
        if blob is None or (isinstance(blob, float) and blob != blob):
            continue  # no bytes (a frame referenced by path only)
        problem = _image_problem(bytes(blob), limits)
        if problem is not None:
            name = paths[i] if isinstance(paths[i], str) else f"ts {df['ts'].iloc[i]}"
            raise DriveLogError(f"{where}: row {i} ({name}): {problem}")
