"""What every server process shares: starting up (logging, Zenoh options), stopping on
SIGINT/SIGTERM, dying with its parent, handing Zenoh callbacks' work to a queue, and
announcing itself with a liveliness token."""

from __future__ import annotations

import ctypes
import logging
import os
import queue
import re
import signal
import socket
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from server.protocol.models import ModelRef, tagged_instance

if TYPE_CHECKING:
    from server.transport import ZenohOptions

log = logging.getLogger("pact.server")

# A server process told to stop is gone within this, however its orderly stop goes: it closes
# its Zenoh session within server.transport.CLOSE_WITHIN_S (5 s) after the work in hand.
STOP_WITHIN_S = 12.0


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")


def start_server(
    mode: str | None,
    listen: Sequence[str],
    connect: Sequence[str],
    zenoh_config: Path | None,
    log_level: str,
    default_listen: list[str] | None = None,
    insecure: bool = False,
) -> tuple[ZenohOptions, threading.Event]:
    """Logging, parent-death signal and the stop event, then the Zenoh options for this process.
    ``default_listen``: where this process listens when neither a flag nor a config file says.
    Plain listening beyond loopback needs ``insecure`` (:func:`server.transport.check_exposure`)."""
    from server.transport import ZenohOptions, check_exposure, config_file_in_effect

    setup_logging(log_level)
    die_with_parent()
    if default_listen and not config_file_in_effect(zenoh_config) and mode in (None, "peer", "router"):
        if not listen and not connect:
            listen = default_listen
    options = ZenohOptions(mode=mode, listen=listen, connect=connect, config_file=zenoh_config)
    check_exposure(options, insecure)
    return options, stop_event_on_signals(exit_within_s=STOP_WITHIN_S)


def host_chunk(hostname: str) -> str:
    """``hostname`` made safe for one key-expression chunk (no ``/ * $ ? #``)."""
    return re.sub(r"[^A-Za-z0-9_.]", "_", hostname) or "host"


def instance_id(role: str, model: ModelRef | None = None) -> str:
    """A process's id in liveliness keys and outputs: ``<role>-<host>-<pid>-<random>`` (one key
    chunk), ending with ``~<tag>`` when it serves one version of a model repository
    (server/protocol/models.py). The host part lets a container's health check find its own process."""
    return tagged_instance(f"{role}-{host_chunk(socket.gethostname())}-{os.getpid()}-{uuid.uuid4().hex[:6]}", model)


def stop_event_on_signals(
    signals: Sequence[int] = (signal.SIGINT, signal.SIGTERM), exit_within_s: float | None = None
) -> threading.Event:
    """An event set by ``signals``, so the main thread can close Zenoh cleanly.

    (A Python process that exits with a Zenoh session still open can hang at interpreter exit,
    so every process closes its session in a ``finally``.) Wait on it with a timeout, as
    `wait_until_stopped` does: the handler runs only in the main thread.

    The handler sets the event from a new thread: it runs between two bytecodes of the main
    thread, which may be inside ``stop.wait`` holding the event's own lock (not reentrant).
    With ``exit_within_s`` that thread also ends the process (code 1, logged) if it is still
    alive that long after the signal: an orderly stop that hangs (in a Zenoh undeclare, say)
    must not leave a server running after its parent died (a monitor was seen alive 20 s after
    the SIGTERM its parent's death sent it).
    """
    stop = threading.Event()

    def stop_now() -> None:
        stop.set()
        if exit_within_s is not None:
            time.sleep(exit_within_s)
            log.warning("still stopping %.0f s after the signal: exiting now", exit_within_s)
            logging.shutdown()
            os._exit(1)

    def handler(signum, frame):  # noqa: ARG001 - signal handler signature
        threading.Thread(target=stop_now, name="stop-on-signal", daemon=True).start()

    for sig in signals:
        signal.signal(sig, handler)
    return stop


