"""The server host of the network test bed: the secure stack and the link relay, in one namespace.

    ip netns exec NS python -m loadtests.netserver --bundle B --security DIR --links LINKS.json --logs DIR

Runs what docs/deploy.md deploys on a server (router with the per-robot access control, over
mTLS; backbone, heads, monitor) through :func:`clients.stack.serving`, then the relay
(loadtests/netrelay.py) on every robot link's server end, forwarding to the router. Prints
``ready`` once a probe robot on the host is answered, and serves until SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

from clients.stack import serving
from loadtests.netrelay import Link, start_in_thread
from server.launch import heads_together_by_default


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bundle", type=Path, required=True)
    parser.add_argument("--security", type=Path, required=True, help="a `pact security init` directory")
    parser.add_argument("--links", type=Path, required=True, help="JSON list of {address, rtt_ms, jitter_ms}")
    parser.add_argument("--logs", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0, help="the relay's jitter draws")
    args = parser.parse_args(argv)
    links = [Link(**link) for link in json.loads(args.links.read_text())]
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    together = heads_together_by_default()
    with serving(args.bundle, args.logs, security=args.security, heads_together=together) as (_, port):
        start_in_thread(links, ("localhost", port), args.seed)
        print("ready", flush=True)
        stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
