"""`pact up`: backbone, the three heads, monitor and gateway on one machine, as subprocesses.

Each server is its own ``pact serve ...`` process (a Zenoh session must be opened after any
fork, so nothing here opens one). The backbone listens on the one known endpoint and the rest
connect to it in peer mode: no router. Ctrl-C or SIGTERM sends SIGTERM to every child, waits,
then SIGKILLs what is left; children also get SIGTERM from the kernel if this process dies
(PR_SET_PDEATHSIG), so nothing is orphaned.
"""

from __future__ import annotations

import logging
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from server.process import die_with_parent
from server.protocol import HEAD_KINDS

log = logging.getLogger("pact.server.up")


def commands(
    bundle: Path,
    endpoint: str,
    gateway_port: int,
    metrics_port: int,
    backbone_args: list[str],
    heads_together: bool = False,
) -> dict[str, list[str]]:
    """The command line of every process ``pact up`` starts, by name (``heads_together``: the
    three heads as one process)."""
    pact = [sys.executable, "-m", "pact", "serve"]
    peer = ["--connect", endpoint]
    out = {"backbone": [*pact, "backbone", "--bundle", str(bundle), "--listen", endpoint, *backbone_args]}
    heads = {"heads": HEAD_KINDS} if heads_together else {head: (head,) for head in HEAD_KINDS}
    for name, kinds in heads.items():
        out[name] = [*pact, "head", *kinds, "--bundle", str(bundle), *peer]
    out["monitor"] = [*pact, "monitor", "--metrics-port", str(metrics_port), *peer]
    out["gateway"] = [*pact, "gateway", "--port", str(gateway_port), *peer]
    return out


def run_up(
    bundle: Path,
    endpoint: str,
    gateway_port: int,
    metrics_port: int,
    backbone_args: list[str],
    stop: threading.Event,
    heads_together: bool = False,
) -> int:
    """Start everything, wait for ``stop`` or a child's death, stop everything. Returns 0 on a
    requested stop, 1 if a child died on its own."""
    children: dict[str, subprocess.Popen] = {}
    code = 0
    try:
        argvs = commands(bundle, endpoint, gateway_port, metrics_port, backbone_args, heads_together)
        for name, argv in argvs.items():
            children[name] = subprocess.Popen(argv, preexec_fn=die_with_parent)
            log.info("started %s (pid %d)", name, children[name].pid)
            if name == "backbone":
                time.sleep(0.5)  # let it bind the endpoint before the others connect
        while not stop.wait(0.5):
            dead = {n: c.returncode for n, c in children.items() if c.poll() is not None}
            if dead:
                log.error("stopping everything: %s exited", ", ".join(f"{n} (code {c})" for n, c in dead.items()))
                code = 1
                break
    finally:
        stop_all(children)
    return code


def stop_all(children: dict[str, subprocess.Popen], grace_s: float = 10.0) -> None:
    for child in children.values():
        if child.poll() is None:
            child.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for name, child in children.items():
        try:
            child.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop in %.0f s: killing it", name, grace_s)
            child.kill()
            child.wait()
