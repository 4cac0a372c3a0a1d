"""Safe drive ids from names that the store refuses (a comma2k19 route id, a path)."""

from __future__ import annotations

import re

__all__ = ["safe_drive_id"]

_BAD = re.compile(r"[^A-Za-z0-9._-]+")


def safe_drive_id(name: str) -> str:
    """A drive id that the store accepts, made from ``name``.

    Every run of characters other than letters, digits, ``.``, ``_`` and ``-`` becomes one
    ``_``, ``..`` becomes ``_``, leading characters other than a letter or digit are
    dropped, and the result is cut to 128 characters.

    Parameters
    ----------
    name
        Any folder or route name, e.g. ``"b0c9d2329ad1606b|2018-08-02--08-34-47--40"``.

    Returns
    -------
    str
        E.g. ``"b0c9d2329ad1606b_2018-08-02--08-34-47--40"``; ``"drive"`` when nothing usable
        is left.

    Examples
    --------
    >>> safe_drive_id("b0c9d2329ad1606b|2018-08-02--08-34-47/40")
    'b0c9d2329ad1606b_2018-08-02--08-34-47_40'
    """
    out = _BAD.sub("_", str(name))
    while ".." in out:
        out = out.replace("..", "_")
    out = re.sub(r"^[^A-Za-z0-9]+", "", out)[:128]
    return out or "drive"
