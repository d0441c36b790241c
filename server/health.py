"""Health check for one serving process, seen the way the rest of the system sees it.

A process is healthy when its liveliness token is visible on the Zenoh network it joined: that
proves the process runs, its session is connected (through the router, in a deployment) and it
has not stopped. Instance ids start with ``<role>-<hostname>-`` (server.process.instance_id), so
a container's HEALTHCHECK asks for its own instances, not just any replica of the role.
"""

from __future__ import annotations

import dataclasses
import socket

from server import protocol as p
from server.process import host_chunk
from server.transport import ZenohOptions, open_session


def live_instances(options: ZenohOptions, role: str, timeout_s: float = 2.0) -> list[str]:
    """Instance ids of ``role`` (``backbone``, ``head/policy``, ``monitor``, ``gateway``, ``router``)."""
    import zenoh

    try:
        session = open_session(dataclasses.replace(options, router_timeout_s=timeout_s))
    except zenoh.ZError:  # nothing answers at the endpoint: no router, so nothing is alive
        return []
    try:
        replies = session.liveliness().get(p.liveliness_selector(role), timeout=timeout_s)
        return sorted(p.instance_from_liveliness_key(r.ok.key_expr) for r in replies if r.ok is not None)
    finally:
        session.close()


def is_healthy(options: ZenohOptions, role: str, *, this_host: bool = True, timeout_s: float = 2.0) -> bool:
    """True when an instance of ``role`` is alive (on this host, when ``this_host``)."""
    instances = live_instances(options, role, timeout_s)
    if not this_host:
        return bool(instances)
    prefix = f"{role.rsplit('/', 1)[-1]}-{host_chunk(socket.gethostname())}-"
    return any(instance.startswith(prefix) for instance in instances)
