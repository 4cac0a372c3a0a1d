"""Build a directed road graph from an OpenStreetMap file with pyosmium.

One pass over the file (node locations kept in memory) collects the drivable ways and the
tagged nodes; the rest is numpy: ways are cut where they leave a clipped extract, split
at junctions (nodes used by two or more ways, or twice by one way) and at tagged nodes,
and turned into directed edges by the oneway rules. See ``docs/graph.md``.
"""

from __future__ import annotations

import bz2
import datetime as _dt
import gzip
import math
import os
import re
import sys
from pathlib import Path

import numpy as np

from mapfeat.errors import EmptyGraphError, OSMFileError
from mapfeat.graph.config import GraphConfig
from mapfeat.graph.maxspeed import (
    GENERIC_ZONE_KMH,
    NATIONAL_DEFAULTS_KMH,
    WALK_KMH,
    parse_maxspeed,
)
from mapfeat.graph.roadgraph import RoadGraph, _drop_repeats, _geodesic_lengths, local_crs
from mapfeat.graph.topology import split_loops

__all__ = ["build_graph", "sniff_osm", "oneway_code", "node_flags"]

_HEAD_BYTES = 1 << 16
_TRUE = frozenset({"yes", "true", "1"})
_FALSE = frozenset({"no", "false", "0"})
_REVERSE = frozenset({"-1", "reverse"})
_ROUNDABOUT = frozenset({"roundabout", "circular"})

# node tag bits
_SIG, _CROSS, _GIVE, _STOP = 1, 2, 4, 8


def oneway_code(highway: str | None, oneway: str | None, junction: str | None) -> int:
    """Direction of travel of a way: 1 drawn direction only, −1 against it, 0 both.

    Parameters
    ----------
    highway, oneway, junction
        The way's tag values (None where absent).

    Returns
    -------
    int
        ``oneway=yes|true|1`` → 1; ``-1``/``reverse`` → −1; ``no|false|0`` → 0 (this
        overrides the implied value); otherwise implied 1 for ``highway=motorway`` and
        ``junction=roundabout|circular``, else 0 (``reversible``, ``alternating`` and
        unknown values count as absent).
    """
    v = (oneway or "").strip().lower()
    if v in _TRUE:
        return 1
    if v in _REVERSE:
        return -1
    if v in _FALSE:
        return 0
    if highway == "motorway" or (junction or "").strip().lower() in _ROUNDABOUT:
        return 1
    return 0


def node_flags(tags) -> int:
    """Bit set of a node's road-feature tags (1 signals, 2 crossing, 4 give-way, 8 stop).

    Parameters
    ----------
    tags
        Mapping-like with ``get`` (pyosmium ``TagList`` or dict).

    Returns
    -------
    int
        ``traffic_signals``: ``highway=traffic_signals`` or ``crossing=traffic_signals``;
        ``crossing``: ``highway=crossing`` or any ``crossing=*`` except ``no``;
        ``give_way``: ``highway=give_way``; ``stop``: ``highway=stop``.
    """
    hw = tags.get("highway")
    cr = tags.get("crossing")
    f = 0
    if hw == "traffic_signals" or cr == "traffic_signals":
        f |= _SIG
    if hw == "crossing" or (cr is not None and cr != "no"):
        f |= _CROSS
    if hw == "give_way":
        f |= _GIVE
    if hw == "stop":
        f |= _STOP
    return f


