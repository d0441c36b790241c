"""The secure stack of the security tests: `pact security init` in a temporary folder, a router
enforcing its access control, every server its mTLS client (real processes on loopback)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from server_fixtures import Stack, free_port
from typer.testing import CliRunner

from pact.cli import build_app
from server.security.layout import SecurityDir
from server.transport import ZenohOptions


def security_init(out: Path, *args: str) -> str:
    """`pact security init --out OUT ARGS`, which must succeed; its output."""
    result = CliRunner().invoke(build_app("security"), ["security", "init", "--out", str(out), *args])
    assert result.exit_code == 0, result.output
    return result.output


@contextmanager
def secure_stack(bundle: Path, tmp: Path, robots: list[str], *init_args: str) -> Iterator[tuple[Stack, SecurityDir]]:
    """The secure stack (`pact up --secure`'s StackPlan) admitting ``robots``, and its deployment
    directory; every server must exit 0 at the end."""
    endpoint = f"tls/localhost:{free_port()}"
    security_init(tmp / "sec", "--robots", ",".join(robots), "--router-endpoint", endpoint, *init_args)
    stack = Stack(bundle, tmp / "logs", security=tmp / "sec", endpoint=endpoint)
    stack.start_all()
    yield stack, SecurityDir(tmp / "sec")
    codes = stack.stop_all()
    assert all(code == 0 for code in codes.values()), f"servers exited with {codes}"


def identity(layout: SecurityDir, name: str) -> ZenohOptions:
    """How identity ``name`` joins: its own Zenoh config."""
    return ZenohOptions(config_file=layout.config(name))
