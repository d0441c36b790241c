"""Run the serving stack on this machine for a demo or a load test: backbone, heads, monitor.

Every service is a separate ``pact serve ...`` process started through
:class:`server.supervisor.ServiceGroup` on a Zenoh port picked free for this run (so a run
never meets another run's processes; only 127.0.0.1 is used). The stack counts as ready only
when a probe robot gets its action, pose and map back: the whole pipeline answers, not merely
"the processes started".

``security`` (a `pact security init` directory admitting the robots that will join): the same
stack behind a router over mTLS with the access control (docs/security.md); each robot then
joins with its own certificate (:func:`join_options`).
"""

from __future__ import annotations

import contextlib
import socket
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from clients.client import PactClient
from server.launch import StackPlan
from server.protocol import HEAD_KINDS, HEAD_OUTPUT_TOPICS, image_message
from server.security.layout import SecurityDir
from server.supervisor import ServiceGroup
from server.transport import ZenohOptions, open_session

READY_TIMEOUT_S = 180.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int, secure: bool = False) -> str:
    """The hub's endpoint: the backbone's, or (``secure``) the router's TLS one."""
    return f"tls/localhost:{port}" if secure else f"tcp/127.0.0.1:{port}"


def peer_options(port: int) -> ZenohOptions:
    """How a robot or tool joins: a peer on an ephemeral loopback port, connected to the hub."""
    return ZenohOptions(listen=["tcp/127.0.0.1:0"], connect=[endpoint(port)])


def join_options(port: int, security: Path | None = None, robot: str = "probe") -> ZenohOptions:
    """How ``robot`` joins: a peer (:func:`peer_options`), or with ``security`` a client of the
    router with its own certificate and config."""
    if security is None:
        return peer_options(port)
    return ZenohOptions(config_file=SecurityDir(security).config(robot), connect=[endpoint(port, secure=True)])


def stack_plan(
    bundle: Path,
    port: int,
    rate_hz: float,
    heads: tuple[str, ...],
    backbone_args: tuple[str, ...] = (),
    heads_together: bool = False,
    security: Path | None = None,
    quic: bool = False,
) -> StackPlan:
    """Backbone (the hub on ``port``; with ``security`` the router is), ``heads`` (in one process
    with ``heads_together``) and the monitor at ``rate_hz``; no gateway. ``backbone_args`` are
    extra ``pact serve backbone`` options (e.g. ``--threads 1``). ``quic`` (with ``security``):
    the router also takes QUIC on the same port number (UDP)."""
    return StackPlan(
        bundle,
        endpoint(port, secure=security is not None),
        heads,
        heads_together,
        metrics_port=free_port(),  # never the default 9464
        gateway_port=None,
        backbone_args=backbone_args,
        monitor_args=("--rate-hz", str(rate_hz)),
        listen_ephemeral=True,
        security=security,
        router_also=(f"quic/localhost:{port}",) if quic and security is not None else (),
    )


def wait_for_pipeline(
    group: ServiceGroup,
    port: int,
    topics: tuple[str, ...],
    timeout_s: float = READY_TIMEOUT_S,
    image_size: int | None = None,
    security: Path | None = None,
) -> None:
    """Publish probe scans (grey ``image_size`` frames for an rgb model) until one probe's replies
    on every topic come back (the probe robot's window then expires on the server like any
    silent robot's)."""
    from sim.sensor import NUM_BEAMS

    ranges = np.full(NUM_BEAMS, 4.0, dtype=np.float32)
    grey = None if image_size is None else np.full((image_size, image_size, 3), 128, np.uint8)
    seq = 0
    with PactClient("probe", join_options(port, security), outputs=topics) as probe:

        def answered() -> bool:
            nonlocal seq
            if grey is None:
                probe.publish_scan(seq, ranges, 0.0)
            else:
                probe.publish_image(image_message(seq, grey, None if seq == 0 else 0, "png"))
            ok = all(probe.wait(t, seq, 0.25) is not None for t in topics)
            seq += 1
            return ok

        group.wait_until(answered, timeout_s, f"replies on {', '.join(topics)} from the pipeline", poll_s=0.0)


@contextlib.contextmanager
def serving(
    bundle: Path,
    log_dir: Path,
    rate_hz: float = 13.0,
    heads: tuple[str, ...] = HEAD_KINDS,
    backbone_args: tuple[str, ...] = (),
    nice: int = 0,
    image_size: int | None = None,
    heads_together: bool = False,
    security: Path | None = None,
    quic: bool = False,
) -> Iterator[tuple[ServiceGroup, int]]:
    """Start backbone, ``heads`` (in one process with ``heads_together``) and monitor (at
    scheduling priority ``nice``); yield (the service group, the hub's port) once the pipeline
    answers (``image_size``: the bundle is an rgb model taking frames of that side); stop
    everything on exit, however the block ends. ``quic``: see :func:`stack_plan`."""
    port = free_port()
    with ServiceGroup(log_dir, nice=nice) as group:
        plan = stack_plan(bundle, port, rate_hz, heads, backbone_args, heads_together, security, quic)
        for name, command in plan.commands().items():
            group.start(name, command)
        topics = tuple(HEAD_OUTPUT_TOPICS[h] for h in heads)
        wait_for_pipeline(group, port, topics, image_size=image_size, security=security)
        yield group, port


def open_peer(port: int, security: Path | None = None):
    """A Zenoh session joined to the stack on ``port`` (with ``security``: as the probe robot)."""
    return open_session(join_options(port, security))
