"""Output folders that mapfeat may replace: only those it can prove it wrote.

Every command that writes a folder (``demo``, ``simulate``, ``graph``, ``train``,
``evaluate``) marks it with :data:`MARKER`, a small JSON file naming the command
(``kind``), a run id, and the entries (top-level names) the command wrote. A later
command replaces or clears a folder only when

- it does not exist, or is an empty folder, or
- it carries a marker of the same kind, and every entry in it is one the marker lists
  (or a ``NAME.tmp`` left by a write cut short).

Anything else is refused with a one-line :class:`~mapfeat.errors.OutputDirError`
before any work starts: a folder of the user's, a folder written by another command,
a folder to which the user added a file. The current folder, the home folder, the
file-system root and any folder above these are always refused, marker or not, as are
symbolic links.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
import uuid
from collections.abc import Iterable
from pathlib import Path

from mapfeat.errors import OutputDirError

__all__ = [
    "MARKER",
    "new_run_id",
    "read_marker",
    "check_output_dir",
    "write_marker",
    "claim_output_dir",
    "replace_output_dir",
    "release_output_dir",
]

#: File name of the marker inside every folder a command writes.
MARKER = ".mapfeat-output.json"
_TOOL = "mapfeat"


def new_run_id() -> str:
    """A fresh run id: UTC time and 12 random hex digits, e.g. ``20261218T234501Z-3f…``."""
    return f"{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}-{uuid.uuid4().hex[:12]}"


def read_marker(path: str | os.PathLike[str]) -> dict | None:
    """The marker of folder ``path``, or None when it has none or it is not ours.

    Parameters
    ----------
    path
        A folder.

    Returns
    -------
    dict or None
        ``{"tool", "kind", "run_id", "created", "entries"}``.
    """
    try:
        raw = json.loads((Path(path) / MARKER).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    ok = (
        isinstance(raw, dict)
        and raw.get("tool") == _TOOL
        and isinstance(raw.get("kind"), str)
        and isinstance(raw.get("run_id"), str)
        and isinstance(raw.get("entries"), list)
        and all(isinstance(e, str) for e in raw["entries"])
    )
    return raw if ok else None


def _protected(path: Path) -> str | None:
    """Why ``path`` may never be replaced (the cwd, home, root or above), or None."""
    real = path.resolve()
    if real == Path(real.anchor):
        return "is the file-system root"
    places = [("the current folder", Path.cwd().resolve())]
    try:
        places.append(("your home folder", Path.home().resolve()))
    except (RuntimeError, KeyError):  # no home folder known
        pass
    for what, place in places:
        if real == place:
            return f"is {what}"
        if real in place.parents:
            return f"holds {what}"
    return None


def _foreign(folder: Path, marker: dict) -> str | None:
    """The first entry of ``folder`` that ``marker`` does not list, or None."""
    listed = set(marker["entries"])
    for name in sorted(os.listdir(folder)):
        if name == MARKER or name in listed:
            continue
        if name.endswith(".tmp") and name[: -len(".tmp")] in listed:
            continue  # a write of ours cut short (temp name + rename)
        return name
    return None


def check_output_dir(path: str | os.PathLike[str], kind: str, *, what: str | None = None) -> Path:
    """Refuse, with a one-line error, unless a ``kind`` command may replace ``path``.

    Parameters
    ----------
    path
        The output folder a user named (``--out``).
    kind
        The command that writes it: ``"demo"``, ``"simulate"``, ``"graph"``,
        ``"train"``, ``"evaluate"``.
    what
        How messages name such a folder (default ``"mapfeat <kind> output"``).

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    OutputDirError
        ``path`` is protected, a symbolic link, not a folder, or a non-empty folder
        that this kind of command did not write (or that holds entries it did not write).
    """
    out = Path(path)
    what = what or f"mapfeat {kind} output"
    why = _protected(out)
    if why:
        raise OutputDirError(f"{out}: {why}; refusing to write there: choose a new --out folder")
    if out.is_symlink():
        raise OutputDirError(
            f"{out}: is a symbolic link; refusing to write there: choose another --out"
        )
    if not out.exists():
        existing = next(p for p in out.absolute().parents if p.exists())
        if not existing.is_dir():
            raise OutputDirError(f"{out}: cannot write there: {existing} is not a folder")
        return out
    if not out.is_dir():
        raise OutputDirError(f"{out}: exists and is not a folder; choose another --out")
    if not any(out.iterdir()):
        return out
    marker = read_marker(out)
    if marker is None:
        raise OutputDirError(
            f"{out}: folder is not empty and is not a {what} (no {MARKER}); refusing to "
            "overwrite: choose another --out or empty it yourself"
        )
    if marker["kind"] != kind:
        raise OutputDirError(
            f"{out}: holds a mapfeat {marker['kind']} output, not a {what}; refusing to "
            "overwrite: choose another --out"
        )
    extra = _foreign(out, marker)
    if extra is not None:
        raise OutputDirError(
            f"{out}: holds {extra!r}, which mapfeat {kind} did not write; refusing to "
            "overwrite: move it away or choose another --out"
        )
    return out


def write_marker(
    folder: str | os.PathLike[str],
    kind: str,
    *,
    entries: Iterable[str] | None = None,
    run_id: str | None = None,
) -> str:
    """Mark ``folder`` as written by a ``kind`` command (temp name + rename).

    Parameters
    ----------
    folder
        An existing folder.
    kind
        The command writing it.
    entries
        Top-level names the command writes there; default what ``folder`` holds now
        (for a folder built complete in a temporary place before it is renamed).
    run_id
        Default a fresh :func:`new_run_id`.

    Returns
    -------
    str
        The run id.
    """
    folder = Path(folder)
    run_id = run_id or new_run_id()
    names = sorted(set(entries) if entries is not None else set(os.listdir(folder)) - {MARKER})
    body = {
        "tool": _TOOL,
        "kind": kind,
        "run_id": run_id,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "entries": names,
    }
    tmp = folder / f"{MARKER}.{uuid.uuid4().hex}.tmp"
    tmp.write_text(json.dumps(body, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, folder / MARKER)
    return run_id


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def claim_output_dir(
    path: str | os.PathLike[str],
    kind: str,
    *,
    entries: Iterable[str],
    what: str | None = None,
) -> str:
    """Make ``path`` an empty output folder of a ``kind`` command and mark it.

    An earlier output of the same kind there is cleared (it is proven ours, see
    :func:`check_output_dir`); anything else is refused.

    Parameters
    ----------
    path
        The output folder.
    kind
        The command writing it.
    entries
        Top-level names the command will write there.
    what
        How messages name such a folder.

    Returns
    -------
    str
        The new run id (pass it to :func:`release_output_dir` to undo the claim).
    """
    out = check_output_dir(path, kind, what=what)
    try:
        if out.exists():
            for name in sorted(os.listdir(out)):
                if name != MARKER:  # last: a cut-short clear stays provably ours
                    _remove(out / name)
        out.mkdir(parents=True, exist_ok=True)
        return write_marker(out, kind, entries=entries)
    except OSError as exc:
        raise OutputDirError(f"{out}: cannot write there: {exc.strerror or exc}") from None


def replace_output_dir(
    tmp: str | os.PathLike[str],
    out: str | os.PathLike[str],
    kind: str,
    *,
    what: str | None = None,
) -> Path:
    """Move the finished folder ``tmp`` (beside ``out``) into place as ``out``.

    ``tmp`` is marked (:func:`write_marker`) unless it already is. An existing ``out``
    is checked again (:func:`check_output_dir`), moved aside, and removed only after
    ``tmp`` took its place.

    Parameters
    ----------
    tmp
        The complete new output, on the same file system as ``out``.
    out
        The output folder.
    kind
        The command writing it.
    what
        How messages name such a folder.

    Returns
    -------
    pathlib.Path
        ``out``.
    """
    tmp, out = Path(tmp), Path(out)
    marker = read_marker(tmp)
    if marker is None or marker["kind"] != kind:
        write_marker(tmp, kind)
    check_output_dir(out, kind, what=what)
    if not out.exists():
        os.rename(tmp, out)
        return out
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.absolute().parent))
    os.rename(out, old / out.name)
    os.rename(tmp, out)
    shutil.rmtree(old, ignore_errors=True)  # only what check_output_dir proved ours
    return out


def release_output_dir(
    path: str | os.PathLike[str], kind: str, run_id: str, *, remove_dir: bool
) -> None:
    """Undo :func:`claim_output_dir` after a failed run: remove what run ``run_id`` wrote.

    Nothing happens unless ``path`` still carries that run's marker and only entries
    it lists.

    Parameters
    ----------
    path
        The output folder.
    kind
        The command that claimed it.
    run_id
        The id :func:`claim_output_dir` returned.
    remove_dir
        Also remove the (then empty) folder itself: true when the run created it.
    """
    out = Path(path)
    marker = read_marker(out) if out.is_dir() and not out.is_symlink() else None
    if marker is None or marker["kind"] != kind or marker["run_id"] != run_id:
        return
    if _foreign(out, marker) is not None:
        return
    for name in sorted(os.listdir(out)):
        if name != MARKER:
            _remove(out / name)
    (out / MARKER).unlink(missing_ok=True)
    if remove_dir:
        try:
            out.rmdir()
        except OSError:
            pass
