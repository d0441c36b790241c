"""One robot host of the network test bed: probe the link, then drive at the scan rate.

    ip netns exec NS python -m loadtests.netrobot --robot r1 --config DIR/r1/zenoh.json5 \\
        --pool POOL.npz --out r1.json [--rate 13 --duration 20]

The robot joins the router as a client over mTLS with its own certificate, dialling
``pact-router`` (its host's name for the relay at its link's server end). First it measures its
link: the round trip through the relay (TCP echo) and the loss below it (UDP echo). Then it
gets one action (a warm-up: the route through the router exists), prints ``warm`` and waits for
a start time on stdin, so every robot starts together. Each tick it publishes one pooled scan
and applies :meth:`clients.client.PactClient.command`: the newest action while it is fresh, a
stop when it is stale. The file it writes holds what it sent, what came back and its stops.
"""

from __future__ import annotations

import argparse
import contextlib
import socket
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from clients.client import PactClient
from clients.report import write_json
from loadtests.netbed import ROUTER_NAME
from loadtests.netrelay import LOSS_PORT, PROBE_PORT, ZENOH_PORT
from loadtests.traffic import ScanPool
from server.security.layout import SECURE_LINKS as LINKS
from server.transport import ZenohOptions
from sim.sensor import SCAN_RATE_HZ, BeamLayout

WARM_TIMEOUT_S = 120.0
CONTROL_PERIOD_S = 0.01  # how often the robot checks its action is fresh (a base's control loop)


def probe_round_trip(host: str, count: int = 100) -> list[float]:
    """Round trips (ms) of a 64-byte message through the link's relay, one at a time."""
    rtts = []
    with socket.create_connection((host, PROBE_PORT), timeout=5) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        for _ in range(count):
            start = time.perf_counter()
            sock.sendall(b"x" * 64)
            got = 0
            while got < 64:
                got += len(sock.recv(64 - got))
            rtts.append((time.perf_counter() - start) * 1000)
            time.sleep(0.005)
    return rtts


def probe_loss(host: str, count: int = 1000, wait_s: float = 0.05) -> float:
    """The chance that a packet is lost on the link each way, from ``count`` UDP echoes sent one
    at a time (the next after the echo, or after ``wait_s``: no queue to overflow)."""
    got = set()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.connect((host, LOSS_PORT))
        sock.settimeout(wait_s)
        for i in range(count):
            sock.send(i.to_bytes(4, "big"))
            with contextlib.suppress(TimeoutError):
                while (echo := int.from_bytes(sock.recv(16), "big")) != i:
                    got.add(echo)  # a late echo of an earlier one
                got.add(i)
    round_trip_loss = 1 - len(got) / count
    return 1 - (1 - round_trip_loss) ** 0.5


def warm_up(robot: PactClient, pool: ScanPool, stream) -> int:
    """Publish scans at the rate until an action comes back (the route through the router is
    there); returns how many scans it took."""
    deadline = time.monotonic() + WARM_TIMEOUT_S
    robot.wait_served(WARM_TIMEOUT_S)
    seq = 0
    while time.monotonic() < deadline:
        pool.publish(robot, stream, seq)
        seq += 1
        time.sleep(1 / SCAN_RATE_HZ)
        if robot.latest("action") is not None:
            return seq
    raise SystemExit(f"error: {robot.robot_id}: no action within {WARM_TIMEOUT_S:.0f} s of joining")


def drive(robot: PactClient, pool: ScanPool, stream, rate_hz: float, duration_s: float, start_ns: int) -> dict:
    """Publish at ``rate_hz`` from ``start_ns`` for ``duration_s`` and, as a base controller
    does, check every ``CONTROL_PERIOD_S`` whether the newest action is still fresh, and at the
    moment it goes stale: the scans sent, the actions received, and each stop (when, and when it
    drove again)."""
    period_ns = int(1e9 / rate_hz)
    end_ns = start_ns + int(duration_s * 1e9)
    sent: dict[int, int] = {}
    stops: list[dict] = []
    driving = False  # until the first action
    seq = 0
    while (now := time.time_ns()) < end_ns:
        if now >= start_ns + seq * period_ns:
            sent[seq] = pool.publish(robot, stream, seq)
            seq += 1
        fresh = robot.command(now) is not None
        if driving and not fresh:
            stops.append({"stopped_ns": now, "last_action_ns": robot.latest("action").received_ns})
        elif fresh and not driving and stops:
            stops[-1]["resumed_ns"] = now
        driving = fresh
        wake = min(start_ns + seq * period_ns, time.time_ns() + int(CONTROL_PERIOD_S * 1e9))
        if driving:  # wake when the action goes stale, to stop then
            wake = min(wake, robot.stale_at_ns() + 1000)
        time.sleep(max(0.0, (wake - time.time_ns()) / 1e9))
    time.sleep(0.5)  # answers still in flight
    actions = {
        s: {"received_ns": r.received_ns, "robot": r.message.robot, "stamp_ns": r.message.stamp_ns}
        for s, r in robot.replies("action").items()
        if s in sent
    }
    return {"sent_ns": sent, "actions": actions, "stops": stops, "deadline_s": robot.action_deadline_s()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robot", required=True)
    parser.add_argument("--config", type=Path, required=True, help="the robot's Zenoh config (pact security init)")
    parser.add_argument("--pool", type=Path, required=True, help="pooled scans (npz: ranges, actions)")
    parser.add_argument("--index", type=int, default=0, help="which pooled trajectory, and where in it to start")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--rate", type=float, default=SCAN_RATE_HZ)
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--link", choices=LINKS, default="tls", help="the Zenoh link to the router (default tls)")
    parser.add_argument("--outputs", default="action", help="the outputs it takes, comma-separated (action first)")
    args = parser.parse_args(argv)
    rtts = probe_round_trip(ROUTER_NAME)
    link = {"rtt_ms_p50": statistics.median(rtts), "rtt_ms_p99": float(np.percentile(rtts, 99))}
    link["loss"] = probe_loss(ROUTER_NAME)
    with np.load(args.pool) as data:
        pool = ScanPool(data["ranges"], data["actions"], BeamLayout.default())
    stream = pool.robot_stream(args.index, (args.index * 37) % pool.steps)
    options = ZenohOptions(config_file=args.config, connect=[f"{args.link}/{ROUTER_NAME}:{ZENOH_PORT}"])
    with PactClient(args.robot, options, outputs=tuple(args.outputs.split(",")), keep=1 << 16) as robot:
        warm = warm_up(robot, pool, stream)
        robot.reset()
        print("warm", flush=True)
        start_ns = int(sys.stdin.readline())
        run = drive(robot, pool, stream, args.rate, args.duration, start_ns)
    write_json(args.out, {"robot": args.robot, "link": link, "warm_scans": warm, "start_ns": start_ns, **run})
    return 0


if __name__ == "__main__":
    sys.exit(main())
