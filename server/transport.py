"""One way to build a Zenoh config and open a session, shared by every process and test.

Modes (docs/design.md#zenoh):
- ``peer`` (default): explicit ``listen``/``connect`` endpoints, multicast scouting off. On one
  machine the backbone listens on a known endpoint (``DEFAULT_ENDPOINT``) and every other
  process connects to it and listens on an ephemeral loopback port; gossip scouting (on by
  default, separate from multicast) tells the peers about each other, so heads reach robots
  directly without a router.
- ``client``: connect to a router (``connect`` endpoints); nothing is listened on.
- ``router``: a Python process can be the router for multi-host deployments.

A Zenoh config file (``--zenoh-config FILE`` or the ``ZENOH_CONFIG`` environment variable, any
Zenoh 1.x JSON5 config: TLS, access control, ...) is merged in this order, later wins:
the embedded defaults above < the file < explicit flags (``mode``, ``listen``, ``connect``).
An embedded default applies only where the file leaves the key unset. ``pact security init``
writes such files (docs/security.md).

Shared memory: Zenoh 1.x by default copies every payload over 3 kB into a 16 MiB shared-memory
pool of the publishing process (``transport/shared_memory/transport_optimization``), and each
subscriber on the host maps that pool. PACT's messages are a few kB, so the copy saves nothing
that matters, while the pool adds up to 17 MiB to the resident memory of a mapping head (its
4 kB maps) and of everyone who receives them. It is off unless the file configures
``transport/shared_memory``.

Zenoh's runtime does not survive ``fork()``: open sessions in the process that uses them
(``pact up`` starts subprocesses, never forks a process that already holds a session).
"""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal, NoReturn

if TYPE_CHECKING:
    import zenoh

Mode = Literal["peer", "client", "router"]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
EPHEMERAL_ENDPOINT = "tcp/127.0.0.1:0"
CONFIG_ENV = "ZENOH_CONFIG"  # Zenoh's own name for it (zenoh.Config.from_env)
RECONNECT = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}


@dataclass
class ZenohOptions:
    """What a process needs to join the PACT Zenoh network (the CLI's --mode/--listen/--connect
    and --zenoh-config). ``mode`` None: the config file's, or peer."""

    mode: Mode | None = None
    listen: Sequence[str] = field(default_factory=list)
    connect: Sequence[str] = field(default_factory=list)
    # Client mode only: how long opening the session waits for the router (None = until it is
    # up, so a server started before its router waits instead of exiting).
    router_timeout_s: float | None = None
    # None: $ZENOH_CONFIG when set, else none (the embedded defaults alone).
    config_file: Path | None = None

    def config(self) -> zenoh.Config:
        return zenoh_config(
            self.mode,
            listen=self.listen,
            connect=self.connect,
            router_timeout_s=self.router_timeout_s,
            config_file=self.config_file,
        )


# Zenoh link protocols that authenticate and encrypt, or never leave the machine.
PROTECTED_PROTOCOLS = ("tls", "quic", "unixsock-stream", "unixpipe", "vsock")
INSECURE_HELP = (
    "Allow plain (unauthenticated, unencrypted) Zenoh listening beyond loopback; on a LAN use the secure "
    "deployment instead (pact security init, docs/security.md)."
)


def endpoint_host(endpoint: str) -> str:
    """The host of a Zenoh endpoint: ``tls/pact-router:7447#...`` -> ``pact-router``, ``[::1]`` -> ``::1``."""
    address = endpoint.partition("/")[2]
    return address.split("#")[0].split("?")[0].rsplit(":", 1)[0].strip("[]")


def plain_beyond_loopback(endpoints: Sequence[str]) -> list[str]:
    """The endpoints that take plain Zenoh from other machines: any but a TLS/QUIC (or local)
    link on an address other than loopback, ``0.0.0.0`` and ``[::]`` included."""
    exposed = []
    for endpoint in endpoints:
        protocol, host = endpoint.partition("/")[0], endpoint_host(endpoint)
        if protocol in PROTECTED_PROTOCOLS or host in ("localhost", "::1") or host.startswith("127."):
            continue
        exposed.append(endpoint)
    return exposed


