"""The user documentation is self-contained and its links resolve.

Users get the repository, nothing beside it: no development notes, no issue tracker, no
product brief. So no file under ``docs/`` or ``mapfeat/``, nor ``README.md`` or
``CHANGELOG.md``, may point at the development checkout's neighbour folder (``../shared``),
at its brief or reference sheet (``SPEC``, ``SPEC §N``, ``REFERENCES.md``, ``REFERENCES §N``),
or at an issue (``issue 12``, ``issues 3``, ``issue-13``, ``#12``), nor at the development
checkout's real data (``shared/data``, "the shared data"). Nothing is allow-listed:
a hit is a failure that names the file, the line and the text.

Every relative link and image in ``README.md`` and ``docs/**/*.md`` must name an existing
file inside the repository, and an ``#anchor`` must name a heading of its target page.
The README must open with the two commands CI runs, byte for byte, and fit on two
screens; the demo's size must read the same in the README and ``docs/evaluate.md`` as in
``mapfeat/demo.py`` and the trainer's ``DEMO_OVERRIDES``.
"""

from __future__ import annotations

import re
import unicodedata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# The two lines CI copies from the README: keep them byte-identical.
README_COMMANDS = (
    "bash scripts/setup.sh && .venv/bin/mapfeat demo          "
    "# set up, then run the whole flow on a simulated town",
    "bash scripts/setup.sh && bash scripts/test.sh            "
    "# set up, then lint (ruff) and run the test suite",
)
README_MAX_LINES = 100

FORBIDDEN = (
    ("a path into the development checkout's neighbour folder", re.compile(r"\.\./shared")),
    ("the development checkout's real data", re.compile(r"\bshared/data\b|\bshared data\b")),
    ("a reference to the product brief", re.compile(r"\bSPEC\b")),
    ("a reference to the reference sheet", re.compile(r"\bREFERENCES(\.md\b|\s*§)")),
    ("an issue reference", re.compile(r"\bissues?\s*[#-]?\s*\d+", re.IGNORECASE)),
    # `#12`, but not an HTML entity (&#12;), a colour ("#333", #1f77b4, CSS `color: #555`),
    # `##1` or a URL part
    ("an issue reference", re.compile(r"(?<![\w&#/\"':])(?<!: )#\d{1,5}\b")),
)
# A CSS value such as `border:1px solid #000` is a colour: the text before the `#`, on a
# line with CSS punctuation, ends inside a `property: value` declaration.
_CSS_VALUE = re.compile(r"[a-z-]+\s*:[^;{}]*$")


def _is_css_colour(line: str, start: int) -> bool:
    return ("{" in line or ";" in line) and _CSS_VALUE.search(line[:start]) is not None


def _scanned_files() -> list[Path]:
    files = [ROOT / "README.md", ROOT / "CHANGELOG.md"]
    for folder in ("docs", "mapfeat"):
        for path in sorted((ROOT / folder).rglob("*")):
            if path.is_file() and "__pycache__" not in path.parts:
                files.append(path)
    return [f for f in files if f.is_file()]


def _text(path: Path) -> str | None:
    """The file as UTF-8 text, or None for a binary file (an image)."""
    data = path.read_bytes()
    if b"\0" in data[:8192]:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def _forbidden_hits(text: str, name: str) -> list[str]:
    hits = []
    for lineno, line in enumerate(text.splitlines(), 1):
        for what, pattern in FORBIDDEN:
            for m in pattern.finditer(line):
                if m.group(0).startswith("#") and _is_css_colour(line, m.start()):
                    continue
                hits.append(f"{name}:{lineno}: {what}: {m.group(0)!r} in {line.strip()[:120]!r}")
    return hits


def test_the_scan_catches_each_kind_of_reference():
    bad = (
        "see ../shared/data\n"
        "the columns of SPEC §5\n"
        "per SPEC\n"
        "REFERENCES §7 and REFERENCES.md\n"
        "fixed in issue 10\n"
        "Issues 3 and 4\n"
        "GraphHopper issue-13\n"
        "(#12)\n"
        "see #7.\n"
        "as the shared data README says\n"
        "done; fixed in #12 {for good}\n"
    )
    hits = _forbidden_hits(bad, "x.md")
    lines = [int(h.split(":")[1]) for h in hits]
    assert lines == [1, 1, 2, 3, 4, 4, 5, 6, 7, 8, 9, 10, 11]
    good = (
        'colour "#1f77b4", "#333", &#123;, ## 2. Heading, # 3 s of drive\n'
        "h1{color:#222} .meta{color: #555} .dot{box-shadow:0 0 3px #000;border:2px solid #111}\n"
        "tissue 3, the spec of a format, the issues of real data\n"
        "[anchor](#stores-at-a-uri)\n"
    )
    assert _forbidden_hits(good, "y.md") == []


def test_no_file_refers_to_the_checkout_spec_or_issues():
    files = _scanned_files()
    assert any(f.suffix == ".py" for f in files) and any(f.suffix == ".md" for f in files)
    hits = []
    for path in files:
        text = _text(path)
        if text is not None:
            hits += _forbidden_hits(text, str(path.relative_to(ROOT)))
    assert not hits, "references users cannot follow:\n" + "\n".join(hits)


# --- links -----------------------------------------------------------------------------

_FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.MULTILINE | re.DOTALL)
_CODE_SPAN = re.compile(r"(`+)(?:(?!\1).)+?\1", re.DOTALL)
_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_REF_DEF = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+\"[^\"]*\")?\s*$", re.MULTILINE)
_HTML_SRC = re.compile(r"<(?:img|a)\b[^>]*?\b(?:src|href)\s*=\s*\"([^\"]+)\"", re.IGNORECASE)
_HEADING = re.compile(r"^\s{0,3}#{1,6}\s+(.*?)\s*#*\s*$", re.MULTILINE)


def _strip_code(text: str) -> str:
    return _CODE_SPAN.sub("", _FENCE.sub("", text))


def link_targets(text: str) -> list[str]:
    """Link and image targets of a Markdown text, outside code."""
    prose = _strip_code(text)
    return _LINK.findall(prose) + _REF_DEF.findall(prose) + _HTML_SRC.findall(prose)


def _slug_char(c: str) -> bool:
    """A letter, mark, digit or connector (``_``): what GitHub keeps of a heading."""
    cat = unicodedata.category(c)
    return cat[0] in "LMN" or cat == "Pc"


def heading_anchors(text: str) -> set[str]:
    """The anchors GitHub gives the headings of a page (duplicates get -1, -2, ...)."""
    anchors: set[str] = set()
    seen: dict[str, int] = {}
    for title in _HEADING.findall(_FENCE.sub("", text)):
        title = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", title)  # a link's text only
        slug = "".join(c for c in title.strip().lower() if c in " -" or _slug_char(c)).replace(
            " ", "-"
        )
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        anchors.add(slug if n == 0 else f"{slug}-{n}")
    return anchors


def test_link_parsing():
    text = (
        '[a](docs/a.md) ![img](img/x.png "title") [b](#sec) [c](https://x.org/y)\n'
        "`[not](a link.md)`\n"
        "```\n[neither](x.md)\n```\n"
        "[ref]: notes/r.md\n"
        '<img src="docs/img/view.png" width="400">\n'
    )
    assert link_targets(text) == [
        "docs/a.md",
        "img/x.png",
        "#sec",
        "https://x.org/y",
        "notes/r.md",
        "docs/img/view.png",
    ]
    assert heading_anchors("# Stores at a URI (`file://`, `s3://`)\n## A\n## A\n") == {
        "stores-at-a-uri-file-s3",
        "a",
        "a-1",
    }


def _markdown_pages() -> list[Path]:
    return [ROOT / "README.md"] + sorted((ROOT / "docs").rglob("*.md"))


@pytest.mark.parametrize("page", _markdown_pages(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page: Path):
    text = page.read_text("utf-8")
    broken = []
    for target in link_targets(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.IGNORECASE):  # https:, mailto:
            continue
        path_part, _, anchor = target.partition("#")
        dest = (page.parent / path_part).resolve() if path_part else page
        if not dest.exists():
            broken.append(f"{target}: no such file")
            continue
        if ROOT not in dest.parents and dest != ROOT:
            broken.append(f"{target}: outside the repository")
            continue
        if (
            anchor
            and dest.suffix == ".md"
            and anchor not in heading_anchors(dest.read_text("utf-8"))
        ):
            broken.append(f"{target}: no heading #{anchor} in {dest.relative_to(ROOT)}")
    assert not broken, f"{page.relative_to(ROOT)}: broken links:\n" + "\n".join(broken)


# --- the README --------------------------------------------------------------------------


def test_readme_opens_with_the_two_commands_and_fits_on_two_screens():
    lines = (ROOT / "README.md").read_text("utf-8").splitlines()
    assert lines[0].startswith("# ") and lines[1] == ""
    assert lines[2:6] == ["```bash", *README_COMMANDS, "```"]
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines"


def test_readme_has_no_run_history():
    text = (ROOT / "README.md").read_text("utf-8")
    dates = re.findall(r"\b20\d\d-[01]\d-[0-3]\d\b", text)
    hashes = [
        h
        for h in re.findall(r"\b[0-9a-f]{7,40}\b", text)
        if re.search(r"\d", h) and re.search(r"[a-f]", h)
    ]
    assert not dates and not hashes, f"README.md carries run history: {dates + hashes}"


def _demo_size_phrases() -> list[str]:
    """How the docs must state the demo's size, computed from the code."""
    from mapfeat.demo import DEMO_SIZE
    from mapfeat.train.config import DEMO_OVERRIDES

    train = {**DEMO_OVERRIDES, **dict(DEMO_SIZE.train_overrides)}
    total = DEMO_SIZE.drives * DEMO_SIZE.minutes
    return [
        f"{DEMO_SIZE.drives} drives × {DEMO_SIZE.minutes:g} min",
        f"{total:g} simulated minutes",
        f"{train['trainer.max_steps_per_epoch']} steps",
        "lr " + f"{train['trainer.lr']:.0e}".replace("e-0", "e-"),  # lr 1e-3
    ]


@pytest.mark.parametrize("doc", ["README.md", "docs/evaluate.md"])
def test_demo_size_is_described_as_the_code_sets_it(doc: str):
    text = (ROOT / doc).read_text("utf-8")
    missing = [p for p in _demo_size_phrases() if p not in text]
    assert not missing, f"{doc} does not state the demo's size as the code sets it: {missing}"


def test_the_other_pages_point_to_the_demo_size_instead_of_restating_it():
    text = (ROOT / "docs" / "train.md").read_text("utf-8")
    assert "evaluate.md#the-demo" in text
    assert not re.search(r"\b150 steps\b", text), "train.md restates an old demo size"
