"""The docs hold together: every relative link of README.md, CONTRIBUTING.md and docs/*.md points to a file that
exists (and to a heading of it where the link has `#anchor`, slugged as GitHub does), every `docs/...md#anchor`
cited in the code resolves, and the README stays under 200 lines."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests.conftest import REPO

PAGES = sorted([REPO / "README.md", REPO / "CONTRIBUTING.md", *(REPO / "docs").glob("*.md")])
README_MAX_LINES = 200
CODE_DIRS = ("model", "export", "service", "benchmarks", "tests")

_FENCE = re.compile(r"^\s*(```|~~~)")
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
_INLINE_LINK = re.compile(r"!?\[([^\]]*)\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
_CODE_CITATION = re.compile(r"\bdocs/\w[\w/-]*\.md(?:#[\w-]+)?")


def prose_lines(text: str) -> list[str]:
    """The lines outside fenced code blocks (a link or heading inside a fence is not one)."""
    lines, fenced = [], False
    for line in text.splitlines():
        if _FENCE.match(line):
            fenced = not fenced
        elif not fenced:
            lines.append(line)
    return lines


def github_slug(heading: str) -> str:
    """GitHub's anchor of a heading: the rendered text (link targets and markup dropped), lower-cased, every
    character other than a letter, digit, `_`, `-` or space removed, each space turned into `-`."""
    text = _INLINE_LINK.sub(r"\1", heading).strip().lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(page: Path) -> set[str]:
    """Every heading anchor of `page`, repeated headings numbered `-1`, `-2`... as GitHub numbers them."""
    seen: dict[str, int] = {}
    found = set()
    for line in prose_lines(page.read_text(encoding="utf-8")):
        match = _HEADING.match(line)
        if not match:
            continue
        slug = github_slug(match.group(2))
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        found.add(slug if count == 0 else f"{slug}-{count}")
    return found


def broken(source: Path, target: str) -> str | None:
    """Why the relative link `target` written in `source` does not resolve, or None when it does."""
    path_part, _, anchor = target.partition("#")
    page = (source.parent / path_part).resolve() if path_part else source
    if not page.exists():
        return f"{target}: no file {page.relative_to(REPO) if page.is_relative_to(REPO) else page}"
    if anchor and page.suffix == ".md" and anchor not in anchors(page):
        return f"{target}: no heading with the anchor #{anchor} in {page.relative_to(REPO)}"
    return None


def relative_links(page: Path) -> list[str]:
    links = []
    for line in prose_lines(page.read_text(encoding="utf-8")):
        for match in _INLINE_LINK.finditer(line):
            target = match.group(2)
            if not re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto: are not checked
                links.append(target)
    return links


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_resolve(page: Path) -> None:
    problems = [why for target in relative_links(page) if (why := broken(page, target))]
    assert not problems, "\n".join(problems)


def test_code_citations_of_docs_resolve() -> None:
    problems = []
    for folder in CODE_DIRS:
        for source in sorted((REPO / folder).rglob("*.py")):
            for number, line in enumerate(source.read_text(encoding="utf-8").splitlines(), 1):
                for citation in _CODE_CITATION.findall(line):
                    if why := broken(REPO / "README.md", citation):
                        problems.append(f"{source.relative_to(REPO)}:{number}: {why}")
    assert not problems, "\n".join(problems)


def test_readme_is_short() -> None:
    lines = (REPO / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) < README_MAX_LINES, f"README.md has {len(lines)} lines; move detail into docs/"


def test_github_slug_known_answers() -> None:
    assert github_slug("Training (`mrm-train`)") == "training-mrm-train"
    assert github_slug("Authors' checkpoints (`mrm-import-tf`)") == "authors-checkpoints-mrm-import-tf"
    assert github_slug("Open Inference Protocol (v2)") == "open-inference-protocol-v2"
    assert github_slug("The [v1](x.md) API") == "the-v1-api"
    assert github_slug("TF SAME padding") == "tf-same-padding"


def test_repeated_headings_are_numbered(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text("# A\n## Notes\n```\n# not a heading\n```\n## Notes\n", encoding="utf-8")
    assert anchors(page) == {"a", "notes", "notes-1"}