def sniff_osm(path: Path) -> str:
    """Check an OSM file before parsing it and return the pyosmium format string.

    Parameters
    ----------
    path
        ``.osm``, ``.osm.gz``, ``.osm.bz2`` or ``.osm.pbf`` (the content decides; the
        name only where the content is ambiguous).

    Returns
    -------
    str
        ``"pbf"``, ``"osm"``, ``"osm.gz"`` or ``"osm.bz2"``.

    Raises
    ------
    OSMFileError
        Missing, empty, unreadable, not OSM, or XML with a DOCTYPE or entity declaration
        (refused before any parsing: entity expansion is a denial-of-service vector).
    """
    if not path.exists():
        raise OSMFileError(f"{path}: no such file")
    if not path.is_file():
        raise OSMFileError(f"{path}: not a file")
    try:
        with open(path, "rb") as fh:
            raw = fh.read(_HEAD_BYTES)
    except OSError as exc:
        raise OSMFileError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if not raw:
        raise OSMFileError(f"{path}: empty file")
    if raw[:2] == b"\x1f\x8b":
        fmt, opener = "osm.gz", gzip.open
    elif raw[:3] == b"BZh":
        fmt, opener = "osm.bz2", bz2.open
    elif b"OSMHeader" in raw[:64]:
        return "pbf"
    else:
        fmt, opener = "osm", None
    if opener is not None:
        try:
            with opener(path, "rb") as fh:
                head = fh.read(_HEAD_BYTES)
        except (OSError, EOFError) as exc:
            raise OSMFileError(
                f"{path}: corrupt {fmt.split('.')[-1]} compression ({exc})"
            ) from None
    else:
        head = raw
    if b"OSMHeader" in head[:64]:
        raise OSMFileError(f"{path}: compressed PBF is not an OSM format; decompress it")
    text = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    if not text.startswith(b"<"):
        what = "PBF" if path.name.lower().endswith(".pbf") else "OSM XML"
        raise OSMFileError(f"{path}: not an {what} file")
    upper = head.upper()
    if b"<!DOCTYPE" in upper or b"<!ENTITY" in upper:
        raise OSMFileError(f"{path}: XML with a DOCTYPE or entity declaration is refused (unsafe)")
    # the first element after the declaration and comments must be <osm ...>
    body = re.sub(rb"<\?.*?\?>|<!--.*?-->", b"", text, flags=re.DOTALL).lstrip()
    if body.upper().startswith(b"<!DOCTYPE"):  # pushed past the head check by comments
        raise OSMFileError(f"{path}: XML with a DOCTYPE or entity declaration is refused (unsafe)")
    if body.startswith(b"<!--"):  # a comment longer than the head: no root element seen
        raise OSMFileError(
            f"{path}: no <osm> root element in the first {_HEAD_BYTES // 1024} KiB "
            "(comment too long?)"
        )
    m = re.match(rb"<([A-Za-z_][\w.:-]*)", body)
    if not m or m.group(1) != b"osm":
        root = m.group(1).decode(errors="replace") if m else "?"
        raise OSMFileError(f"{path}: XML is not OSM (root element <{root}>, expected <osm>)")
    return fmt


def _read(path: Path, fmt: str, config: GraphConfig):
    """One pyosmium pass: drivable ways (sorted by id) and tagged node flags."""
    import osmium
    from tqdm import tqdm

    kept = config.kept_highways()
    flags: dict[int, int] = {}
    ways: list[tuple] = []
    n_ways_seen = 0
    n_degenerate = 0
    size = path.stat().st_size
    bar = tqdm(
        desc=f"reading {path.name}",
        unit=" objects",
        unit_scale=True,
        file=sys.stderr,
        disable=not config.progress or size < 20_000_000,
        leave=False,
    )
    try:
        fp = (
            osmium.FileProcessor(osmium.io.File(str(path), fmt), osmium.osm.NODE | osmium.osm.WAY)
            .with_locations()
            .with_filter(osmium.filter.KeyFilter("highway", "crossing"))
        )
        count = 0
        for obj in fp:
            count += 1
            if count % 100_000 == 0:
                bar.update(100_000)
            if obj.is_node():
                f = node_flags(obj.tags)
                if f:
                    flags[obj.id] = f
                continue
            if not obj.is_way():
                continue
            tags = obj.tags
            hw = tags.get("highway")
            if hw is None:
                continue
            n_ways_seen += 1
            if hw not in kept or tags.get("area") == "yes":
                continue
            refs, lons, lats = [], [], []
            for n in obj.nodes:
                refs.append(n.ref)
                loc = n.location
                if loc.valid():
                    lons.append(loc.lon)
                    lats.append(loc.lat)
                else:
                    lons.append(math.nan)
                    lats.append(math.nan)
            if len(set(refs)) < 2:  # [n], [n, n]: no road to draw (seen in OSM data)
                n_degenerate += 1
                continue
            ways.append(
                (
                    obj.id,
                    hw,
                    oneway_code(hw, tags.get("oneway"), tags.get("junction")),
                    _way_maxspeed(tags, "forward"),
                    _way_maxspeed(tags, "backward"),
                    tags.get("name"),
                    refs,
                    lons,
                    lats,
                )
            )
    except OSMFileError:
        raise
    except (RuntimeError, OSError, ValueError, osmium.InvalidLocationError) as exc:
        if isinstance(exc, osmium.InvalidLocationError):
            raise OSMFileError(_bad_coordinate(path, fmt, exc)) from None
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise OSMFileError(
            f"{path}: not a readable OSM file (truncated or corrupt?): {msg}"
        ) from None
    finally:
        bar.close()
    ways.sort(key=lambda w: w[0])
    return ways, flags, n_ways_seen, n_degenerate


