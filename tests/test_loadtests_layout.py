"""loadtests/ is the benchmark package: its scripts (and experiments/'s) run as
``python loadtests/X.py`` from any directory with no ``sys.path`` edit (the installed package
resolves ``import loadtests...``), every entry point of loadtests/ and the serving studies moved to
experiments/ are named in docs/loadtest.md, and experiments/ does not ship."""

from __future__ import annotations

import ast
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SCRIPTS = sorted((REPO / "loadtests").glob("*.py")) + sorted((REPO / "experiments").glob("*.py"))
SERVING_STUDIES = ("cold_call", "step_designs", "head_memory", "fov_closed_loop", "habitat_closed_loop")


def is_entry_point(path: Path) -> bool:
    """A module with an ``if __name__ == "__main__":`` block."""
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if isinstance(node, ast.If) and "__main__" in ast.unparse(node.test):
            return True
    return False


def edits_sys_path(path: Path) -> bool:
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Attribute) and node.attr == "path" and ast.unparse(node.value) == "sys":
            return True
    return False


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: p.relative_to(REPO).as_posix())
def test_no_script_edits_sys_path(path: Path) -> None:
    assert not edits_sys_path(path)


def test_the_check_sees_a_path_edit(tmp_path: Path) -> None:
    script = tmp_path / "x.py"
    script.write_text("import sys\nsys.path.insert(0, '..')\n")
    assert edits_sys_path(script)


def test_every_entry_point_is_named_in_the_load_test_page() -> None:
    page = (REPO / "docs" / "loadtest.md").read_text(encoding="utf-8")
    entry_points = [
        p.relative_to(REPO).as_posix() for p in sorted((REPO / "loadtests").glob("*.py")) if is_entry_point(p)
    ]
    assert "loadtests/latency.py" in entry_points
    studies = [f"experiments/{name}.py" for name in SERVING_STUDIES]
    assert all(is_entry_point(REPO / name) for name in studies)
    assert [name for name in entry_points + studies if f"`{name}`" not in page] == []


def test_a_load_test_runs_as_a_script_from_another_directory(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, str(REPO / "loadtests" / "latency.py"), "--help"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert "--layers" in done.stdout


@pytest.mark.parametrize(
    "script",
    [
        p.relative_to(REPO).as_posix()
        for p in SCRIPTS
        if p.parent.name == "loadtests" and is_entry_point(p) and "ArgumentParser" in p.read_text(encoding="utf-8")
    ],  # (ros_echo.py is a ROS node that ros_latency.py starts: it takes ROS arguments, not options)
)
def test_every_load_test_says_its_help(script: str) -> None:
    """``--help`` is how a user finds a load test's options; argparse fails on a help text it
    cannot format (a bare ``%``), and only when asked."""
    done = subprocess.run([sys.executable, str(REPO / script), "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "usage:" in done.stdout


def test_experiments_do_not_ship() -> None:
    """pyproject's package discovery (namespaces on, as setuptools has it by default) takes
    loadtests and leaves experiments out."""
    from setuptools import find_namespace_packages

    find = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]["packages"]
    found = find_namespace_packages(str(REPO), include=find["find"]["include"], exclude=find["find"].get("exclude", ()))
    assert "loadtests" in found
    assert [name for name in found if name.split(".")[0] == "experiments"] == []