def check_exposure(options: ZenohOptions, insecure: bool) -> None:
    """Refuse (SystemExit, one line) to listen with plain Zenoh beyond loopback unless
    ``insecure``: there anyone on the network may publish any robot's scans and read its outputs."""
    if insecure:
        return
    conf = options.config()
    listen = _file_value(conf, "listen/endpoints")
    if isinstance(listen, dict):  # unset: Zenoh's per-mode default, which is every interface
        listen = listen.get(_file_value(conf, "mode"), [])
    exposed = plain_beyond_loopback(listen or [])
    if exposed:
        raise SystemExit(
            f"error: {', '.join(exposed)} would take plain Zenoh from any machine on the network (no authentication, "
            "no encryption); listen on 127.0.0.1, use the secure deployment (pact security init, docs/security.md), "
            "or pass --insecure"
        )


def config_file_in_effect(config_file: Path | str | None = None) -> Path | None:
    """The config file a session will read: the one given, else ``$ZENOH_CONFIG``, else none."""
    path = config_file or os.environ.get(CONFIG_ENV)
    return Path(path) if path else None


def _file_value(conf: zenoh.Config, key: str) -> object:
    """What the file set at ``key`` (None when it left the key unset)."""
    return json.loads(conf.get_json(key))


def zenoh_config(
    mode: Mode | None = None,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    router_timeout_s: float | None = None,
    config_file: Path | str | None = None,
) -> zenoh.Config:
    """A Zenoh config: embedded defaults < config file < explicit arguments (module docstring).

    Peer mode with no listen endpoint given (by argument or file) listens on an ephemeral
    loopback port, never Zenoh's every-interface default, and with no endpoint at all connects
    to ``DEFAULT_ENDPOINT``: what every process except the backbone wants locally.
    """
    import zenoh

    path = config_file_in_effect(config_file)
    conf = zenoh.Config.from_file(str(path)) if path else zenoh.Config()
    mode = mode or _file_value(conf, "mode") or "peer"
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router, got {mode!r}")
    # An unset listen/endpoints reads as Zenoh's per-mode default (a map), not a list; a client
    # listens on nothing (e.g. a health probe with the router's own config).
    file_listen = _file_value(conf, "listen/endpoints")
    listen = list(listen) or (file_listen if isinstance(file_listen, list) and mode != "client" else [])
    connect = list(connect) or list(_file_value(conf, "connect/endpoints") or [])
    if mode == "peer" and not listen:  # never Zenoh's peer default, tcp/[::]:0 on every interface
        listen, connect = [EPHEMERAL_ENDPOINT], connect or [DEFAULT_ENDPOINT]
    if mode == "client" and not connect:
        connect = [DEFAULT_ENDPOINT]
    if mode == "client" and listen:
        raise ValueError("a client-mode session cannot listen; use peer or router mode")
    conf.insert_json5("mode", json.dumps(mode))
    if _file_value(conf, "scouting/multicast/enabled") is None:
        conf.insert_json5("scouting/multicast/enabled", "false")
    # Zenoh reports its defaults for an unset shared_memory section, so what the file says is read
    # from the file itself.
    if path is None or "shared_memory" not in path.read_text():
        conf.insert_json5("transport/shared_memory/transport_optimization/enabled", "false")
    # A peer whose hub restarts (the backbone under `pact up`) reconnects 0.1 s after, then at most
    # every second, instead of Zenoh's 1 s doubling to 4 s: a restarted backbone is back in ~1 s.
    if _file_value(conf, "connect/retry") is None:
        conf.insert_json5("connect/retry", json.dumps(RECONNECT))
    if listen or (mode == "client" and isinstance(file_listen, list)):
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    # Zenoh's client default is to fail at once when no router answers.
    if mode == "client" and (router_timeout_s is not None or _file_value(conf, "connect/timeout_ms") is None):
        timeout_ms = -1 if router_timeout_s is None else int(router_timeout_s * 1000)
        conf.insert_json5("connect/timeout_ms", json.dumps(timeout_ms))
    return conf


def open_session(options: ZenohOptions | None = None) -> zenoh.Session:
    import zenoh

    return zenoh.open((options or ZenohOptions()).config())


