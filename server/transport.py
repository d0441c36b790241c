"""One way to build a Zenoh config and open a session, shared by every process and test.

Modes (docs/design.md#zenoh):
- ``peer`` (default): explicit ``listen``/``connect`` endpoints, multicast scouting off. On one
  machine the backbone listens on a known endpoint (``DEFAULT_ENDPOINT``) and every other
  process connects to it and listens on an ephemeral loopback port; gossip scouting (on by
  default, separate from multicast) tells the peers about each other, so heads reach robots
  directly without a router.
- ``client``: connect to a router (``connect`` endpoints); nothing is listened on.
- ``router``: a Python process can be the router for multi-host deployments.

Zenoh's runtime does not survive ``fork()``: open sessions in the process that uses them
(``pact up`` starts subprocesses, never forks a process that already holds a session).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    import zenoh

Mode = Literal["peer", "client", "router"]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
EPHEMERAL_ENDPOINT = "tcp/127.0.0.1:0"


@dataclass
class ZenohOptions:
    """What a process needs to join the PACT Zenoh network (the CLI's --mode/--listen/--connect)."""

    mode: Mode = "peer"
    listen: Sequence[str] = field(default_factory=list)
    connect: Sequence[str] = field(default_factory=list)
    # Client mode only: how long opening the session waits for the router (None = until it is
    # up, so a server started before its router waits instead of exiting).
    router_timeout_s: float | None = None

    def config(self) -> zenoh.Config:
        return zenoh_config(self.mode, listen=self.listen, connect=self.connect, router_timeout_s=self.router_timeout_s)


def zenoh_config(
    mode: Mode = "peer", listen: Sequence[str] = (), connect: Sequence[str] = (), router_timeout_s: float | None = None
) -> zenoh.Config:
    """A Zenoh config with explicit endpoints and multicast scouting off.

    Peer mode with neither endpoint given listens on an ephemeral loopback port and connects
    to ``DEFAULT_ENDPOINT``, which is what every process except the backbone wants locally.
    """
    import json

    import zenoh

    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router, got {mode!r}")
    listen, connect = list(listen), list(connect)
    if mode == "peer" and not listen and not connect:
        listen, connect = [EPHEMERAL_ENDPOINT], [DEFAULT_ENDPOINT]
    if mode == "client" and not connect:
        connect = [DEFAULT_ENDPOINT]
    if mode == "client" and listen:
        raise ValueError("a client-mode session cannot listen; use peer or router mode")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if mode == "client":  # Zenoh's client default is to fail at once when no router answers
        timeout_ms = -1 if router_timeout_s is None else int(router_timeout_s * 1000)
        conf.insert_json5("connect/timeout_ms", json.dumps(timeout_ms))
    return conf


def open_session(options: ZenohOptions | None = None) -> zenoh.Session:
    import zenoh

    return zenoh.open((options or ZenohOptions()).config())


def declare_fast_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher for latency-critical outputs: express (no batching), BLOCK so nothing is
    silently dropped on loopback, real-time priority."""
    import zenoh

    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.REAL_TIME, express=True
    )
