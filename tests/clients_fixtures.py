"""Helpers for the clients/loadtests tests: a real Zenoh responder on loopback that answers
scans the way the head workers do (same protocol messages), for testing the client library
without the whole server."""

from __future__ import annotations

import queue
import threading

import numpy as np

from clients.stack import endpoint, free_port
from server import protocol
from server.transport import ZenohOptions, open_session


class Responder:
    """Listens on a free port; answers each scan of ``robot`` with action = seq / 1000, pose
    (seq, 0, 0) and an all-50 % map; records the scans. Work runs on its own thread."""

    def __init__(self, robot: str, answer: bool = True, config: dict | None = None):
        """``config``: answer the backbone's model query with it, as a backbone serving that model."""
        self.port = free_port()
        self.session = open_session(ZenohOptions(listen=[endpoint(self.port)]))
        manifest = protocol.encode_status({"manifest": {"config": config}})
        self.model = (
            None
            if config is None
            else self.session.declare_queryable(
                protocol.BACKBONE_MODEL_KEY, lambda query: query.reply(protocol.BACKBONE_MODEL_KEY, manifest)
            )
        )
        self.robot = robot
        self.answer = answer
        self.scans: list[protocol.Scan] = []
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.pubs = {t: self.session.declare_publisher(protocol.robot_key(robot, t)) for t in ("action", "pose", "map")}
        self.status_pub = self.session.declare_publisher(protocol.MONITOR_STATUS_KEY)
        self.subs = [
            self.session.declare_subscriber(protocol.scan_key(robot), lambda s: self.inbox.put(s.payload.to_bytes())),
        ]
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._work, daemon=True)
        self.thread.start()

    def _work(self) -> None:
        while not self.stop.is_set():
            try:
                payload = self.inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            scan = protocol.decode_scan(payload)
            self.scans.append(scan)
            if not self.answer:
                continue
            common = dict(
                robot=self.robot,
                seq=scan.seq,
                stamp_ns=scan.stamp_ns,
                replica="test",
                stamps={protocol.STAMP_SCAN_SENT: scan.sent_ns, "head_done": protocol.now_ns()},
            )
            self.pubs["action"].put(
                protocol.encode_action(protocol.ActionOut(**common, action=np.array([scan.seq / 1000], np.float32)))
            )
            self.pubs["pose"].put(
                protocol.encode_pose(
                    protocol.PoseOut(**common, x=float(scan.seq), y=0.0, theta=0.0, delta=(1.0, 0.0, 0.0), steps=1)
                )
            )
            self.pubs["map"].put(
                protocol.encode_map(protocol.MapOut(**common, occupancy=np.full((64, 64), 50, np.uint8), extent_m=15.0))
            )

    def publish_status(self, status: dict) -> None:
        self.status_pub.put(protocol.encode_status(status))

    def send_raw(self, topic: str, payload: bytes) -> None:
        self.pubs[topic].put(payload)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        self.session.close()

    def client_options(self) -> ZenohOptions:
        return ZenohOptions(listen=["tcp/127.0.0.1:0"], connect=[endpoint(self.port)])
