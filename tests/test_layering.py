"""The package layering of ARCHITECTURE.md's table holds: each package imports, of this
project's packages, only what the table's "may import" column names (function-level imports too)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("sim", "model", "export", "server", "clients", "loadtests", "pact")
FIRST_PARTY = re.compile(r"\b(?:" + "|".join(PACKAGES) + r")(?:\.\w+)*\b")


def layering() -> dict[str, tuple[str, ...]]:
    """ARCHITECTURE.md's table: package folder ("sim", "pact/reproduce") -> the project modules it may import."""
    text = (REPO / "ARCHITECTURE.md").read_text(encoding="utf-8")
    table = text.split("## Packages and what they may import", 1)[1].split("\n## ", 1)[0]
    rules = {}
    for row in re.findall(r"^\| `([\w/]+)/` \|.*\| ([^|]*) \|$", table, re.M):
        folder, may_import = row
        rules[folder] = tuple(FIRST_PARTY.findall(may_import.replace("`", "")))
    return rules


def imports(path: Path) -> set[str]:
    """The project modules a file imports, anywhere in it (``from server import protocol`` is server.protocol)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                is_module = (REPO / sub.replace(".", "/")).with_suffix(".py").exists()
                found.add(sub if is_module or (REPO / sub.replace(".", "/")).is_dir() else node.module)
    return {name for name in found if name.split(".")[0] in PACKAGES}


def owner(path: Path, rules: dict[str, tuple[str, ...]]) -> str:
    """The table row a file falls under: the longest folder that holds it."""
    rel = path.relative_to(REPO).as_posix()
    return max((folder for folder in rules if rel.startswith(folder + "/")), key=len)


def allowed(name: str, own: str, may: tuple[str, ...]) -> bool:
    return any(name == m or name.startswith(m + ".") for m in (own.split("/")[0], *may))


def test_the_table_has_a_row_for_every_package() -> None:
    assert set(PACKAGES) <= set(layering())


@pytest.mark.parametrize("package", PACKAGES)
def test_package_imports_only_what_the_table_allows(package: str) -> None:
    rules = layering()
    wrong = []
    for path in sorted((REPO / package).rglob("*.py")):
        row = owner(path, rules)
        own = row.split("/")[0]
        wrong += [
            f"{path.relative_to(REPO)}: {name}" for name in sorted(imports(path)) if not allowed(name, own, rules[row])
        ]
    assert wrong == []


def test_the_check_sees_a_lazy_import(tmp_path: Path) -> None:
    source = tmp_path / "lazy.py"
    source.write_text("def f():\n    from server import protocol\n    import model.dagger\n")
    assert imports(source) == {"server.protocol", "model.dagger"}