_COORD = re.compile(rb"<node\b[^>]*?\bid=[\"'](-?\d+)[\"'][^>]*>")
_LATLON = re.compile(rb"\b(lat|lon)=[\"']([^\"']*)[\"']")


def _bad_coordinate(path: Path, fmt: str, exc: Exception) -> str:
    """One-line message for a node whose lat/lon is not a number (osmium refuses the file).

    The XML is scanned again for the first such node, so the message can name it.
    """
    opener = {"osm.gz": gzip.open, "osm.bz2": bz2.open}.get(fmt, open)
    try:
        with opener(path, "rb") as fh:
            for line in fh:
                for m in _COORD.finditer(line):
                    for key, val in _LATLON.findall(m.group(0)):
                        try:
                            ok = math.isfinite(float(val))
                        except ValueError:
                            ok = False
                        if not ok:
                            return (
                                f"{path}: node {m.group(1).decode()}: bad coordinate "
                                f"{key.decode()}={val.decode(errors='replace')!r} (not a number "
                                "of degrees); fix or remove that node"
                            )
    except (OSError, EOFError):
        pass
    return f"{path}: a node has a bad coordinate ({exc}); fix or remove that node"


def _way_maxspeed(tags, direction: str) -> float:
    v = tags.get(f"maxspeed:{direction}") or tags.get("maxspeed")
    if v is None:  # implicit limit given only as zone/source (e.g. source:maxspeed=DE:urban)
        v = tags.get("zone:maxspeed") or tags.get("maxspeed:type") or tags.get("source:maxspeed")
        if v is not None and ":" not in v:
            v = None
    return parse_maxspeed(v)


