"""The command lines of one serving stack on this machine (the one builder of them).

`pact up`, the load tests, the demo and the tests all run the same processes: a backbone that
listens on the stack's endpoint (the hub everyone connects to: no router on one machine), the
head workers (one process per kind, or all kinds in one), the monitor and the gateway, each a
``pact serve ...`` process. :class:`StackPlan` says which and with what options;
:mod:`server.supervisor` starts and watches them.

Several backbones (``backbones``): the first still listens on the endpoint; the others connect
to it and listen on a free loopback port, as every peer listens on one, so gossip links each
process to every other directly. Killing any backbone, the hub included, leaves the others
linked to the robots and heads (docs/server.md#several-backbones).

Secure (``security``: a `pact security init` directory): a router listens on the endpoint with
the access control, and every server is its client over mTLS with its role's certificate and
config (docs/security.md): the router is where the access control holds.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from server.protocol import HEAD_KINDS
from server.security.layout import SecurityDir
from server.supervisor import python_command
from server.transport import DEFAULT_ENDPOINT, EPHEMERAL_ENDPOINT, plain_beyond_loopback

# On this many cores or fewer `pact up` runs the three heads as one process: there, receiving
# each embedding once instead of three times is what limits the robots served (25 robots of the
# default model on 2 cores: 48-61 of 6500 late apart, none together; docs/loadtest.md).
SMALL_MACHINE_CPUS = 4


def heads_together_by_default(cpus: int | None = None) -> bool:
    """The head layout `pact up` picks: together on a small machine, apart (isolation, one core
    each) on a bigger one."""
    return (cpus or os.cpu_count() or 1) <= SMALL_MACHINE_CPUS


@dataclass(frozen=True)
class StackPlan:
    """Which processes a local stack runs and their options.

    ``heads_together``: every head kind in one process (one embedding decode per robot-step;
    the layout a small machine wants). ``replicas``: head kinds to run one more process of
    each, named ``<kind>-2``, ``<kind>-3``...: replicas share the robots, and take over each
    other's when one dies (server/heads.py). ``backbones``: how many backbone processes,
    named ``backbone``, ``backbone-2``...; they share the robots the same way (server/backbone.py).
    ``gateway_port`` / ``metrics_port`` None: no gateway /
    no monitor. ``listen_ephemeral``: every process but the backbone also listens on a free
    loopback port, so peers reach each other directly instead of through the backbone.
    ``zenoh_config``: one Zenoh config file for every process; ``security``: a `pact security
    init` directory (a router first, each role with its own config; ``endpoint`` is the router's).
    """

    bundle: Path
    endpoint: str = DEFAULT_ENDPOINT
    heads: tuple[str, ...] = HEAD_KINDS
    heads_together: bool = False
    replicas: tuple[str, ...] = ()
    backbones: int = 1
    metrics_port: int | None = 9464
    gateway_port: int | None = 8000
    backbone_args: tuple[str, ...] = ()
    monitor_args: tuple[str, ...] = ()
    listen_ephemeral: bool = False
    zenoh_config: Path | None = None
    security: Path | None = None
    insecure: bool = False  # the plain hub may listen beyond loopback (server.transport.check_exposure)
    router_also: tuple[str, ...] = ()  # more endpoints the router listens on (secure): a quic/ twin, say

    def _config(self, identity: str) -> list[str]:
        """The ``--zenoh-config`` flag of the process with certificate ``identity``."""
        if self.security is not None:
            return ["--zenoh-config", str(SecurityDir(self.security).config(identity))]
        return ["--zenoh-config", str(self.zenoh_config)] if self.zenoh_config is not None else []

    def __post_init__(self) -> None:
        unknown = set(self.replicas) - set(self.heads)
        if unknown:
            raise ValueError(f"replicas of heads this stack does not run: {sorted(unknown)} (it runs {self.heads})")
        if self.backbones < 1:
            raise ValueError(f"a stack needs at least one backbone, got {self.backbones}")
        if self.security is None and not self.insecure and plain_beyond_loopback([self.endpoint]):
            raise ValueError(
                f"{self.endpoint} would take plain Zenoh from any machine on the network; use --secure "
                "(docs/security.md), listen on 127.0.0.1, or pass --insecure"
            )

    def backbone_names(self) -> list[str]:
        """``backbone`` (the hub without ``security``), then ``backbone-2``, ``backbone-3``..."""
        return ["backbone", *(f"backbone-{n}" for n in range(2, self.backbones + 1))]

    def head_processes(self) -> dict[str, tuple[str, ...]]:
        """Process name -> the head kinds it serves."""
        processes = {"heads": self.heads} if self.heads_together else {head: (head,) for head in self.heads}
        for kind in HEAD_KINDS:
            for n in range(self.replicas.count(kind)):
                processes[f"{kind}-{n + 2}"] = (kind,)
        return processes

    def names(self) -> list[str]:
        """Every process, in start order (the backbone first: the others connect to it)."""
        names = ["router"] if self.security is not None else []
        names += [*self.backbone_names(), *self.head_processes()]
        if self.metrics_port is not None:
            names.append("monitor")
        if self.gateway_port is not None:
            names.append("gateway")
        return names

    def command(self, name: str) -> list[str]:
        """The ``pact serve`` command line of process ``name``: a backbone, ``heads`` (all of
        :attr:`heads` in one process), a head kind alone (also beside a ``heads`` process, as a
        second replica), ``monitor``, ``gateway`` or (secure) ``router``."""
        secure = self.security is not None
        if name == "router" and secure:
            listen = [arg for endpoint in (self.endpoint, *self.router_also) for arg in ("--listen", endpoint)]
            return python_command("pact", "serve", "router", *listen, *self._config("router"))
        ephemeral = self.listen_ephemeral and not secure  # a client of the router listens on nothing
        peer = ["--connect", self.endpoint, *(["--listen", EPHEMERAL_ENDPOINT] if ephemeral else [])]
        if name in self.backbone_names():
            if secure:
                hub = ["--connect", self.endpoint]
            elif name == "backbone":
                hub = ["--listen", self.endpoint, *(["--insecure"] if self.insecure else [])]
            else:  # its own port too, so its links do not all go through the hub
                hub = ["--connect", self.endpoint, "--listen", EPHEMERAL_ENDPOINT]
            backbone = ["--bundle", str(self.bundle), *hub, *self.backbone_args, *self._config("backbone")]
            return python_command("pact", "serve", "backbone", *backbone)
        kinds = self.heads if name == "heads" else self.head_processes().get(name) or self._kind(name)
        if kinds is not None:
            head = [*kinds, "--bundle", str(self.bundle), *peer, *self._config("head")]
            return python_command("pact", "serve", "head", *head)
        if name == "monitor":
            return python_command("pact", "serve", "monitor", "--metrics-port", str(self.metrics_port),
                                  *self.monitor_args, *peer, *self._config("monitor"))  # fmt: skip
        if name == "gateway":
            gateway = ["--port", str(self.gateway_port), *peer, *self._config("gateway")]
            return python_command("pact", "serve", "gateway", *gateway)
        raise ValueError(f"no process {name!r} in this stack; it has {self.names()}")

    @staticmethod
    def _kind(name: str) -> tuple[str, ...] | None:
        """A head kind alone (``policy``), or a replica name (``policy-2``) outside the plan."""
        kind = name.rsplit("-", 1)[0]
        return (kind,) if kind in HEAD_KINDS else None

    def commands(self) -> dict[str, list[str]]:
        return {name: self.command(name) for name in self.names()}
