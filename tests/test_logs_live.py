"""`pact view live`: a real WebSocket client speaking Foxglove's protocol subscribes to a robot's
scan channel and decodes the scan the robot published over Zenoh."""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import time

import numpy as np
import pytest
import websockets
from clients_fixtures import Responder
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from clients.client import PactClient
from clients.logs.liveview import LiveView
from server.transport import ZenohOptions

MESSAGE_DATA = 0x01  # the server's binary opcode for a subscribed channel's message


def decoder(channel: dict):
    """The protobuf class of an advertised channel (its schema is a base64 FileDescriptorSet)."""
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


async def first_messages(port: int, topics: list[str], publish) -> tuple[str, dict[str, object]]:
    """(the negotiated subprotocol, topic -> its first decoded message) for channels ``topics``;
    ``publish`` is called at 13 Hz meanwhile, as a robot's LiDAR would (not once per frame
    received: on a loaded machine that fed back into thousands of scans a second)."""
    url = f"ws://127.0.0.1:{port}"
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"]) as ws:
        got: dict[str, object] = {}
        subscribed: dict[int, dict] = {}  # subscription id -> the channel it follows
        next_scan = time.monotonic()
        while len(got) < len(topics):
            if time.monotonic() >= next_scan:  # the robot's channels appear with its first message
                publish()
                next_scan += 1 / 13
            try:
                frame = await asyncio.wait_for(ws.recv(), max(0.0, next_scan - time.monotonic()))
            except TimeoutError:
                continue
            if isinstance(frame, str) and json.loads(frame).get("op") == "advertise":
                # Every advertised channel of a wanted topic, also one advertised again under a new
                # id (the SDK's channels are per process: a closed view's may still be listed).
                known = {c["id"] for c in subscribed.values()}
                new = [c for c in json.loads(frame)["channels"] if c["topic"] in topics and c["id"] not in known]
                subs = [{"id": len(subscribed) + i, "channelId": c["id"]} for i, c in enumerate(new)]
                subscribed |= {sub["id"]: c for sub, c in zip(subs, new, strict=True)}
                if subs:
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                sub, _log_time = struct.unpack_from("<IQ", frame, 1)
                channel = subscribed[sub]
                got.setdefault(channel["topic"], decoder(channel).FromString(frame[13:]))
        return ws.subprotocol, got


@pytest.mark.timeout(60)
def test_a_foxglove_client_subscribes_to_a_robot_scan_pose_and_map_and_decodes_them():
    responder = Responder("car")  # answers scan seq with pose (seq, 0, 0) and an all-50 % map
    options = responder.client_options()
    view = LiveView(0, None, ZenohOptions(listen=["tcp/127.0.0.1:0"], connect=list(options.connect)))
    client = PactClient("car", options)
    ranges = np.linspace(0.5, 9.5, 720, dtype=np.float32)
    ranges[::90] = np.inf
    seq = iter(range(10**6))
    try:
        protocol, got = asyncio.run(
            first_messages(view.port, ["/car/scan", "/car/pose", "/car/map"],
                           lambda: client.publish_scan(next(seq), ranges, 0.0))
        )  # fmt: skip
        sent = {s.stamp_ns: s.seq for s in responder.scans}
    finally:
        client.close()
        view.close()
        responder.close()
    assert protocol in ("foxglove.sdk.v1", "foxglove.websocket.v1")
    scan, pose, grid = got["/car/scan"], got["/car/pose"], got["/car/map"]
    assert scan.frame_id == "car/base_link" and scan.start_angle == pytest.approx(-np.pi)
    np.testing.assert_array_equal(np.asarray(scan.ranges, np.float32), ranges)
    pose_seq = sent[pose.timestamp.seconds * 10**9 + pose.timestamp.nanos]  # the pose of the scan it answers
    assert pose.frame_id == "car/odom" and pose.pose.position.x == pose_seq and pose.pose.orientation.w == 1.0
    assert grid.frame_id == "car/base_link" and grid.column_count == 64
    assert grid.cell_size.x == pytest.approx(15 / 64) and (grid.pose.position.x, grid.pose.position.y) == (-7.5, -7.5)
    assert grid.data == bytes([50]) * 64 * 64 and grid.cell_stride == 1 and grid.row_stride == 64