def wait_until_stopped(stop: threading.Event, poll_s: float = 0.2) -> None:
    """Block until ``stop`` is set, waking every ``poll_s`` seconds.

    A bare ``stop.wait()`` can sleep through SIGTERM for ever: the kernel may deliver the signal
    to one of Zenoh's threads, where the C handler only marks it pending, and Python runs the
    handler in the main thread only between bytecodes, which a main thread blocked on a lock
    with no timeout never reaches.
    """
    while not stop.wait(poll_s):
        pass


def die_with_parent() -> None:
    """Ask Linux to SIGTERM this process when its parent dies (``pact up`` killed hard: no orphans)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def release_free_heap() -> None:
    """Give the heap memory freed so far back to the system (glibc's ``malloc_trim``).

    Loading a graph frees more than it keeps (the file read for its checksum, the model proto,
    weights before prepacking), and glibc keeps freed heap for reuse: a mapping head holds
    ~10 MiB less once its graph is loaded and this has run. No-op without glibc.
    """
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


class FairQueue:
    """A bounded queue of one FIFO per flow (a robot), taken from in turn: a robot that floods
    fills only its own FIFO and then loses its own messages, while every other robot's next
    message is at most one turn per robot away. A plain queue shared by all would let one robot's
    burst fill it, and drop the next robot's scan instead.

    A drop-in for the ``queue.Queue`` calls that the callbacks below and a consumer make:
    ``put_nowait`` raises ``queue.Full`` when the item's flow holds ``per_flow`` items or the
    whole queue ``maxsize`` (only many flows at once reach that: ids a stack without ACLs lets a
    sender make up). ``flow_of(item)`` names an item's flow; one flow's items keep their order.
    """

    def __init__(self, maxsize: int, per_flow: int, flow_of: Callable[[tuple], str]) -> None:
        self.maxsize, self.per_flow, self.flow_of = maxsize, per_flow, flow_of
        self.flows: dict[str, deque] = {}  # non-empty FIFOs, in turn order
        self.size = 0
        self.ready = threading.Condition()

    def put_nowait(self, item: tuple) -> None:
        flow = self.flow_of(item)
        with self.ready:
            fifo = self.flows.get(flow)
            if self.size >= self.maxsize or (fifo is not None and len(fifo) >= self.per_flow):
                raise queue.Full
            if fifo is None:
                self.flows[flow] = fifo = deque()
            fifo.append(item)
            self.size += 1
            self.ready.notify()

    def get(self, timeout: float | None = None) -> tuple:
        with self.ready:
            if not self.ready.wait_for(lambda: self.size > 0, timeout):
                raise queue.Empty
            flow, fifo = next(iter(self.flows.items()))
            item = fifo.popleft()
            del self.flows[flow]
            if fifo:
                self.flows[flow] = fifo  # to the back of the turn
            self.size -= 1
            return item

    def get_nowait(self) -> tuple:
        return self.get(timeout=0)


def enqueue_samples(q: queue.Queue | FairQueue, kind: str) -> Callable[[Any], None]:
    """A Zenoh callback that only copies the sample out and queues it: no work in the callback.

    Items are ``(kind, key, payload bytes, received ns)``. A full queue drops the sample (the
    consumer counts it from the queue's ``dropped`` attribute) rather than stalling Zenoh.
    """
    from server.protocol import now_ns

    def callback(sample: Any) -> None:
        item = (kind, str(sample.key_expr), sample.payload.to_bytes(), now_ns())
        try:
            q.put_nowait(item)
        except queue.Full:
            q.dropped = getattr(q, "dropped", 0) + 1

    return callback


def enqueue_queries(q: queue.Queue | FairQueue, kind: str) -> Callable[[Any], None]:
    """A queryable callback that queues the query; the worker replies and then drops it. A full
    queue answers at once with no reply (dropping the query ends it: the asker gets none) and
    counts it, as for samples: a flood of queries never blocks Zenoh's thread."""
    from server.protocol import now_ns

    def callback(query: Any) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            q.put_nowait((kind, query, payload, now_ns()))
        except queue.Full:
            q.dropped = getattr(q, "dropped", 0) + 1
            query.drop()

    return callback
