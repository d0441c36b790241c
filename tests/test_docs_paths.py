"""Every repository path the docs write in a code span exists: a renamed or split module (say
`server/protocol.py`, now the package `server/protocol/`) leaves no doc pointing at nothing.

What counts as a path (the rule, explicit):

- a word of a code span (spans are split on whitespace, so `python loadtests/latency.py --layers
  24` names `loadtests/latency.py`), with at least one ``/``, made only of letters, digits, ``_``,
  ``-`` and ``.``; a trailing ``:LINE`` or ``#anchor`` is dropped;
- whose first component is a top-level entry of the repository (`model/`, `server/`, `docs/`,
  `.ci/`, ...). Anything else is not this repository's: a dataset's own layout
  (`episodes/ep_0000/scan.npy`), a URL, an absolute path;
- except what a user's run writes (:data:`USER_OUTPUTS`: `data/...`, `runs/...`, ...), and, under
  `pact/`, a word with no file suffix and no trailing ``/``: that is a Zenoh key expression
  (`pact/monitor/status`), not the `pact/` package;
- placeholders and globs are not paths: `runs/<name>` and `docs/**/*.md` by their characters, and
  a word with a component in capitals and without a suffix, or of one capital letter
  (`loadtests/X.py`, `bundles/DIR/`), by :data:`PLACEHOLDER`.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DOCS = ["README.md", "ARCHITECTURE.md"] + sorted(
    str(p.relative_to(REPO)) for p in REPO.rglob("*.md") if p.parts[len(REPO.parts)] in ("docs", "model")
)
# What a user's commands create, named in the docs as examples; never part of a clone.
USER_OUTPUTS = ("data", "runs", "bundles", "reports", "out", "logs", "deploy")
KEY_EXPRESSION_ROOT = "pact"  # `pact/<robot>/scan`, `pact/monitor/status`: Zenoh keys
FENCE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)
CODE_SPAN = re.compile(r"`([^`\n]+)`")
PATH = re.compile(r"[\w.-]+(?:/[\w.-]+)+/?")
PLACEHOLDER = re.compile(r"[A-Z](?:\.\w+)?|[A-Z_]+")
SUFFIX = re.compile(r"(?::\d+(?:-\d+)?|#[\w-]*)$")


def top_level() -> set[str]:
    """The repository's top-level entries (tracked ones; every one on disk outside a git checkout)."""
    try:
        listed = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout
        return {name.split("/", 1)[0] for name in filter(None, listed.decode().split("\0"))}
    except (OSError, subprocess.CalledProcessError):
        return {p.name for p in REPO.iterdir()}


def repo_paths(text: str, roots: set[str]) -> list[str]:
    """The repository paths written in a doc's code spans (fenced blocks left out), by the rule above."""
    found = []
    for span in CODE_SPAN.findall(FENCE.sub("", text)):
        for word in span.split():
            word = SUFFIX.sub("", word.strip(".,;:()"))
            if not PATH.fullmatch(word):
                continue
            if any(PLACEHOLDER.fullmatch(part) for part in word.split("/")):
                continue
            root = word.split("/", 1)[0]
            if root not in roots or root in USER_OUTPUTS:
                continue
            if root == KEY_EXPRESSION_ROOT and not (word.endswith("/") or "." in word.rsplit("/", 1)[-1]):
                continue
            found.append(word)
    return found


def test_the_rule_picks_paths_and_leaves_the_rest() -> None:
    text = (
        "`server/backbone.py`, `python loadtests/latency.py --layers 24`, `model/default/README.md`, "
        "`server/protocol/`, `docs/model.md#the-model`, `data/office`, `runs/<name>`, `pact/monitor/status`, "
        "`pact/cli.py`, `episodes/ep_0000/scan.npy`, `tcp/127.0.0.1:7447`, `docs/**/*.md`, `loadtests/X.py`, "
        "`docs/results/REPORT.md`\n"
        "```\ncat server/gone.py\n```\n"
    )
    roots = {"server", "loadtests", "model", "docs", "data", "pact"}
    assert repo_paths(text, roots) == [
        "server/backbone.py",
        "loadtests/latency.py",
        "model/default/README.md",
        "server/protocol/",
        "docs/model.md",
        "pact/cli.py",
        "docs/results/REPORT.md",
    ]


@pytest.mark.parametrize("doc", DOCS)
def test_every_path_in_a_code_span_exists(doc: str) -> None:
    roots = top_level()
    text = (REPO / doc).read_text(encoding="utf-8")
    assert [path for path in repo_paths(text, roots) if not (REPO / path).exists()] == []
