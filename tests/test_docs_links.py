"""The docs stand alone: every relative link resolves inside the repository (file and heading),
and nothing tracked points at material that is not in it."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DOCS = ["README.md", "ARCHITECTURE.md", "model/default/README.md"] + sorted(
    str(p.relative_to(REPO)) for p in (REPO / "docs").rglob("*.md")
)
# Inline links and images: [text](target) and ![alt](target), with an optional "title".
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)
CODE_SPAN = re.compile(r"`[^`\n]*`")
HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*#*\s*$", re.M)
# A path that climbs directories: it must still land inside the repository.
PARENT_PATH = re.compile(rb"(?:\.\./)+[\w.\-/]*")


def _prose(text: str) -> str:
    """The text a renderer reads for links and headings: no fenced blocks, no code spans."""
    return CODE_SPAN.sub("", FENCE.sub("", text))


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading).replace("`", "").lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every anchor GitHub gives a file's headings (repeats get -1, -2, ...)."""
    seen: dict[str, int] = {}
    out = set()
    for heading in HEADING.findall(FENCE.sub("", path.read_text(encoding="utf-8"))):
        base = slug(heading)
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def broken_links(doc: str) -> list[str]:
    """The relative links of one doc that do not resolve, each with the reason."""
    source = REPO / doc
    problems = []
    for target in LINK.findall(_prose(source.read_text(encoding="utf-8"))):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):
            continue  # http:, https:, mailto: ...
        file_part, _, anchor = target.partition("#")
        path = (source.parent / file_part).resolve() if file_part else source
        if not path.is_relative_to(REPO):
            problems.append(f"{target}: outside the repository")
        elif not path.exists():
            problems.append(f"{target}: no such file")
        elif anchor and path.suffix == ".md" and anchor not in anchors(path):
            problems.append(f"{target}: no heading with that anchor")
    return problems


def test_slug_follows_github() -> None:
    assert slug("The checked-in model served (18 December 2026)") == ("the-checked-in-model-served-18-december-2026")
    assert slug("A polar mapping decoder (`--mapping-decoder polar`): measured") == (
        "a-polar-mapping-decoder---mapping-decoder-polar-measured"
    )


@pytest.mark.parametrize("doc", DOCS)
def test_relative_links_resolve(doc: str) -> None:
    assert broken_links(doc) == []


def test_nothing_tracked_points_outside_the_repository() -> None:
    """A clone is all a user has: no tracked file may name a path above the repository root."""
    try:
        listed = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    offenders = []
    for name in filter(None, listed.decode().split("\0")):
        path = REPO / name
        if not path.is_file():
            continue
        for match in PARENT_PATH.findall(path.read_bytes()):
            if not (path.parent / match.decode(errors="replace")).resolve().is_relative_to(REPO):
                offenders.append(f"{name}: {match.decode(errors='replace')}")
    assert offenders == []


def test_the_readme_is_a_front_door_of_at_most_6_kb() -> None:
    assert len((REPO / "README.md").read_bytes()) <= 6000
