"""The documentation's own links: every relative link of README.md and docs/ names a file
that exists and, with ``#anchor``, a heading of it (GitHub's anchors)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^(```|~~~)")


def github_anchor(heading: str) -> str:
    """GitHub's anchor of a heading's text: lower case, markup and punctuation but ``-`` and
    ``_`` dropped, spaces to ``-``."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link's text stays
    text = text.strip().lower().replace("`", "")
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading's anchor in a markdown file (a repeated one also with -1, -2, ...)."""
    seen: dict[str, int] = {}
    fenced = False
    for line in path.read_text().splitlines():
        if FENCE.match(line):
            fenced = not fenced
        elif not fenced and (m := re.match(r"#{1,6}\s+(.*)", line)):
            slug = github_anchor(m.group(1))
            count = seen.get(slug, 0)
            seen[slug] = count + 1
            if count:
                seen[f"{slug}-{count}"] = 1
    return set(seen)


def links(path: Path) -> list[str]:
    """The relative link targets of a markdown file, outside code blocks and code spans."""
    out, fenced = [], False
    for line in path.read_text().splitlines():
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            out += [t for t in LINK.findall(re.sub(r"`[^`]*`", "", line)) if "://" not in t]
    return [t for t in out if not t.startswith("mailto:")]


def test_github_anchor_of_headings():
    assert github_anchor("The gate above: `matcher.pass_max_overlap`") == (
        "the-gate-above-matcherpass_max_overlap"
    )
    assert (
        github_anchor("Version 3 at 0.95: the wide subsets") == "version-3-at-095-the-wide-subsets"
    )
    assert github_anchor("Internet photos (statue-of-liberty, 135 photos)") == (
        "internet-photos-statue-of-liberty-135-photos"
    )


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_links_resolve(doc):
    broken = []
    for target in links(doc):
        file, _, anchor = target.partition("#")
        path = (doc.parent / file).resolve() if file else doc
        if not path.exists():
            broken.append(f"{target}: no file {path.relative_to(ROOT)}")
        elif anchor and path.suffix == ".md" and anchor not in anchors(path):
            broken.append(f"{target}: no heading with that anchor in {path.name}")
    assert not broken, "\n".join(broken)
