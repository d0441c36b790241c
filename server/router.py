"""A Zenoh router in a Python process, for deployments across machines (docker/compose.yaml).

Robots and servers on other hosts connect to it in client mode; no zenohd binary is needed.
The router holds no PACT logic: it only routes. It announces itself with a liveliness token so
`pact serve health router` can check it like any other role.
"""

from __future__ import annotations

import logging
import threading

from server import protocol as p
from server.process import instance_id, wait_until_stopped
from server.transport import ZenohOptions, close_and_exit, open_session

log = logging.getLogger("pact.router")


def run_router(options: ZenohOptions, stop: threading.Event) -> None:
    """Route until ``stop`` is set (SIGINT/SIGTERM)."""
    session = open_session(options)
    try:
        token = session.liveliness().declare_token(p.liveliness_key("router", instance_id("router")))
        log.info("zenoh router listening on %s", ", ".join(options.listen) or "its config file's endpoints")
        wait_until_stopped(stop)
        token.undeclare()
    finally:
        close_and_exit(session)
