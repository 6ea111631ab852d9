"""Documentation citations: code cites the repository's own docs/method.md by section.

The design notes (method.md, pitfalls.md, style.md outside the repository) are not shipped, so no
file under src/, scripts/, benchmarks/, configs/ or tests/ may cite them, and every
``docs/method.md §N`` cited there must be a heading of docs/method.md.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCANNED = ("src", "scripts", "benchmarks", "configs", "tests")
SUFFIXES = {".py", ".yaml", ".yml", ".md", ".txt", ".toml", ".json", ".cfg", ".sh"}

# Files other engineers are changing on their branches; their citations of the design notes are
# replaced there (with the docs/method.md sections listed in the report of the docs branch).
# Remove an entry once its file is clean: the test then guards it too.
NOT_YET_CLEAN: set[str] = set()
NOT_YET_CLEAN_DIRS: tuple[str, ...] = ()

# a design note: pitfalls.md, style.md, or method.md not preceded by "docs/"
EXTERNAL = re.compile(r"pitfalls\.md|style\.md|(?<!docs/)\bmethod\.md")
SECTION = re.compile(r"docs/method\.md\s+§\s*(\d+(?:\.\d+)*)")
HEADING = re.compile(r"^#{2,4}\s+(\d+(?:\.\d+)*)\.?\s", re.M)


def _files():
    for top in SCANNED:
        base = ROOT / top
        if not base.is_dir():
            continue
        for p in sorted(base.rglob("*")):
            if p.is_file() and p.suffix in SUFFIXES and "__pycache__" not in p.parts:
                yield p.relative_to(ROOT).as_posix(), p


def _exempt(rel: str) -> bool:
    return rel in NOT_YET_CLEAN or rel.startswith(NOT_YET_CLEAN_DIRS)


def test_no_citation_of_design_notes_outside_the_repository():
    offenders = []
    skipped = []
    for rel, p in _files():
        if rel == "tests/test_docs.py":
            continue
        text = p.read_text(encoding="utf-8", errors="replace")
        hits = [i + 1 for i, line in enumerate(text.splitlines()) if EXTERNAL.search(line)]
        if not hits:
            continue
        (skipped if _exempt(rel) else offenders).append(f"{rel}:{','.join(map(str, hits))}")
    assert not offenders, "cite docs/method.md §N instead of the design notes: " + "; ".join(offenders)
    if skipped:
        pytest.skip("files being changed elsewhere still cite the design notes: " + "; ".join(skipped))


def test_cited_sections_exist():
    headings = set(HEADING.findall((ROOT / "docs" / "method.md").read_text(encoding="utf-8")))
    assert {"1", "4", "4.3", "6", "7", "9"} <= headings
    missing = []
    for rel, p in _files():
        for i, line in enumerate(p.read_text(encoding="utf-8", errors="replace").splitlines()):
            for sec in SECTION.findall(line):
                if sec not in headings:
                    missing.append(f"{rel}:{i + 1} §{sec}")
    assert not missing, "docs/method.md has no such section: " + "; ".join(missing)


def test_section_pattern_catches_bare_citations():
    assert EXTERNAL.search("see method.md §4")
    assert EXTERNAL.search("(pitfalls.md)")
    assert not EXTERNAL.search("see docs/method.md §4.3")
