"""PactClient against a real Zenoh peer on loopback speaking the real protocol."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
from clients_fixtures import Responder
from server_fixtures import free_port

from clients.client import AsyncPactClient, PactClient
from server import protocol
from server.transport import ZenohOptions

RANGES = np.full(720, 3.0, dtype=np.float32)


@pytest.fixture
def responder():
    r = Responder("r1")
    yield r
    r.close()


def connected(client: PactClient, timeout: float = 10.0) -> None:
    """Publish until the responder answers once (the peers have found each other)."""
    deadline = time.monotonic() + timeout
    seq = 10_000
    while time.monotonic() < deadline:
        client.publish_scan(seq, RANGES, 0.0)
        if client.wait("action", seq, 0.2) is not None:
            return
        seq += 1
    raise AssertionError("never connected")


def test_publish_and_wait_for_each_output(responder):
    with PactClient("r1", responder.client_options()) as client:
        connected(client)
        sent = client.publish_scan(7, RANGES, 0.1)
        replies = {t: client.wait(t, 7, 5.0) for t in ("action", "pose", "map")}
        assert replies["action"].message.action[0] == pytest.approx(0.007)
        assert replies["pose"].message.x == 7.0
        assert replies["map"].message.occupancy.shape == (64, 64)
        assert all(r.seq == 7 and r.received_ns >= sent for r in replies.values())
        scan = next(s for s in responder.scans if s.seq == 7)
        assert scan.action.tolist() == [pytest.approx(0.1)] and scan.num_beams == 720
        assert scan.sent_ns == sent
        assert client.latest("action").seq >= 7


def test_served_says_whether_a_backbone_takes_the_scans(responder):
    with PactClient("r1", responder.client_options()) as client:
        assert client.wait_served(10) and client.served()
    alone = ZenohOptions(listen=[f"tcp/127.0.0.1:{free_port()}"])
    with PactClient("r1", alone) as client:
        assert not client.wait_served(0.2) and not client.served()


def test_wait_times_out_without_an_answer():
    silent = Responder("r1", answer=False)
    try:
        with PactClient("r1", silent.client_options()) as client:
            t0 = time.monotonic()
            assert client.wait("action", 1, 0.2) is None
            assert 0.15 < time.monotonic() - t0 < 2.0
    finally:
        silent.close()


def test_async_wait(responder):
    async def drive() -> float:
        async with AsyncPactClient("r1", responder.client_options()) as client:
            connected(client.sync)
            client.publish_scan(42, RANGES, 0.0)
            reply = await client.wait("action", 42, 5.0)
            missing = await client.wait("action", 43, 0.1)
            assert missing is None
            return float(reply.message.action[0])

    assert asyncio.run(drive()) == pytest.approx(0.042)


def test_reset_travels_in_the_next_scan_only(responder):
    with PactClient("r1", responder.client_options()) as client:
        connected(client)
        client.reset((1.0, 2.0, 0.5))
        assert client.latest("action") is None  # forgotten by default
        client.publish_scan(0, RANGES, 0.0)
        client.publish_scan(1, RANGES, 0.0)
        assert client.wait("action", 1, 5.0) is not None
        by_seq = {s.seq: s for s in responder.scans}
        assert by_seq[0].reset_pose == (1.0, 2.0, 0.5)
        assert by_seq[1].reset_pose is None


def test_status_subscription_sync_and_async(responder):
    status = {"budget_ms": 76.9, "robots": {"r1": {"rate_hz": 13.0, "misses": 0}}, "alerts": []}

    with PactClient("r1", responder.client_options()) as client:
        connected(client)
        seen = []
        client.follow_status(seen.append)
        deadline = time.monotonic() + 5
        while client.status is None and time.monotonic() < deadline:
            responder.publish_status(status)
            time.sleep(0.05)
        assert client.robot_status() == {"rate_hz": 13.0, "misses": 0}
        assert seen and seen[0]["budget_ms"] == 76.9

    async def first_update() -> dict:
        async with AsyncPactClient("r1", responder.client_options()) as client:
            connected(client.sync)
            updates = client.status_updates()
            task = asyncio.ensure_future(updates.__anext__())
            while not task.done():
                responder.publish_status(status)
                await asyncio.sleep(0.05)
            return task.result()

    assert asyncio.run(first_update())["robots"]["r1"]["misses"] == 0


def test_garbage_reply_is_counted_not_fatal(responder):
    with PactClient("r1", responder.client_options()) as client:
        connected(client)
        responder.send_raw("action", b"\x00garbage")
        client.publish_scan(3, RANGES, 0.0)
        assert client.wait("action", 3, 5.0) is not None
        assert client.decode_failures >= 1


def test_bad_robot_id_is_rejected_before_any_network():
    with pytest.raises(protocol.ProtocolError, match="bad_robot_id"):
        PactClient("robot/../*")


def test_an_oversize_scan_is_refused_before_it_is_sent(responder):
    """The router drops it silently, so the client says why instead."""
    with PactClient("r1", responder.client_options()) as client:
        with pytest.raises(protocol.ProtocolError) as err:
            client.publish_scan(0, np.ones(protocol.MAX_SCAN_BYTES // 4 + 1, np.float32), 0.0)
        assert err.value.code == "too_large" and "the server takes" in err.value.reason


def test_command_is_the_fresh_action_and_none_once_it_is_older_than_the_deadline(responder):
    """A robot asks command() each control tick: the newest action while it is younger (since
    its scan) than the deadline, None (stop) once the server stops answering, and the next
    answer drives again."""
    with PactClient("r1", responder.client_options(), deadline_s=0.3) as client:
        assert client.command() is None and client.stale_at_ns() is None  # no action yet
        connected(client)
        client.reset()  # a new trajectory: seq starts over, the connecting scans' replies go
        stamp = protocol.now_ns()
        client.publish_scan(1, RANGES, 0.0, stamp_ns=stamp)
        assert client.wait("action", 1, 5.0) is not None
        assert client.command().seq == 1
        assert client.stale_at_ns() == stamp + 300_000_000
        assert client.action_age_s() < 0.3
        responder.answer = False
        client.publish_scan(2, RANGES, 0.0)
        assert client.command(stamp + 299_000_000) is not None
        assert client.command(stamp + 301_000_000) is None  # stale: stop
        responder.answer = True
        client.publish_scan(3, RANGES, 0.0)
        assert client.wait("action", 3, 5.0) is not None and client.command().seq == 3


def test_the_default_deadline_is_two_of_the_robots_own_scan_periods(responder):
    from clients.client import STALE_PERIODS
    from sim.sensor import SCAN_RATE_HZ

    with PactClient("r1", responder.client_options()) as client:
        assert client.action_deadline_s() == pytest.approx(STALE_PERIODS / SCAN_RATE_HZ)
        for seq in range(6):  # a 40 Hz scanner
            client.publish_scan(seq, RANGES, 0.0)
            time.sleep(0.025)
        assert client.action_deadline_s() == pytest.approx(STALE_PERIODS * 0.025, rel=0.3)
