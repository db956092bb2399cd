"""The README and docs/: a short README, links and pictures that resolve, a table of contents at the
top of every docs page, and no internal issue references in text users read."""
from __future__ import annotations

import glob
import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = os.path.join(ROOT, "README.md")
DOCS = sorted(glob.glob(os.path.join(ROOT, "docs", "*.md")))
PAGES = [README] + DOCS

FENCE = re.compile(r"^```.*?^```[^\n]*$", re.S | re.M)
LINK = re.compile(r"!?\[([^\]]*)\]\(([^)\s]+)\)")


def _text(path: str) -> str:
    with open(path, encoding="utf-8") as f:
        return f.read()


def _prose(text: str) -> str:
    """The text without fenced code blocks and inline code spans."""
    return re.sub(r"`[^`\n]*`", "", FENCE.sub("", text))


def anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    h = re.sub(r"[*_`]", "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", h).replace(" ", "-")


def headings(text: str) -> list[tuple[int, str]]:
    return [(len(m.group(1)), m.group(2).strip())
            for m in re.finditer(r"^(#{1,6}) (.+)$", FENCE.sub("", text), re.M)]


def anchors(path: str) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for _, h in headings(_text(path)):
        a = anchor(h)
        n = seen.get(a, 0)
        seen[a] = n + 1
        out.add(a if n == 0 else f"{a}-{n}")
    return out


def links(path: str) -> list[str]:
    return [m.group(2) for m in LINK.finditer(_prose(_text(path)))]


def test_anchor_rule():
    assert anchor("Colour by one field, opacity by others") == "colour-by-one-field-opacity-by-others"
    assert anchor("Image-space PBVR (I-PBR) and the hybrid") == "image-space-pbvr-i-pbr-and-the-hybrid"
    assert anchor("Fewest samples: stratified I-PBR") == "fewest-samples-stratified-i-pbr"


def test_readme_is_short():
    n = len(_text(README).splitlines())
    print(f"README.md: {n} lines")
    assert n <= 220


def test_readme_opens_with_a_picture():
    body = [ln for ln in _text(README).splitlines() if ln.strip()]
    first_image = next(i for i, ln in enumerate(body) if ln.startswith("!["))
    assert first_image <= 2, body[:first_image + 1]


def test_docs_exist():
    names = {os.path.basename(p) for p in DOCS}
    for topic in ("method.md", "streaming.md", "ipbr.md", "viewport.md", "transfer-function.md",
                  "multiple-fields.md", "surfaces-and-lines.md", "clipping.md", "farms.md", "cycles.md",
                  "denoising.md", "data.md", "limits.md", "benchmarks.md", "development.md"):
        assert topic in names


@pytest.mark.parametrize("page", PAGES, ids=lambda p: os.path.relpath(p, ROOT))
def test_links_resolve(page):
    """Every relative link and image path names a file, and every #anchor a heading of its page."""
    found = links(page)
    assert found, f"{page}: no links"
    bad = []
    for target in found:
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        path, _, frag = target.partition("#")
        dest = os.path.normpath(os.path.join(os.path.dirname(page), path)) if path else page
        if not os.path.isfile(dest):
            bad.append(f"{target}: no file {os.path.relpath(dest, ROOT)}")
            continue
        if frag and (not dest.endswith(".md") or frag not in anchors(dest)):
            bad.append(f"{target}: no heading #{frag} in {os.path.relpath(dest, ROOT)}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("page", DOCS, ids=lambda p: os.path.relpath(p, ROOT))
def test_docs_start_with_contents(page):
    """A title, at most a short paragraph, then a list linking every ## heading of the page."""
    lines = _text(page).splitlines()
    assert lines[0].startswith("# ")
    start = next(i for i, ln in enumerate(lines) if ln.strip() == "**Contents**")
    assert start <= 6, f"{page}: the contents start at line {start + 1}"
    first_section = next(i for i, ln in enumerate(lines) if ln.startswith("## "))
    assert start < first_section
    toc = [m.group(1) for m in re.finditer(r"\]\(#([^)]+)\)", "\n".join(lines[start:first_section]))]
    sections = [anchor(h) for lvl, h in headings(_text(page)) if lvl == 2]
    assert sections, f"{page}: no sections"
    missing = [s for s in sections if s not in toc]
    assert not missing, f"{page}: sections not in the contents: {missing}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: os.path.relpath(p, ROOT))
def test_no_internal_references(page):
    text = _text(page)
    hits = re.findall(r"(?i)\bissues?\s*#?\s*\d+|§\s*\d", text)
    assert not hits, f"{page}: {hits}"