CLOSE_WITHIN_S = 5.0


def close_and_exit(session: zenoh.Session, within_s: float = CLOSE_WITHIN_S) -> NoReturn:
    """End a server process: close its Zenoh session (``close_within``), then ``end_process``.
    Call it in the ``finally`` of the server's run."""
    close_within(session, within_s)
    end_process()


def close_within(session: zenoh.Session, within_s: float = CLOSE_WITHIN_S) -> None:
    """Close ``session``, waiting at most ``within_s``: ``Session.close`` can wait on a link it
    is still re-establishing, and a server told to stop must stop."""
    closer = threading.Thread(target=session.close, name="zenoh-close", daemon=True)
    closer.start()
    closer.join(within_s)
    if closer.is_alive():
        logging.getLogger("pact.server").warning("zenoh session still closing after %.1f s; exiting", within_s)


def end_process() -> NoReturn:
    """Exit now, without waiting for other threads: zenoh-python runs callbacks on non-daemon
    threads that can outlive a closed session, and interpreter exit waits for them for ever
    (seen in CI and here: heads and a monitor stuck in ``threading._shutdown`` after their
    backbone was killed and restarted). The code is 0, or 1 with the traceback printed when an
    exception is on its way out (called in a ``finally`` of a run that failed)."""
    failed = sys.exc_info()[1]
    if failed is not None and not isinstance(failed, SystemExit):
        traceback.print_exception(failed)
    code = failed.code if isinstance(failed, SystemExit) and isinstance(failed.code, int) else int(failed is not None)
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


# How each kind of message travels (docs/deploy.md, "How each message travels"; measured with
# loadtests/network.py):
# kind -> (congestion control, priority). Zenoh keeps a queue per priority on every link, and a
# router forwards a message with the congestion control it was published with.
# - A scan or frame that cannot leave the robot now is stale by the next one: drop it rather
#   than block the robot's loop, or send old scans in a burst when a link comes back.
# - Embeddings stay inside the server: block, lose nothing.
# - Outputs cross the robot's link. Dropped, not queued, when that link is full, so no output
#   waits behind an older one; the action goes first, the map (the largest) last, so maps
#   never hold an action back on a narrow link.
QOS = {
    "scan": ("drop", "REAL_TIME"),
    "image": ("drop", "REAL_TIME"),
    "embedding": ("block", "REAL_TIME"),
    "action": ("drop", "REAL_TIME"),
    "pose": ("drop", "INTERACTIVE_HIGH"),
    "map": ("drop", "DATA"),
}


def declare_fast_publisher(session: zenoh.Session, key: str, kind: str = "embedding") -> zenoh.Publisher:
    """A publisher for latency-critical messages of ``kind`` (a key of ``QOS``). Not express:
    Zenoh's batching sends a lone message at once anyway, and under load it coalesces the puts a
    head makes for many robots into fewer writes (less CPU for heads and robots at 100 robots,
    no worse p99: docs/journal/serving.md, "Fewer, larger messages")."""
    import zenoh

    congestion, priority = QOS[kind]
    return session.declare_publisher(
        key,
        congestion_control=getattr(zenoh.CongestionControl, congestion.upper()),
        priority=getattr(zenoh.Priority, priority),
    )


# A new publisher's matching status is False until Zenoh has heard of its subscribers: at once
# between peers, one round trip through a router for a client (secure mode). Sending for this
# long after the declaration loses nothing a subscriber that was already there expects.
LEARN_SUBSCRIBERS_S = 1.0


class OnDemandPublisher:
    """A fast publisher whose message is worth building only while someone subscribes."""

    def __init__(self, session: zenoh.Session, key: str, kind: str = "embedding"):
        self.publisher = declare_fast_publisher(session, key, kind)
        self.learning_until = time.monotonic() + LEARN_SUBSCRIBERS_S

    def wanted(self) -> bool:
        """Someone subscribes (Zenoh's matching status, under a microsecond to ask), or this
        publisher is too new to know."""
        return self.publisher.matching_status.matching or time.monotonic() < self.learning_until

    def put(self, payload: bytes) -> None:
        self.publisher.put(payload)

    def undeclare(self) -> None:
        self.publisher.undeclare()
