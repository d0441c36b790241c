"""The command lines of one serving stack on this machine (the one builder of them).

`pact up`, the load tests, the demo and the tests all run the same processes: a backbone that
listens on the stack's endpoint (the hub everyone connects to: no router on one machine), the
head workers (one process per kind, or all kinds in one), the monitor and the gateway, each a
``pact serve ...`` process. :class:`StackPlan` says which and with what options;
:mod:`server.supervisor` starts and watches them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from server.protocol import HEAD_KINDS
from server.supervisor import python_command
from server.transport import DEFAULT_ENDPOINT, EPHEMERAL_ENDPOINT


@dataclass(frozen=True)
class StackPlan:
    """Which processes a local stack runs and their options.

    ``heads_together``: every head kind in one process (one embedding decode per robot-step;
    the layout a small machine wants). ``gateway_port`` / ``metrics_port`` None: no gateway /
    no monitor. ``listen_ephemeral``: every process but the backbone also listens on a free
    loopback port, so peers reach each other directly instead of through the backbone.
    """

    bundle: Path
    endpoint: str = DEFAULT_ENDPOINT
    heads: tuple[str, ...] = HEAD_KINDS
    heads_together: bool = False
    metrics_port: int | None = 9464
    gateway_port: int | None = 8000
    backbone_args: tuple[str, ...] = ()
    monitor_args: tuple[str, ...] = ()
    listen_ephemeral: bool = False

    def head_processes(self) -> dict[str, tuple[str, ...]]:
        """Process name -> the head kinds it serves."""
        return {"heads": self.heads} if self.heads_together else {head: (head,) for head in self.heads}

    def names(self) -> list[str]:
        """Every process, in start order (the backbone first: the others connect to it)."""
        names = ["backbone", *self.head_processes()]
        if self.metrics_port is not None:
            names.append("monitor")
        if self.gateway_port is not None:
            names.append("gateway")
        return names

    def command(self, name: str) -> list[str]:
        """The ``pact serve`` command line of process ``name``: ``backbone``, ``heads`` (all of
        :attr:`heads` in one process), a head kind alone (also beside a ``heads`` process, as a
        second replica), ``monitor`` or ``gateway``."""
        if name == "backbone":
            backbone = ["--bundle", str(self.bundle), "--listen", self.endpoint, *self.backbone_args]
            return python_command("pact", "serve", "backbone", *backbone)
        peer = ["--connect", self.endpoint, *(["--listen", EPHEMERAL_ENDPOINT] if self.listen_ephemeral else [])]
        kinds = self.heads if name == "heads" else (name,) if name in HEAD_KINDS else None
        if kinds is not None:
            return python_command("pact", "serve", "head", *kinds, "--bundle", str(self.bundle), *peer)
        if name == "monitor":
            return python_command("pact", "serve", "monitor", "--metrics-port", str(self.metrics_port),
                                  *self.monitor_args, *peer)  # fmt: skip
        if name == "gateway":
            return python_command("pact", "serve", "gateway", "--port", str(self.gateway_port), *peer)
        raise ValueError(f"no process {name!r} in this stack; it has {self.names()}")

    def commands(self) -> dict[str, list[str]]:
        return {name: self.command(name) for name in self.names()}