def build_graph(path: str | os.PathLike, config: GraphConfig | None = None) -> RoadGraph:
    """Build the directed road graph of an OSM file.

    Parameters
    ----------
    path
        ``.osm``, ``.osm.gz``, ``.osm.bz2`` or ``.osm.pbf``.
    config
        Kept classes, speed defaults, progress bar.

    Returns
    -------
    RoadGraph
        The graph; ``graph.meta`` is the ``meta.json`` content (source, build time,
        projection, counts incl. clipped ways, defaults, version). Save it with
        ``graph.save(dir)``.

    Raises
    ------
    OSMFileError
        Missing, unreadable, truncated, unsafe or non-OSM file.
    EmptyGraphError
        No drivable road in the file.
    """
    import mapfeat

    config = config or GraphConfig()
    path = Path(path)
    fmt = sniff_osm(path)
    ways, flags, n_ways_seen, n_degenerate = _read(path, fmt, config)
    kept_desc = "motorway…living_street" + (", service" if config.service else "")
    if not ways:
        why = (
            f" ({n_degenerate} with fewer than two distinct nodes skipped)" if n_degenerate else ""
        )
        raise EmptyGraphError(f"{path}: no drivable road ({kept_desc}) in the file{why}")

    nper = np.fromiter((len(w[6]) for w in ways), dtype=np.int64, count=len(ways))
    ref = np.fromiter((r for w in ways for r in w[6]), dtype=np.int64, count=int(nper.sum()))
    lon = np.fromiter((x for w in ways for x in w[7]), dtype=np.float64, count=ref.size)
    lat = np.fromiter((x for w in ways for x in w[8]), dtype=np.float64, count=ref.size)
    wix = np.repeat(np.arange(len(ways)), nper)
    valid = ~np.isnan(lon)

    # ---- pieces: runs of present nodes inside one way (clipped extracts)
    new_run = np.ones(ref.size, dtype=bool)
    new_run[1:] = (wix[1:] != wix[:-1]) | (valid[1:] != valid[:-1])
    run = np.cumsum(new_run) - 1
    run_len = np.bincount(run)
    run_valid = valid[new_run]
    good_run = run_valid & (run_len >= 2)
    clipped_way = np.bincount(wix[~valid], minlength=len(ways)) > 0
    keep = good_run[run]
    # drop consecutive repeats of a node inside a piece
    rep = np.zeros(ref.size, dtype=bool)
    rep[1:] = (ref[1:] == ref[:-1]) & (run[1:] == run[:-1])
    keep &= ~rep
    ref, lon, lat, wix, run = ref[keep], lon[keep], lat[keep], wix[keep], run[keep]
    if ref.size == 0:
        raise EmptyGraphError(
            f"{path}: no drivable road ({kept_desc}) with its nodes in the extract"
        )
    p_start = np.ones(ref.size, dtype=bool)
    p_start[1:] = run[1:] != run[:-1]
    p_end = np.ones(ref.size, dtype=bool)
    p_end[:-1] = run[1:] != run[:-1]
    starts = np.flatnonzero(p_start)
    ends = np.flatnonzero(p_end)
    single = starts == ends  # a piece left with one node after dropping repeats
    if single.any():
        drop = np.zeros(ref.size, dtype=bool)
        drop[starts[single]] = True
        ref, lon, lat, wix, run = ref[~drop], lon[~drop], lat[~drop], wix[~drop], run[~drop]
        p_start, p_end = p_start[~drop], p_end[~drop]
        starts, ends = np.flatnonzero(p_start), np.flatnonzero(p_end)

    # ---- junctions: nodes used twice (by two ways or one way twice, closure excluded)
    uref, inv, cnt = np.unique(ref, return_inverse=True, return_counts=True)
    closed = ref[starts] == ref[ends]
    cnt = cnt - np.bincount(inv[starts[closed]], minlength=uref.size)
    split = (cnt[inv] >= 2) | p_start | p_end
    if config.split_at_tagged_nodes and flags:
        tagged_ids = np.fromiter(flags.keys(), dtype=np.int64, count=len(flags))
        split |= np.isin(ref, tagged_ids)

    # ---- segments between consecutive split nodes of a piece
    sp = np.flatnonzero(split)
    a, b = sp[:-1], sp[1:]
    same = (run[a] == run[b]) & ~p_end[a]
    a, b = a[same], b[same]
    m = a.size
    code = np.fromiter((w[2] for w in ways), dtype=np.int8, count=len(ways))[wix[a]]
    ms_f = np.fromiter((w[3] for w in ways), dtype=np.float64, count=len(ways))[wix[a]]
    ms_b = np.fromiter((w[4] for w in ways), dtype=np.float64, count=len(ways))[wix[a]]
    fwd = code >= 0
    bwd = code <= 0
    # edge order: by segment, forward before backward -> ids 0..E-1
    seg_of = np.concatenate([np.flatnonzero(fwd), np.flatnonzero(bwd)])
    is_b = np.concatenate([np.zeros(fwd.sum(), bool), np.ones(bwd.sum(), bool)])
    o = np.lexsort((is_b, seg_of))
    seg_of, is_b = seg_of[o], is_b[o]
    e = seg_of.size
    nverts = b[seg_of] - a[seg_of] + 1
    local = np.arange(nverts.sum(), dtype=np.int64) - np.repeat(np.cumsum(nverts) - nverts, nverts)
    vsrc = np.where(
        np.repeat(is_b, nverts),
        np.repeat(b[seg_of], nverts) - local,
        np.repeat(a[seg_of], nverts) + local,
    )
    coords = np.column_stack([lon[vsrc], lat[vsrc]])
    offsets = np.zeros(e + 1, dtype=np.int64)
    np.cumsum(nverts, out=offsets[1:])
    u_ref = np.where(is_b, ref[b[seg_of]], ref[a[seg_of]])
    v_ref = np.where(is_b, ref[a[seg_of]], ref[b[seg_of]])
    rev = np.full(e, -1, dtype=np.int64)
    both = np.flatnonzero(code[seg_of] == 0)
    # in a two-way segment the forward edge is directly followed by its backward twin
    fw = both[~is_b[both]]
    rev[fw] = fw + 1
    rev[fw + 1] = fw
    seg_of, is_b, u_ref, v_ref, coords, offsets, rev, loops = _split_loops(
        seg_of, is_b, u_ref, v_ref, coords, offsets, rev, ref[vsrc]
    )
    e = seg_of.size
    way_pos = wix[a[seg_of]]
    way_id = np.fromiter((w[0] for w in ways), dtype=np.int64, count=len(ways))[way_pos]
    highway = np.array([w[1] for w in ways], dtype=object)[way_pos]
    names = np.array([w[5] for w in ways], dtype=object)[way_pos]
    maxspeed = np.where(is_b, ms_b[seg_of], ms_f[seg_of])
    oneway = code[seg_of] != 0

    # ---- nodes: the edge endpoints
    node_id, first = np.unique(np.concatenate([u_ref, v_ref]), return_index=True)
    ends_ll = np.concatenate([coords[offsets[:-1]], coords[offsets[1:] - 1]])
    node_lonlat = ends_ll[first]
    nflags = np.array([flags.get(int(i), 0) for i in node_id], dtype=np.int64)
    tags = {
        "traffic_signals": (nflags & _SIG) > 0,
        "crossing": (nflags & _CROSS) > 0,
        "give_way": (nflags & _GIVE) > 0,
        "stop": (nflags & _STOP) > 0,
    }
    lo = node_lonlat.min(axis=0)
    hi = node_lonlat.max(axis=0)
    crs = local_crs((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2)
    coords, offsets = _drop_repeats(coords, offsets)
    length = _geodesic_lengths(coords, offsets)
    defaults = config.speed_defaults()
    dflt = np.array([defaults.get(h, config.fallback_speed_kmh) for h in highway], dtype=np.float64)
    limit = np.where(np.isinf(maxspeed), config.no_limit_kmh, maxspeed)
    limit = np.where(np.isnan(limit), dflt, limit)

    meta = {
        "source": {
            "path": str(path.resolve()),
            "format": fmt,
            "bytes": path.stat().st_size,
            "kind": "osm",
        },
        "built_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "mapfeat_version": mapfeat.__version__,
        "config": {"service": config.service, "highways": sorted(config.kept_highways())},
        "counts": {
            "osm_highway_ways": int(n_ways_seen),
            "ways_kept": int(len(ways)),
            "clipped_ways": int(clipped_way.sum()),
            "missing_node_refs": int((~valid).sum()),
            "clipped_parts_dropped": int((~good_run & run_valid).sum()),
            "osm_segments": int(m),
            "degenerate_ways_skipped": int(n_degenerate),
            **loops,
        },
        "defaults": _defaults_meta(config),
    }
    return RoadGraph._assemble(
        node_id=node_id,
        node_lonlat=node_lonlat,
        tags=tags,
        edge_id=np.arange(e, dtype=np.int64),
        edge_u=np.searchsorted(node_id, u_ref).astype(np.int32),
        edge_v=np.searchsorted(node_id, v_ref).astype(np.int32),
        length=length,
        highway=highway,
        oneway=oneway,
        maxspeed=maxspeed,
        speed_limit=limit,
        way=way_id,
        name=names,
        rev=rev,
        coords=coords,
        offsets=offsets,
        crs=crs,
        meta=meta,
    )


def _split_loops(seg_of, is_b, u_ref, v_ref, coords, offsets, rev, vertex_ids):
    """Cut loops and parallel roads (``mapfeat.graph.topology``), keeping the id order.

    The pieces count as positions along their way: edges stay ordered by (way,
    position along the way, forward before backward).
    """
    s = split_loops(u_ref, v_ref, coords, offsets, rev, vertex_ids=vertex_ids, used_ids=vertex_ids)
    counts = {
        "loops_split": s.loops,
        "parallel_roads_split": s.parallel,
        "vertices_added": s.vertices_added,
    }
    if s.src.size == seg_of.size:
        return seg_of, is_b, u_ref, v_ref, coords, offsets, rev, counts
    seg, isb = seg_of[s.src], is_b[s.src]
    # a backward edge's pieces run against the drawn direction
    pos = np.where(isb, s.n_pieces - 1 - s.piece, s.piece)
    perm = np.lexsort((isb, pos, seg))
    inv = np.empty_like(perm)
    inv[perm] = np.arange(perm.size)
    cnt = np.diff(s.offsets)[perm]
    off = np.zeros(perm.size + 1, dtype=np.int64)
    np.cumsum(cnt, out=off[1:])
    loc = np.arange(off[-1], dtype=np.int64) - np.repeat(off[:-1], cnt)
    xy = s.coords[np.repeat(s.offsets[:-1][perm], cnt) + loc]
    r = s.rev[perm]
    r = np.where(r >= 0, inv[np.maximum(r, 0)], -1)
    return seg[perm], isb[perm], s.u[perm], s.v[perm], xy, off, r, counts


def _defaults_meta(config: GraphConfig) -> dict:
    """The speed-limit defaults written to meta.json (documented in docs/graph.md)."""

    def clean(d: dict) -> dict:
        return {k: (None if math.isinf(v) else round(float(v), 3)) for k, v in d.items()}

    return {
        "speed_limit_kmh_by_highway": {k: float(v) for k, v in config.default_speeds},
        "speed_limit_kmh_fallback": config.fallback_speed_kmh,
        "speed_limit_kmh_for_maxspeed_none": config.no_limit_kmh,
        "maxspeed_walk_kmh": WALK_KMH,
        "maxspeed_national_kmh": {cc: clean(t) for cc, t in NATIONAL_DEFAULTS_KMH.items()},
        "maxspeed_unknown_country_kmh": clean(GENERIC_ZONE_KMH),
        "note": "maxspeed_national_kmh: null means no limit (maxspeed_kmh = inf)",
    }
