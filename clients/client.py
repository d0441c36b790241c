"""PactClient: what a robot (or a tool) needs to talk to the PACT server over Zenoh.

A robot publishes each scan with the action it applied after the previous one, then waits for
the answers to that scan's sequence number: the action (policy head), the integrated pose
(odometry head) and the local map (mapping head). It may also follow the monitor's status.

Replies arrive on Zenoh's own threads. The callbacks here only decode and file the reply
under its sequence number (no Zenoh call, no blocking, per the Zenoh docs); waiting happens in
the caller's thread (:class:`PactClient`) or event loop (:class:`AsyncPactClient`).

    with PactClient("robot1", ZenohOptions(connect=["tcp/127.0.0.1:7447"])) as robot:
        robot.publish_scan(seq, ranges, applied_action)
        reply = robot.wait("action", seq, timeout_s=0.077)   # None when late
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from server import protocol
from server.transport import ZenohOptions, declare_fast_publisher, open_session
from sim.sensor import SCAN_RATE_HZ, BeamLayout

# A robot stops when its newest action is older than this many of its scan periods.
STALE_PERIODS = 2.0
MODEL_QUERY_TIMEOUT_S = 10.0  # how long a client waits for the backbone to say what model it serves

# Reply topic -> (head kind, decoder). The head kinds and decoders are the protocol's.
OUTPUTS = {topic: (head, protocol.DECODERS[head]) for head, topic in protocol.HEAD_OUTPUT_TOPICS.items()}


@dataclass(frozen=True)
class Reply:
    """One head output for one scan, and when this client received it (``time.time_ns``,
    the protocol's stamp clock, so ``received_ns - sent_ns`` is the end-to-end latency)."""

    topic: str  # action | pose | map
    seq: int
    message: Any  # protocol.ActionOut | PoseOut | MapOut
    received_ns: int


class _ReplyBook:
    """Replies filed by (topic, seq), newest ``keep`` per topic, and waiters woken on arrival."""

    def __init__(self, keep: int):
        self.keep = keep
        self.lock = threading.Lock()
        self.replies: dict[str, OrderedDict[int, Reply]] = {t: OrderedDict() for t in OUTPUTS}
        self.latest: dict[str, Reply | None] = dict.fromkeys(OUTPUTS)
        self.waiters: dict[tuple[str, int], list[Callable[[Reply], None]]] = {}

    def file(self, reply: Reply) -> None:
        with self.lock:
            book = self.replies[reply.topic]
            book[reply.seq] = reply
            while len(book) > self.keep:
                book.popitem(last=False)
            latest = self.latest[reply.topic]
            if latest is None or reply.seq >= latest.seq:
                self.latest[reply.topic] = reply
            waiters = self.waiters.pop((reply.topic, reply.seq), [])
        for wake in waiters:
            wake(reply)

    def get_or_wait(self, topic: str, seq: int, wake: Callable[[Reply], None]) -> Reply | None:
        """The reply if it is here; otherwise register ``wake`` for it and return None."""
        with self.lock:
            reply = self.replies[topic].get(seq)
            if reply is None:
                self.waiters.setdefault((topic, seq), []).append(wake)
            return reply

    def forget(self, topic: str, seq: int, wake: Callable[[Reply], None]) -> None:
        with self.lock:
            waiters = self.waiters.get((topic, seq), [])
            if wake in waiters:
                waiters.remove(wake)
            if not waiters:
                self.waiters.pop((topic, seq), None)

    def clear(self) -> None:
        with self.lock:
            for book in self.replies.values():
                book.clear()
            self.latest = dict.fromkeys(OUTPUTS)


def _within(payload: bytes, limit: int, what: str) -> bytes:
    """``payload``, or ProtocolError ``too_large``: the router drops an oversize message without a
    word (server/security/limits.py), so the client says it here, before sending."""
    if len(payload) > limit:
        raise protocol.ProtocolError("too_large", f"this {what} is {len(payload)} bytes; the server takes {limit}")
    return payload


class PactClient:
    """One robot's connection: publish scans, await that scan's action/pose/map, follow status.

    ``session``: share one Zenoh session between many clients (a fleet in one process);
    otherwise the client opens its own from ``options`` and closes it on :meth:`close`.
    ``outputs``: the reply topics to subscribe to (each costs the heads a delivery).
    ``on_reply``: called with every reply as it is filed, on a Zenoh thread (for code that acts
    on replies as they come, such as the ROS bridge; it must return quickly and not call Zenoh).
    ``on_rejected``: called the same way with (topic, error) for a reply that does not decode, a
    non-finite action among them (``protocol.check_finite``): the bridge stops the base on one.
    ``deadline_s``: how old (since its scan) the newest action may be before :meth:`command`
    says stop; None: ``STALE_PERIODS`` periods of this robot's own scans.
    """

    def __init__(
        self,
        robot_id: str,
        options: ZenohOptions | None = None,
        *,
        session: Any = None,
        outputs: tuple[str, ...] = ("action", "pose", "map"),
        geometry: BeamLayout | None = None,
        keep: int = 256,
        on_reply: Callable[[Reply], None] | None = None,
        on_rejected: Callable[[str, protocol.ProtocolError], None] | None = None,
        deadline_s: float | None = None,
    ):
        self.robot_id = protocol.check_robot_id(robot_id)
        unknown = set(outputs) - set(OUTPUTS)
        if unknown:
            raise ValueError(f"unknown outputs {sorted(unknown)}; choose from {sorted(OUTPUTS)}")
        self.geometry = geometry or BeamLayout.default()
        self._own_session = session is None
        self.session = open_session(options) if session is None else session
        self._book = _ReplyBook(keep)
        self._on_reply = on_reply
        self._on_rejected = on_rejected
        self.errors: list[protocol.ErrorMsg] = []
        self.decode_failures = 0
        self.status: dict[str, Any] | None = None
        self._status_callbacks: list[Callable[[dict[str, Any]], None]] = []
        self._status_sub = None
        self._scan_pub = declare_fast_publisher(self.session, protocol.scan_key(robot_id), "scan")
        self._image_pub = None  # declared by the first publish_image (rgb robots)
        self._reset_pose: tuple[float, float, float] | None = None  # carried by the next scan
        self._deadline_s = deadline_s
        self._sent_ns: deque[int] = deque(maxlen=16)  # when the newest scans went out: their period
        self._outputs: dict[str, Any] = {}  # reply topic -> its subscriber
        for topic in outputs:
            self.follow(topic)
        self._error_sub = self.session.declare_subscriber(protocol.error_key(robot_id), self._on_error)

    # -- Zenoh callbacks: decode, file, return. -------------------------------------------------

    def _on_output(self, topic: str) -> Callable[[Any], None]:
        decode = OUTPUTS[topic][1]

        def callback(sample: Any) -> None:
            received = protocol.now_ns()
            try:
                message = decode(sample.payload.to_bytes())
            except protocol.ProtocolError as err:
                self.decode_failures += 1
                if self._on_rejected is not None:
                    self._on_rejected(topic, err)
                return
            reply = Reply(topic, message.seq, message, received)
            self._book.file(reply)
            if self._on_reply is not None:
                self._on_reply(reply)

        return callback

    def _on_error(self, sample: Any) -> None:
        try:
            self.errors.append(protocol.decode_error(sample.payload.to_bytes()))
        except protocol.ProtocolError:
            self.decode_failures += 1
        del self.errors[:-100]

    def _on_status(self, sample: Any) -> None:
        try:
            status = protocol.decode_status(sample.payload.to_bytes())
        except protocol.ProtocolError:
            self.decode_failures += 1
            return
        self.status = status
        for callback in self._status_callbacks:
            callback(status)

    def follow(self, topic: str, on: bool = True) -> None:
        """Subscribe to (or, with ``on`` False, drop) one reply topic while running: a reply nobody
        reads costs its head a delivery and this process a decode."""
        if topic not in OUTPUTS:
            raise ValueError(f"unknown output {topic!r}; choose from {sorted(OUTPUTS)}")
        if on and topic not in self._outputs:
            key = protocol.robot_key(self.robot_id, topic)
            self._outputs[topic] = self.session.declare_subscriber(key, self._on_output(topic))
        elif not on and topic in self._outputs:
            self._outputs.pop(topic).undeclare()

    # -- Robot side. ----------------------------------------------------------------------------

    def served(self) -> bool:
        """A backbone subscribes to this robot's scans now (Zenoh's matching status): when False,
        a scan published now reaches no one."""
        return self._scan_pub.matching_status.matching

    def wait_served(self, timeout_s: float) -> bool:
        """Until a backbone subscribes to this robot's scans (True) or ``timeout_s`` passes: a
        robot starting beside the server publishes its first scan into a live pipeline."""
        matched = threading.Event()
        listener = self._scan_pub.declare_matching_listener(lambda status: status.matching and matched.set())
        try:
            return self.served() or matched.wait(timeout_s)
        finally:
            listener.undeclare()

    def served_config(self, timeout_s: float) -> dict[str, Any] | None:
        """The served model's config (the backbone's bundle manifest), None when no backbone
        answers within ``timeout_s``: what a robot must send (its beams, its action width)."""
        for reply in self.session.get(protocol.BACKBONE_MODEL_KEY, timeout=timeout_s):
            if reply.ok is not None:
                return protocol.decode_status(reply.ok.payload.to_bytes())["manifest"]["config"]
        return None

    def publish_scan(
        self, seq: int, ranges: np.ndarray, applied_action: np.ndarray | float | None, stamp_ns: int | None = None
    ) -> int:
        """Publish scan ``seq`` with the action applied after the previous scan (None: none sent,
        a robot commanded otherwise than the model acts); returns sent_ns. After :meth:`reset`
        this scan carries the reset (and starts the new trajectory)."""
        sent = protocol.now_ns()
        g = self.geometry
        scan = protocol.Scan(
            seq=seq,
            stamp_ns=stamp_ns or sent,
            angle_min=g.angle_min,
            angle_increment=g.angle_increment,
            range_min=g.range_min,
            range_max=g.range_max,
            ranges=np.asarray(ranges, dtype=np.float32),
            action=np.zeros(0, np.float32)
            if applied_action is None
            else np.atleast_1d(np.asarray(applied_action, dtype=np.float32)),
            sent_ns=sent,
            reset_pose=self._reset_pose,
        )
        self._scan_pub.put(_within(protocol.encode_scan(scan), protocol.MAX_SCAN_BYTES, "scan"))
        self._reset_pose = None
        self._sent_ns.append(sent)
        return sent

    def publish_image(self, image: protocol.Image) -> int:
        """Publish a camera frame (``protocol.image_message(seq, pixels, applied_action_index)``)
        for an rgb model; returns sent_ns. After :meth:`reset` it carries the reset, as a scan does."""
        if self._image_pub is None:
            self._image_pub = declare_fast_publisher(self.session, protocol.image_key(self.robot_id), "image")
        sent = protocol.now_ns()
        reset_pose = self._reset_pose if self._reset_pose is not None else image.reset_pose
        payload = protocol.encode_image(replace(image, sent_ns=sent, reset_pose=reset_pose))
        self._image_pub.put(_within(payload, protocol.MAX_IMAGE_BYTES, "image"))
        self._reset_pose = None
        self._sent_ns.append(sent)
        return sent

    def reset(self, pose: tuple[float, float, float] = (0.0, 0.0, 0.0), forget: bool = True) -> None:
        """Start a new trajectory with the next scan: the backbone starts a new window with it and
        odometry restarts at ``pose``. The reset travels inside that scan, so it can never reach
        the server after it (a control message would: Zenoh orders per publisher only). With
        ``forget`` the replies filed so far are dropped (do that when sequence numbers restart;
        keep them when they keep counting up)."""
        self._reset_pose = tuple(float(v) for v in pose)
        if forget:
            self._book.clear()

    def wait(self, topic: str, seq: int, timeout_s: float) -> Reply | None:
        """Block until the ``topic`` reply to scan ``seq`` arrives; None after ``timeout_s``."""
        arrived = threading.Event()
        box: list[Reply] = []

        def wake(reply: Reply) -> None:
            box.append(reply)
            arrived.set()

        reply = self._book.get_or_wait(topic, seq, wake)
        if reply is not None:
            return reply
        if arrived.wait(timeout_s):
            return box[0]
        self._book.forget(topic, seq, wake)
        return box[0] if box else None

    def latest(self, topic: str) -> Reply | None:
        """The newest reply on ``topic`` (by sequence number), whatever scan it answers."""
        return self._book.latest[topic]

    def action_deadline_s(self) -> float:
        """How old the newest action may be before the robot must stop: ``deadline_s``, else
        ``STALE_PERIODS`` of this robot's scan period (the median gap of its newest scans; the
        simulator's rate until it has sent two)."""
        if self._deadline_s is not None:
            return self._deadline_s
        sent = list(self._sent_ns)
        period_s = float(np.median(np.diff(sent))) / 1e9 if len(sent) > 1 else 1.0 / SCAN_RATE_HZ
        return STALE_PERIODS * period_s

    def action_age_s(self, now_ns: int | None = None) -> float | None:
        """The age of the newest action: since the scan it answers was taken (its stamp), so
        network and server delays both count. None before the first action."""
        newest = self.latest("action")
        if newest is None:
            return None
        return ((now_ns or protocol.now_ns()) - newest.message.stamp_ns) / 1e9

    def stale_at_ns(self) -> int | None:
        """When the newest action goes stale (``time.time_ns``), for a control loop that wakes
        then to stop the base; None before the first action."""
        newest = self.latest("action")
        if newest is None:
            return None
        return newest.message.stamp_ns + int(self.action_deadline_s() * 1e9)

    def command(self, now_ns: int | None = None) -> protocol.ActionOut | None:
        """The action to apply now: the newest, while it is fresh (:meth:`action_deadline_s`);
        None when it is stale or there is none, and the robot must stop. It drives again by
        itself with the first fresh action after a stall."""
        age = self.action_age_s(now_ns)
        if age is None or age > self.action_deadline_s():
            return None
        return self.latest("action").message

    def replies(self, topic: str) -> dict[int, Reply]:
        """A copy of the kept replies on ``topic`` by sequence number (the newest ``keep``)."""
        with self._book.lock:
            return dict(self._book.replies[topic])

    # -- Monitor. ------------------------------------------------------------------------------

    def follow_status(self, callback: Callable[[dict[str, Any]], None] | None = None) -> None:
        """Subscribe to ``pact/monitor/status``; :attr:`status` holds the newest. ``callback``
        runs on a Zenoh thread: it must return quickly and must not call Zenoh."""
        if callback is not None:
            self._status_callbacks.append(callback)
        if self._status_sub is None:
            self._status_sub = self.session.declare_subscriber(protocol.MONITOR_STATUS_KEY, self._on_status)

    def robot_status(self) -> dict[str, Any] | None:
        """This robot's entry of the newest monitor status (rates, misses, stage percentiles)."""
        return (self.status or {}).get("robots", {}).get(self.robot_id)

    # -- Lifetime. -----------------------------------------------------------------------------

    def close(self) -> None:
        for sub in [*self._outputs.values(), self._error_sub, self._status_sub]:
            if sub is not None:
                sub.undeclare()
        self._scan_pub.undeclare()
        if self._image_pub is not None:
            self._image_pub.undeclare()
        if self._own_session:
            self.session.close()

    def __enter__(self) -> PactClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AsyncPactClient:
    """The same client for asyncio code: ``await robot.wait("action", seq, 0.077)``.

    Publishing does not block (Zenoh puts are quick), so only waiting is a coroutine. Replies
    reach the loop through ``call_soon_threadsafe``.
    """

    def __init__(self, robot_id: str, options: ZenohOptions | None = None, **kwargs: Any):
        self.sync = PactClient(robot_id, options, **kwargs)
        self.publish_scan = self.sync.publish_scan
        self.reset = self.sync.reset
        self.latest = self.sync.latest
        self.replies = self.sync.replies
        self.follow_status = self.sync.follow_status
        self.robot_status = self.sync.robot_status

    async def wait(self, topic: str, seq: int, timeout_s: float) -> Reply | None:
        loop = asyncio.get_running_loop()
        future: asyncio.Future[Reply] = loop.create_future()

        def wake(reply: Reply) -> None:
            loop.call_soon_threadsafe(lambda: future.done() or future.set_result(reply))

        reply = self.sync._book.get_or_wait(topic, seq, wake)
        if reply is not None:
            return reply
        try:
            return await asyncio.wait_for(future, timeout_s)
        except TimeoutError:
            self.sync._book.forget(topic, seq, wake)
            return None

    async def status_updates(self):
        """Yield each monitor status as it arrives (subscribes on first use; only the newest
        is kept when the consumer falls behind)."""
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue[dict[str, Any]] = asyncio.Queue(maxsize=1)

        def put_newest(status: dict[str, Any]) -> None:
            if queue.full():
                queue.get_nowait()
            queue.put_nowait(status)

        self.follow_status(lambda status: loop.call_soon_threadsafe(put_newest, status))
        while True:
            yield await queue.get()

    def close(self) -> None:
        self.sync.close()

    async def __aenter__(self) -> AsyncPactClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()


def wait_all(client: PactClient, seq: int, topics: tuple[str, ...], timeout_s: float) -> dict[str, Reply | None]:
    """Wait for several topics' replies to one scan within one shared deadline."""
    deadline = time.monotonic() + timeout_s
    return {t: client.wait(t, seq, max(0.0, deadline - time.monotonic())) for t in topics}
