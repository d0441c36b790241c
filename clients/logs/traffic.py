"""A served robot's traffic, decoded from Zenoh: the subscriptions both the recorder and the live
view follow (scan, action, pose, predicted map), and each stage's latency from a head output's
stamps (server/protocol.py owns the keys, the schemas and the stamp names)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from server import protocol
from server.transport import ZenohOptions, open_session

DECODERS: dict[str, Callable[[bytes], object]] = {"scan": protocol.decode_scan} | {
    protocol.HEAD_OUTPUT_TOPICS[head]: protocol.DECODERS[head] for head in protocol.HEAD_KINDS
}


@dataclass
class Message:
    robot: str
    topic: str  # scan | action | pose | map
    value: object  # protocol.Scan | ActionOut | PoseOut | MapOut


def stage_latency_ms(stamps: dict[str, int]) -> dict[str, float]:
    """Milliseconds from the robot sending the scan to each later stamp."""
    sent = stamps.get(protocol.STAMP_SCAN_SENT)
    if sent is None:
        return {}
    return {k: (v - sent) / 1e6 for k, v in stamps.items() if k != protocol.STAMP_SCAN_SENT}


class Follower:
    """Subscribes to ``robots``' traffic (every robot when None) and hands each decoded message to
    ``on_message`` on Zenoh's callback thread; messages that do not decode are counted."""

    def __init__(self, on_message: Callable[[Message], None], robots: list[str] | None, options: ZenohOptions):
        self.on_message = on_message
        self.undecodable = 0
        self.session = open_session(options)
        keys = [protocol.SCAN_SUBSCRIPTION, *(protocol.output_subscription(h) for h in protocol.HEAD_KINDS)]
        if robots:
            keys = [protocol.robot_key(r, t) for r in robots for t in DECODERS]
        self.subs = [self.session.declare_subscriber(k, self._callback) for k in keys]

    def _callback(self, sample) -> None:
        key = str(sample.key_expr)
        topic = key.rsplit("/", 1)[-1]
        try:
            value = DECODERS[topic](sample.payload.to_bytes())
            self.on_message(Message(protocol.robot_from_key(key), topic, value))
        except protocol.ProtocolError:
            self.undecodable += 1

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.session.close()
