"""`pact view live`: a real WebSocket client speaking Foxglove's protocol subscribes to a robot's
scan channel and decodes the scan the robot published over Zenoh."""

from __future__ import annotations

import asyncio
import base64
import json
import struct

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


async def first_scan(port: int, topic: str, publish) -> tuple[str, object]:
    url = f"ws://127.0.0.1:{port}"
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"]) as ws:
        channels: dict[str, dict] = {}
        while topic not in channels:
            publish()  # the robot's channels appear with its first message
            try:
                frame = await asyncio.wait_for(ws.recv(), 0.2)
            except TimeoutError:
                continue
            if isinstance(frame, str) and json.loads(frame).get("op") == "advertise":
                channels |= {c["topic"]: c for c in json.loads(frame)["channels"]}
        channel = channels[topic]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel["id"]}]}))
        while True:
            publish()
            try:
                frame = await asyncio.wait_for(ws.recv(), 0.2)
            except TimeoutError:
                continue
            if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                sub, _log_time = struct.unpack_from("<IQ", frame, 1)
                assert sub == 7
                return ws.subprotocol, decoder(channel).FromString(frame[13:])


@pytest.mark.timeout(60)
def test_a_foxglove_client_subscribes_to_a_robot_scan_and_decodes_it():
    responder = Responder("car")
    options = responder.client_options()
    view = LiveView(0, None, ZenohOptions(listen=["tcp/127.0.0.1:0"], connect=list(options.connect)))
    client = PactClient("car", options)
    ranges = np.linspace(0.5, 9.5, 720, dtype=np.float32)
    ranges[::90] = np.inf
    seq = iter(range(10**6))
    try:
        protocol, scan = asyncio.run(
            first_scan(view.port, "/car/scan", lambda: client.publish_scan(next(seq), ranges, 0.0))
        )
    finally:
        client.close()
        view.close()
        responder.close()
    assert protocol in ("foxglove.sdk.v1", "foxglove.websocket.v1")
    assert scan.frame_id == "car/base_link" and scan.start_angle == pytest.approx(-np.pi)
    np.testing.assert_array_equal(np.asarray(scan.ranges, np.float32), ranges)
