"""Relative Markdown links in README.md, docs/ and benchmarks/ point at files that exist.

Checks ``[text](target)`` and ``![alt](target)`` links (and ``[text]: target`` reference
definitions) outside fenced code blocks and inline code; URLs (``scheme:``) and pure
anchors (``#...``) are skipped, and a ``#anchor`` after a path is dropped before the path
is checked. Fast: reads the Markdown files only.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PAGES = sorted({REPO / "README.md",
                *(REPO / "docs").rglob("*.md"),
                *(REPO / "benchmarks").rglob("*.md")})
FENCE = re.compile(r"^(```|~~~)")
INLINE_CODE = re.compile(r"`[^`]*`")
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
REFDEF = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s|$)")
SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")


def relative_links(text: str) -> list[tuple[int, str]]:
    """(line number, target) of every relative link outside code."""
    out, fenced = [], False
    for no, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line.lstrip()):
            fenced = not fenced
            continue
        if fenced:
            continue
        line = INLINE_CODE.sub("", line)
        targets = LINK.findall(line)
        m = REFDEF.match(line)
        if m:
            targets.append(m.group(1))
        for t in targets:
            if SCHEME.match(t) or t.startswith("#"):
                continue
            out.append((no, t))
    return out


def broken_links(page: Path) -> list[str]:
    bad = []
    for no, target in relative_links(page.read_text(encoding="utf-8")):
        path = target.split("#", 1)[0].split("?", 1)[0]
        if not path:
            continue
        if not (page.parent / path).exists():
            name = page.relative_to(REPO) if page.is_relative_to(REPO) else page
            bad.append(f"{name}:{no}: {target}")
    return bad


def test_pages_found():
    names = {p.relative_to(REPO).as_posix() for p in PAGES}
    assert {"README.md", "docs/reconstruction.md", "benchmarks/README.md"} <= names


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(REPO).as_posix())
def test_relative_links_resolve(page):
    assert broken_links(page) == []


def test_a_broken_link_is_caught(tmp_path):
    page = tmp_path / "page.md"
    (tmp_path / "there.md").write_text("x", encoding="utf-8")
    page.write_text("[ok](there.md#a) [url](https://example.org/x) [anchor](#b)\n"
                    "`[code](nowhere.md)`\n```\n[fenced](nowhere.md)\n```\n"
                    "[gone](missing.md) ![img](img/none.png)\n[ref]: also-missing.md\n",
                    encoding="utf-8")
    targets = [t for _, t in relative_links(page.read_text(encoding="utf-8"))]
    assert targets == ["there.md#a", "missing.md", "img/none.png", "also-missing.md"]
    assert [b.split(": ", 1)[1] for b in broken_links(page)] == [
        "missing.md", "img/none.png", "also-missing.md"]


def test_result_files_are_named_after_a_benchmark_or_a_docs_page():
    """benchmarks/results/NAME.md: NAME a registered benchmark; results/history/PAGE.md:
    PAGE a docs page (the measurements no benchmark produces, moved from that page)."""
    from benchmarks import _suite

    results = REPO / "benchmarks" / "results"
    names = {b.name for b in _suite.BENCHMARKS}
    assert {p.stem for p in results.glob("*.md")} <= names
    pages = {p.stem for p in (REPO / "docs").glob("*.md")}
    assert {p.stem for p in (results / "history").glob("*.md")} <= pages
