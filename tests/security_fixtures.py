"""The secure stack of the security tests: `pact security init` in a temporary folder, a router
enforcing its access control, every server its mTLS client (real processes on loopback)."""

from __future__ import annotations

import time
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


def served_end_to_end(client, topics: tuple[str, ...] = ("action", "pose", "map"), timeout_s: float = 30) -> None:
    """Until ``client`` gets an answer on each of ``topics`` (publishing a scan every 0.1 s), then
    a reset that forgets them: through the router a head's first output for a new robot can be
    lost while its new publisher learns who subscribes, so a test that counts outputs from scan
    0 starts after this, on a trajectory of its own."""
    import numpy as np

    ranges = np.full(720, 4.0, np.float32)
    deadline, seq = time.monotonic() + timeout_s, 0
    while not all(client.latest(t) for t in topics):
        assert time.monotonic() < deadline, f"{client.robot_id} got no {topics} within {timeout_s:.0f} s"
        client.publish_scan(1000 + seq, ranges, 0.0)
        seq += 1
        time.sleep(0.1)
    client.reset(forget=True)
