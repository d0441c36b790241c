"""What `pact ros bridge` adds: LaserScan published -> /cmd_vel received, beside the direct Zenoh
client path (scan published -> action received) in the same run, then N bridged robots at 13 Hz.

    python loadtests/ros_latency.py --checkpoint model/default --robots 12 --duration 20

Serves the checkpoint with the local stack (backbone, three heads laid out as `pact up` would on
this machine, monitor), starts one bridge
process per robot (`pact ros bridge`, each in its own ROS namespace /rK), and plays every robot's
LiDAR from one rclpy node in this process, robots spread over the 13 Hz period. ROS traffic stays
on loopback in a random ROS_DOMAIN_ID. Prints p50/p99 per path and deadline misses (a /cmd_vel
later than the budget after its scan, or none); ``--json F`` keeps the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from clients.client import PactClient, Reply
from clients.stack import endpoint, peer_options, serving
from clients.stats import summarize_ms
from loadtests.bundles import prepare_model
from server.launch import heads_together_by_default
from server.supervisor import python_command
from sim.sensor import SCAN_RATE_HZ, BeamLayout

WARMUP_S = 2.0


def ros_environment() -> dict[str, str]:
    """An isolated ROS 2 graph on loopback, for this process and the bridges it starts."""
    os.environ["ROS_DOMAIN_ID"] = str(random.randint(1, 100))
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    return {k: os.environ[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "RMW_IMPLEMENTATION")}


class LidarPlayer:
    """One rclpy node publishing ``/rK/scan`` for every robot and timing each ``/rK/cmd_vel``."""

    def __init__(self, robots: list[str]):
        import rclpy
        from geometry_msgs.msg import TwistStamped
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import LaserScan

        rclpy.init()
        self.node = rclpy.create_node("pact_lidar_player")
        self.pubs = {r: self.node.create_publisher(LaserScan, f"/{r}/scan", qos_profile_sensor_data) for r in robots}
        self.sent: dict[tuple[str, int], int] = {}  # (robot, stamp) -> sent (monotonic ns)
        self.received: dict[tuple[str, int], int] = {}
        for r in robots:
            self.node.create_subscription(TwistStamped, f"/{r}/cmd_vel", self._on_command(r), 10)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        threading.Thread(target=self.executor.spin, daemon=True).start()

    def _on_command(self, robot: str):
        def callback(msg) -> None:
            now = time.monotonic_ns()
            if msg.twist.linear.x > 0:  # a stop is the fail-safe's, not an answer
                self.received.setdefault((robot, msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec), now)

        return callback

    def publish(self, robot: str, ranges: np.ndarray, layout: BeamLayout) -> None:
        from clients.ros.convert import laser_scan

        stamp = time.time_ns()
        msg = laser_scan(ranges, layout, stamp)
        self.sent[(robot, stamp)] = time.monotonic_ns()
        self.pubs[robot].publish(msg)

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown()


def latencies_ms(sent: dict, received: dict, after_ns: int) -> tuple[list[float], int]:
    """Latencies of the answered sends after warm-up, and how many sends got no answer."""
    kept = {k: t for k, t in sent.items() if t >= after_ns}
    answered = [(received[k] - t) / 1e6 for k, t in kept.items() if k in received]
    return answered, len(kept) - len(answered)


def play(
    player: LidarPlayer, robots: list[str], duration_s: float, direct: PactClient | None, direct_sent: dict[int, int]
) -> int:
    """Every robot's scans at 13 Hz, spread over the period (the direct robot in its own slot,
    its send times into ``direct_sent``); returns the monotonic ns at which warm-up ended."""
    rng = np.random.default_rng(0)
    layout = BeamLayout.default()
    period = 1.0 / SCAN_RATE_HZ
    slots = len(robots) + (direct is not None)
    start = time.perf_counter()
    warm = time.monotonic_ns() + int(WARMUP_S * 1e9)
    tick = 0
    while time.perf_counter() - start < duration_s + WARMUP_S:
        ranges = rng.uniform(0.5, 9.5, layout.num_beams).astype(np.float32)
        for i, robot in enumerate(robots):
            time.sleep(max(0.0, start + (tick + i / slots) * period - time.perf_counter()))
            player.publish(robot, ranges, layout)
        if direct is not None:
            time.sleep(max(0.0, start + (tick + len(robots) / slots) * period - time.perf_counter()))
            direct_sent[tick] = time.monotonic_ns()
            direct.publish_scan(tick, ranges, 0.0)
        tick += 1
    time.sleep(0.5)
    return warm


def run(bundle: Path, robots: int, duration_s: float, log_dir: Path) -> dict:
    env = ros_environment()
    budget_ms = 1000.0 / SCAN_RATE_HZ
    results = {}
    with serving(bundle, log_dir, heads_together=heads_together_by_default()) as (group, port):
        names = [f"r{i}" for i in range(robots)]
        for name in names:
            bridge = [
                "ros",
                "bridge",
                "--robot",
                name,
                "--connect",
                endpoint(port),
                "--ros-args",
                "-r",
                f"__ns:=/{name}",
            ]
            group.start(f"bridge-{name}", python_command("pact", *bridge), env=env)
        group.start("ros-echo", [sys.executable, str(Path(__file__).with_name("ros_echo.py")), "--ros-args", "-r",
                                 "__ns:=/echo"], env=env)  # fmt: skip
        player = LidarPlayer([*names, "echo"])
        direct_sent: dict[int, int] = {}
        direct_received: dict[int, int] = {}

        def on_reply(reply: Reply) -> None:
            if reply.topic == "action":
                direct_received.setdefault(reply.seq, time.monotonic_ns())

        direct = PactClient("direct", peer_options(port), outputs=("action",), on_reply=on_reply)
        try:
            every = [*names, "echo"]
            group.wait_until(lambda: _all_bridges_answer(player, every), 120, "every bridge's first command")
            print(f"one bridged robot beside one direct Zenoh robot and a ROS echo, {duration_s:.0f} s ...", flush=True)
            player.sent.clear()
            player.received.clear()
            warm = play(player, [names[0], "echo"], duration_s, direct, direct_sent)
            direct_ms, direct_missed = latencies_ms(direct_sent, direct_received, warm)
            results["one_robot"] = {"direct": {**summarize_ms(direct_ms), "unanswered": direct_missed}}
            for path, robot in (("bridged", names[0]), ("ros_echo", "echo")):
                mine = {k: t for k, t in player.sent.items() if k[0] == robot}
                answered, missed = latencies_ms(mine, player.received, warm)
                results["one_robot"][path] = {**summarize_ms(answered), "unanswered": missed}
            print(f"{robots} bridged robots, {duration_s:.0f} s at 13 Hz ...", flush=True)
            player.sent.clear()
            player.received.clear()
            warm = play(player, names, duration_s, None, {})
            per_robot = defaultdict(list)
            misses = 0
            for (robot, stamp), sent in player.sent.items():
                if sent < warm:
                    continue
                got = player.received.get((robot, stamp))
                late = got is None or (got - sent) / 1e6 > budget_ms
                misses += late
                if got is not None:
                    per_robot[robot].append((got - sent) / 1e6)
            every = [ms for values in per_robot.values() for ms in values]
            sent_n = sum(1 for t in player.sent.values() if t >= warm)
            results["fleet"] = {"robots": robots, "scans": sent_n, "deadline_misses": misses, **summarize_ms(every)}
        finally:
            direct.close()
            player.close()
    return results


def _all_bridges_answer(player: LidarPlayer, names: list[str]) -> bool:
    layout = BeamLayout.default()
    for name in names:
        player.publish(name, np.full(layout.num_beams, 4.0, np.float32), layout)
    time.sleep(0.2)
    return {robot for robot, _ in player.received} >= set(names)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("model/default"))
    parser.add_argument("--robots", type=int, default=12)
    parser.add_argument("--duration", type=float, default=20.0, help="seconds per phase, after 2 s of warm-up")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    bundle, _ = prepare_model(0, 0, None, args.checkpoint)
    with tempfile.TemporaryDirectory(prefix="ros-latency-") as logs:
        results = run(bundle, args.robots, args.duration, Path(logs))
    one = results["one_robot"]
    for path in ("direct", "bridged", "ros_echo"):
        r = one[path]
        print(f"  {path:8s} p50 {r['p50']:6.2f} ms  p99 {r['p99']:6.2f} ms  (n {r['n']}, unanswered {r['unanswered']})")
    added = {q: one["bridged"][q] - one["direct"][q] for q in ("p50", "p99")}
    print(f"  the bridge adds p50 {added['p50']:+.2f} ms, p99 {added['p99']:+.2f} ms")
    echo = one["ros_echo"]
    hops = f"p50 {echo['p50']:.2f} ms, p99 {echo['p99']:.2f} ms"
    print(f"  the ROS hops alone (LaserScan -> an echo node -> cmd_vel, no PACT): {hops}")
    fleet = results["fleet"]
    print(
        f"  {fleet['robots']} bridged robots: {fleet['deadline_misses']} of {fleet['scans']} late or unanswered, "
        f"p50 {fleet['p50']:.2f} ms p99 {fleet['p99']:.2f} ms"
    )
    results["bridge_adds_ms"] = added
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
