"""The paper-style baseline as a service, started like the real stack (see clients/stack.py)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

from clients.processes import ServiceGroup, python_command
from clients.stack import endpoint, free_port, wait_for_pipeline


@contextlib.contextmanager
def serving_baseline(
    checkpoint: Path | None, layers: int, log_dir: Path, threads: int
) -> Iterator[tuple[ServiceGroup, int]]:
    """Start loadtests/baseline_server.py; yield (group, port) once it answers a probe."""
    port = free_port()
    source = ["--checkpoint", str(checkpoint)] if checkpoint else ["--layers", str(layers)]
    with ServiceGroup(log_dir) as group:
        command = python_command(
            "loadtests.baseline_server", *source, "--listen", endpoint(port), "--threads", str(threads)
        )
        group.start("baseline", command)
        wait_for_pipeline(group, port, ("action",))
        yield group, port
