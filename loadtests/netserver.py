"""The server host of the network test bed: the secure stack and the link relay, in one namespace.

    ip netns exec NS python -m loadtests.netserver --bundle B --security DIR --links LINKS.json --logs DIR

Runs what docs/deploy.md deploys on a server (router with the per-robot access control, over
mTLS; backbone, heads, monitor, gateway) through :func:`clients.stack.serving`, then the relay
(loadtests/netrelay.py) on every robot link's server end, forwarding to the router (a link
with no added delay is forwarded by the kernel instead). Prints
``ready`` once a probe robot on the host is answered, and serves until SIGTERM. With
``--backbone-elsewhere`` the backbone is left to a host of its own (``ready``: the router
listens), and ``--control`` takes the relay's delay spikes (loadtests/chaos_links.py).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import socket
import sys
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

from clients.stack import free_port, serving, stack_plan
from loadtests.netbed import run
from loadtests.netrelay import ZENOH_PORT, Link, start_in_thread
from server.launch import heads_together_by_default
from server.process import stop_event_on_signals, wait_until_stopped
from server.protocol import HEAD_KINDS
from server.supervisor import ServiceGroup
from sim.sensor import SCAN_RATE_HZ


def forward_direct(links: list[Link], router_port: int) -> None:
    """Links with no added delay reach the router through the kernel (a DNAT to its loopback
    port), not through the relay: no user-space buffer between a narrow link and the router."""
    if not links:
        return
    run(["sysctl", "-qw", "net.ipv4.conf.all.route_localnet=1"])
    rules = [
        f"ip daddr {link.address} {proto} dport {ZENOH_PORT} dnat to 127.0.0.1:{router_port}"
        for link in links
        for proto in ("tcp", "udp")  # TLS, and QUIC on the same port number
    ]
    body = "".join(f"    {rule}\n" for rule in rules)
    chain = f"  chain pre {{\n    type nat hook prerouting priority -100;\n{body}  }}\n"
    run(["nft", "-f", "-"], stdin=f"table ip pactnb_direct {{\n{chain}}}\n")


@contextlib.contextmanager
def serving_without_backbone(bundle: Path, logs: Path, security: Path) -> Iterator[tuple[ServiceGroup, int]]:
    """The server host of a split deployment: router, heads, monitor, the backbone on a host
    of its own (loadtests/chaos_links.py starts it there); yields once the router listens."""
    port = free_port()
    with ServiceGroup(logs) as group:
        plan = stack_plan(bundle, port, SCAN_RATE_HZ, HEAD_KINDS, (), heads_together_by_default(), security, True)
        for name, command in plan.commands().items():
            if name != "backbone":
                group.start(name, command)
        group.wait_until(lambda: _listening(port), 60, "the router")
        yield group, port


def _listening(port: int) -> bool:
    with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.5):
        return True
    return False


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bundle", type=Path, required=True)
    parser.add_argument("--security", type=Path, required=True, help="a `pact security init` directory")
    parser.add_argument("--links", type=Path, required=True, help="JSON list of {address, rtt_ms, jitter_ms}")
    parser.add_argument("--logs", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0, help="the relay's jitter draws")
    parser.add_argument("--control", type=Path, help="a Unix socket path the relay takes delay spikes on")
    parser.add_argument("--backbone-elsewhere", action="store_true", help="no backbone here: it runs on its own host")
    args = parser.parse_args(argv)
    links = [Link(**link) for link in json.loads(args.links.read_text())]
    stop = stop_event_on_signals((signal.SIGTERM,))
    together = heads_together_by_default()
    if args.backbone_elsewhere:
        stack = serving_without_backbone(args.bundle, args.logs, args.security)
    else:
        stack = serving(args.bundle, args.logs, security=args.security, heads_together=together, quic=True)
    with stack as (group, port):
        plan = stack_plan(args.bundle, port, SCAN_RATE_HZ, HEAD_KINDS, (), together, args.security, True)
        group.start("gateway", replace(plan, gateway_port=free_port()).command("gateway"))  # for tooling, as deployed
        start_in_thread(links, ("127.0.0.1", port), args.seed, args.control)
        forward_direct([link for link in links if not link.relayed], port)
        print("ready", flush=True)
        wait_until_stopped(stop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
