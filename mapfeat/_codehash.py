"""Code versions of the pipeline's stages: a hash of the source of the modules each runs.

A stage's result is current when its inputs, its config and its code are what they were.
The code part is :func:`stage_code`: starting from the stage's entry modules, every
``mapfeat`` module they import (at module level or inside functions, transitively) is
read from the installed files and hashed. So the rule is the same in a git checkout, an
editable install, a wheel and a tree with uncommitted edits, and an edit elsewhere (docs,
another stage, the CLI) changes nothing.

What is hashed is the module's syntax tree without docstrings, so a comment, a docstring
or reformatting does not invalidate results; any change to the code does.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.util
from pathlib import Path

__all__ = ["STAGE_ENTRIES", "stage_code", "stage_modules", "module_hash"]

#: The modules that compute each stage's results. I/O plumbing shared by every stage
#: (the store, the CLI, the engines) is left out: it moves data, it does not compute it,
#: and the store checks what it reads against its content hashes.
STAGE_ENTRIES: dict[str, tuple[str, ...]] = {
    "ingest": ("mapfeat.store.ingest", "mapfeat.io"),
    "match": ("mapfeat.match.store_job",),
    "extract": ("mapfeat.extract.store_job",),
}
_EXCLUDED_PREFIXES = (
    "mapfeat.store.store",
    "mapfeat.store._remote",
    "mapfeat.store.layout",
    "mapfeat.store.views",
    "mapfeat.store._cli",
    "mapfeat.cli",
    "mapfeat._ray",
    "mapfeat.engine",
    "mapfeat._batchcli",
    "mapfeat._codehash",
)
# The store package's __init__ re-exports its I/O; its schemas and ingest are still hashed
# where a stage imports them by name.
_EXCLUDED_EXACT = frozenset({"mapfeat.store"})


def _source_path(module: str) -> Path | None:
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.origin or not spec.origin.endswith(".py"):
        return None
    return Path(spec.origin)


def _imports(module: str, tree: ast.AST, is_package: bool) -> set[str]:
    """``mapfeat`` modules named by the import statements anywhere in ``tree``."""
    package = module if is_package else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parent = ".".join(parts[: len(parts) - node.level + 1])
                base = f"{parent}.{base}" if base else parent
            found.add(base)
            # ``from pkg import mod`` may name a submodule.
            found.update(f"{base}.{a.name}" for a in node.names)
    return {m for m in found if m == "mapfeat" or m.startswith("mapfeat.")}


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                if isinstance(body[0].value.value, str):
                    node.body = body[1:] or [ast.Pass()]
    return tree


@functools.cache
def _parsed(path: Path, mtime_ns: int) -> tuple[str, ast.AST]:
    tree = _strip_docstrings(ast.parse(path.read_bytes(), filename=str(path)))
    return hashlib.sha256(ast.dump(tree).encode()).hexdigest(), tree


def module_hash(module: str) -> str | None:
    """Hash of one module's code (docstrings, comments and layout excluded).

    Parameters
    ----------
    module
        Dotted module name.

    Returns
    -------
    str or None
        Hex sha256, or None where the module has no Python source file.
    """
    path = _source_path(module)
    if path is None:
        return None
    return _parsed(path, path.stat().st_mtime_ns)[0]


def stage_modules(stage: str) -> list[str]:
    """The ``mapfeat`` modules a stage runs, sorted.

    Parameters
    ----------
    stage
        A key of :data:`STAGE_ENTRIES`.

    Returns
    -------
    list of str
        Dotted module names, the entries and everything they import from ``mapfeat``.
    """
    todo = list(STAGE_ENTRIES[stage])
    seen: set[str] = set()
    while todo:
        mod = todo.pop()
        if mod in seen or mod in _EXCLUDED_EXACT or mod.startswith(_EXCLUDED_PREFIXES):
            continue
        path = _source_path(mod)
        if path is None:
            continue
        seen.add(mod)
        tree = _parsed(path, path.stat().st_mtime_ns)[1]
        todo.extend(_imports(mod, tree, path.name == "__init__.py"))
    return sorted(seen)


def stage_code(stage: str) -> str:
    """The code version of a stage: one hash over the code of every module it runs.

    Parameters
    ----------
    stage
        ``"ingest"``, ``"match"`` or ``"extract"``.

    Returns
    -------
    str
        ``"<stage>-<first 16 hex digits>"``.
    """
    h = hashlib.sha256()
    for mod in stage_modules(stage):
        h.update(f"{mod}:{module_hash(mod)}\n".encode())
    return f"{stage}-{h.hexdigest()[:16]}"
