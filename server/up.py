"""`pact up`: backbone, heads, monitor and gateway on one machine, supervised.

Each server is its own ``pact serve ...`` process (:class:`server.launch.StackPlan` builds the
command lines; a Zenoh session must be opened after any fork, so nothing here opens one). The
backbone listens on the one known endpoint and the rest connect to it in peer mode: no router.

A child that exits on its own is restarted with a backoff and a restart budget
(:class:`server.supervisor.RestartPolicy`); its peers reconnect by themselves, and the monitor
sees its liveliness token go and come back. Ctrl-C or SIGTERM stops every child (SIGTERM, a
grace period, then SIGKILL of its process group); children also get SIGTERM from the kernel if
this process dies (PR_SET_PDEATHSIG), so nothing is orphaned.
"""

from __future__ import annotations

import logging
import threading
import time

from server.launch import StackPlan
from server.supervisor import RestartPolicy, ServiceGroup

log = logging.getLogger("pact.server.up")


def run_up(plan: StackPlan, stop: threading.Event, policy: RestartPolicy = RestartPolicy()) -> int:
    """Start everything, supervise until ``stop``, stop everything. Returns 0 on a requested stop,
    1 when a child exited and was not restarted (``--restart never``, or its budget spent)."""
    with ServiceGroup(None, grace_s=10.0) as group:
        for name, command in plan.commands().items():
            log.info("started %s (pid %d)", name, group.start(name, command).process.pid)
            if name == plan.names()[0]:
                time.sleep(0.5)  # let the hub (the backbone, or the router) bind before the others connect
        return group.supervise(stop, policy)
