"""The bridge node: one robot's LaserScans in, its served action, odometry, map and health out.

Threads: LaserScans arrive on the ROS executor's thread, which checks, resamples and publishes
them to PACT. Answers arrive on Zenoh's threads and go straight out as ROS messages (rclpy's
publishers are thread-safe), so the bridge adds no wait of its own. A watchdog thread sleeps
until the fail-safe's next deadline (no polling timer: a bridge costs little CPU beside the
stack), and a 1 Hz timer publishes diagnostics.

Bookkeeping the protocol needs: sequence numbers count the scans this bridge forwarded; each
scan's stamp is its LaserScan header's; a_{t-1} is the command last sent to the base (0 after a
stop). A LaserScan stamp that goes back in time (a bag looping, a simulator reset) starts a new
trajectory on the server.

A model that steers (the car's, one action value) drives with a constant ``speed``: cmd_vel's
turn rate is the bicycle model's, and ackermann_cmd carries the steering. A model of a
differential-drive robot (two action values, v and omega) drives with its own: cmd_vel carries
them as they are, clamped to ``max_speed`` and ``max_turn_rate``.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter, OrderedDict
from typing import Any

import numpy as np
import rclpy
from geometry_msgs.msg import Twist, TwistStamped
from nav_msgs.msg import OccupancyGrid, Odometry
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from sensor_msgs.msg import LaserScan

from clients.client import PactClient, Reply
from clients.ros import convert
from clients.ros.failsafe import FailSafe
from clients.ros.params import NODE_NAME, BridgeParams, declare
from server import protocol
from server.transport import EPHEMERAL_ENDPOINT, ZenohOptions, config_file_in_effect
from sim.sensor import BeamLayout, resample_ranges

try:  # a system ROS install has these; the PyPI wheels do not
    from ackermann_msgs.msg import AckermannDriveStamped
except ImportError:
    AckermannDriveStamped = None
try:
    from tf2_msgs.msg import TFMessage
except ImportError:
    TFMessage = None
from diagnostic_msgs.msg import DiagnosticArray

REJECT_LOG_EVERY_S = 5.0
MODEL_POLL_S = 2.0  # one model query; the bridge asks again until a backbone answers


def fetch_model_layout(client: PactClient) -> tuple[BeamLayout, int]:
    """The served model's beam layout and its number of action values (1: it steers; 2: v and
    omega), from the backbone's manifest (so the robot needs no copy of the bundle). Raises
    TimeoutError while no backbone answers, ValueError for a model the bridge cannot serve
    (camera or discrete-action models)."""
    config = client.served_config(MODEL_POLL_S)
    if config is None:
        raise TimeoutError("no backbone answered the model query")
    actions = int(config.get("action_dim", 1))
    continuous = config.get("action", "continuous") == "continuous"
    if config.get("observation", "lidar") != "lidar" or not continuous or actions not in (1, 2):
        raise ValueError(
            f"the served model takes {config.get('observation')} observations and {actions} "
            f"{config.get('action')} action value(s); the ROS bridge serves LiDAR models that steer "
            "or command (v, omega)"
        )
    return BeamLayout.from_config(config["scan"]), actions


def bridge_options(params: BridgeParams) -> ZenohOptions:
    """A peer on an ephemeral port towards ``connect``; with a config file (a secure deployment's
    robot identity: a client of the router), the file's mode, with ``connect`` if set."""
    config = config_file_in_effect(params.zenoh_config or None)
    if config is None:
        return ZenohOptions(listen=[EPHEMERAL_ENDPOINT], connect=params.endpoints)
    return ZenohOptions(connect=params.endpoints, config_file=config)


class PactBridge(Node):
    """`pact ros bridge`: one robot's ROS 2 graph on the PACT server."""

    def __init__(self, overrides: dict[str, Any] | None = None):
        super().__init__(NODE_NAME, parameter_overrides=[Parameter(k, value=v) for k, v in (overrides or {}).items()])
        self.params = params = declare(self)
        self.log = self.get_logger()
        self.failsafe = FailSafe(params.budget_ms / 1000, params.command_timeout_s, time.monotonic_ns())
        self._lock = threading.Lock()
        self.seq = 0
        self.applied = np.zeros(1)  # a_{t-1}: the command last sent to the base (steering, or v and omega)
        self.model_layout: BeamLayout | None = None
        self.fatal: str | None = None  # why the bridge gave up (a model it cannot serve)
        self.last_stamp_ns: int | None = None
        self.stamps: OrderedDict[int, int] = OrderedDict()  # seq -> LaserScan stamp, for the odometry twist
        self.rejected: Counter[str] = Counter()
        self._last_logged: dict[str, float] = {}
        self.forwarded = 0
        self.stops = 0
        self._next_stop_ns = 0

        cmd_type = TwistStamped if params.cmd_vel_stamped else Twist
        self.cmd_pub = self.create_publisher(cmd_type, params.cmd_vel_topic, QoSProfile(depth=1))
        self.ackermann_pub = (
            self.create_publisher(AckermannDriveStamped, params.ackermann_topic, QoSProfile(depth=1))
            if AckermannDriveStamped is not None
            else None
        )
        self.odom_pub = self.create_publisher(Odometry, params.odom_topic, QoSProfile(depth=10))
        self.tf_pub = (
            self.create_publisher(TFMessage, "/tf", QoSProfile(depth=10))
            if TFMessage is not None and params.publish_tf
            else None
        )
        self.map_pub = self.create_publisher(OccupancyGrid, params.map_topic, QoSProfile(depth=1))
        self.diag_pub = self.create_publisher(DiagnosticArray, params.diagnostics_topic, QoSProfile(depth=10))

        options = bridge_options(params)
        self.client = PactClient(
            params.robot_id,
            options,
            outputs=("action",),
            keep=64,
            on_reply=self._on_reply,
            on_rejected=self._on_rejected,
        )
        self.client.follow_status()
        self.create_subscription(LaserScan, params.scan_topic, self._on_scan, qos_profile_sensor_data)
        self.create_timer(1.0, self._publish_diagnostics)
        self.create_timer(0.5, self._follow_listeners)
        self._wake = threading.Event()
        self._closing = threading.Event()
        threading.Thread(target=self._learn_model_layout, name="model-layout", daemon=True).start()
        threading.Thread(target=self._watch, name="fail-safe", daemon=True).start()
        self.log.info(
            f"robot {params.robot_id}: {self.resolve_topic_name(params.scan_topic)} -> PACT at "
            f"{', '.join(params.endpoints)} -> {self.resolve_topic_name(params.cmd_vel_topic)}"
            + (f", {params.ackermann_topic}" if self.ackermann_pub else " (no ackermann_msgs here)")
        )

    # -- LaserScan in (ROS executor thread). ---------------------------------------------------

    def _learn_model_layout(self) -> None:
        """Ask the backbone for its beam layout until one answers (scans wait for it)."""
        waited = False
        while self.model_layout is None and rclpy.ok():
            try:
                layout, actions = fetch_model_layout(self.client)
                with self._lock:
                    self.applied = np.zeros(actions)
                self.model_layout = layout
            except TimeoutError:
                if not waited:
                    self.log.warning("waiting for a PACT backbone to answer (the base is kept stopped)")
                waited = True
                time.sleep(1.0)
            except ValueError as error:
                self.fatal = str(error)
                self.log.fatal(self.fatal)
                rclpy.try_shutdown()
                return
        self.log.info(f"served model's beams: {self.model_layout}")

    def _on_scan(self, msg: LaserScan) -> None:
        try:
            sensor = convert.scan_layout(msg)
        except convert.ScanRejected as rejected:
            self._reject(rejected.code, str(rejected))
            return
        model = self.model_layout
        if model is None:
            self._reject("no_model", "no PACT backbone answers yet, so the model's beam layout is unknown")
            return
        ranges = resample_ranges(convert.ranges_of(msg), sensor, model)
        stamp = convert.stamp_ns(msg.header.stamp)
        with self._lock:
            if self.last_stamp_ns is not None and stamp < self.last_stamp_ns:
                self.log.warning("LaserScan stamps went back in time: starting a new trajectory")
                self.client.reset(forget=True)
                self.failsafe.forget_pending()
                self.seq, self.applied = 0, np.zeros_like(self.applied)
            self.last_stamp_ns = stamp
            seq, applied = self.seq, self.applied.copy()
            self.seq += 1
            self.stamps[seq] = stamp
            while len(self.stamps) > 64:
                self.stamps.popitem(last=False)
        self.failsafe.scan_sent(seq, time.monotonic_ns())
        self._wake.set()  # its deadline may come before the one the watchdog sleeps towards
        self.client.publish_scan(seq, ranges, applied, stamp_ns=stamp or None)
        self.forwarded += 1

    def _reject(self, code: str, reason: str) -> None:
        """Count the drop; log each kind of reason at most every few seconds (a driver that sends
        one bad scan sends thousands)."""
        self.rejected[code] += 1
        now = time.monotonic()
        if now - self._last_logged.get(code, -math.inf) >= REJECT_LOG_EVERY_S:
            self._last_logged[code] = now
            self.log.warning(f"dropped a LaserScan ({code}, {self.rejected[code]} so far): {reason}")

    # -- Answers out (Zenoh threads). ----------------------------------------------------------

    def _on_reply(self, reply: Reply) -> None:
        message = reply.message
        if reply.topic == "action":
            self._drive(message)
        elif reply.topic == "pose":
            self._publish_odometry(message)
        elif reply.topic == "map":
            self.map_pub.publish(convert.occupancy_grid(message, self.params))

    def _on_rejected(self, topic: str, error: protocol.ProtocolError) -> None:
        """A reply that does not decode; a bad action (a NaN from a broken or forged head) stops the
        base at once rather than at the fail-safe's deadline: the stack serving it is not sound."""
        if topic == "action":
            self._stop(f"rejected an action ({error.code}: {error.reason})")

    def _drive(self, action: protocol.ActionOut) -> None:
        if not np.isfinite(action.action).all():  # decoding refuses these: never a motor command
            self._stop(f"a non-finite action for scan {action.seq}")
            return
        if not self.failsafe.action(action.seq, time.monotonic_ns()):
            return  # stale, or still overdue: the fail-safe keeps the base stopped
        command = convert.clamp_command(action.action, self.params)
        with self._lock:
            if self.failsafe.stopped:
                self.failsafe.stopped = False
                self.log.info(f"actions are back (scan {action.seq}): driving again")
            self.applied = command
        self._send(command, action.stamp_ns)

    def _send(self, command: np.ndarray, stamp_ns: int) -> None:
        """A drive command stamped with the LaserScan it answers (a stop: the time it is sent),
        so the base can tell its age and which scan it came from: a steering at the set speed,
        or (v, omega); all zeros is a stop."""
        if command.size == 2:
            self.cmd_pub.publish(self._stamped(convert.velocity_command(*command, self.params, stamp_ns)))
            return
        self._send_steering(float(command[0]), self.params.speed, stamp_ns)

    def _stamped(self, command: TwistStamped) -> TwistStamped | Twist:
        return command if self.params.cmd_vel_stamped else command.twist

    def _send_steering(self, steering: float, speed: float, stamp_ns: int) -> None:
        command = convert.drive_command(steering, speed, self.params, stamp_ns)
        self.cmd_pub.publish(self._stamped(command))
        if self.ackermann_pub is not None:
            cmd = AckermannDriveStamped()
            cmd.header.stamp = convert.ros_time(stamp_ns)
            cmd.header.frame_id = self.params.base_frame
            cmd.drive.steering_angle = float(steering)
            cmd.drive.speed = float(speed)
            self.ackermann_pub.publish(cmd)

    def _publish_odometry(self, pose: protocol.PoseOut) -> None:
        with self._lock:
            now, before = self.stamps.get(pose.seq), self.stamps.get(pose.seq - 1)
        dt = (now - before) / 1e9 if now is not None and before is not None and pose.steps > 0 else None
        odom = convert.odometry(pose, dt, self.params)
        self.odom_pub.publish(odom)
        if self.tf_pub is not None:
            self.tf_pub.publish(TFMessage(transforms=[convert.odom_transform(odom)]))

    # -- The watchdog (its own thread) and diagnostics (a ROS timer). -----------------------------

    def _watch(self) -> None:
        """Sleep until the fail-safe's next deadline (or a new scan), then check it; while stopped,
        wake at ``stop_rate_hz`` to repeat the stop."""
        repeat_s = 1.0 / self.params.stop_rate_hz
        while not self._closing.is_set():
            wait_s = (self.failsafe.next_deadline_ns() - time.monotonic_ns()) / 1e9
            self._wake.wait(repeat_s if self.failsafe.stopped else max(wait_s + 1e-4, 0.0))
            self._wake.clear()
            self._check_failsafe()

    def _check_failsafe(self) -> None:
        if self.failsafe.stopped or self.failsafe.must_stop(time.monotonic_ns()):  # (a stop repeats while stopped)
            self._stop(f"no action within {self.params.budget_ms:.0f} ms (PACT stack down or restarting?)")

    def _stop(self, why: str) -> None:
        """Stop the base (and keep repeating the stop at ``stop_rate_hz``) until actions return."""
        now = time.monotonic_ns()
        with self._lock:
            if not self.failsafe.stopped:
                self.failsafe.stopped = True
                self.stops += 1
                self.log.error(f"{why}: stopping the base until actions return")
            self.applied = np.zeros_like(self.applied)
            due = now >= self._next_stop_ns
            if due:
                self._next_stop_ns = now + int(1e9 / self.params.stop_rate_hz)
            stop = np.zeros_like(self.applied)
        if due:
            if stop.size == 2:
                self._send(stop, time.time_ns())
            else:
                self._send_steering(0.0, 0.0, time.time_ns())

    def _follow_listeners(self) -> None:
        """Ask PACT for the pose and the map only while someone on the ROS side listens (RViz,
        Nav2, a recorder): an unread map costs the mapping head a delivery and this bridge a
        decode and a 4 kB message per scan."""
        pose_wanted = self.odom_pub.get_subscription_count() > 0 or (
            self.tf_pub is not None and self.tf_pub.get_subscription_count() > 0
        )
        self.client.follow("pose", pose_wanted)
        self.client.follow("map", self.map_pub.get_subscription_count() > 0)

    def _publish_diagnostics(self) -> None:
        status = self.client.status
        robot = self.client.robot_status()
        mine = f"{self.params.robot_id}:"
        alerts = [a.split(":", 1)[1] for a in (status or {}).get("alerts", []) if a.startswith(mine)]
        values = {
            "scans_forwarded": str(self.forwarded),
            "fail_safe_stops": str(self.stops),
            **{f"scans_dropped_{code}": str(n) for code, n in self.rejected.items()},
        }
        message = convert.diagnostics(
            self.params.robot_id, robot, alerts, values, self.failsafe.stopped, time.time_ns()
        )
        self.diag_pub.publish(message)

    def destroy_node(self) -> None:
        self._closing.set()
        self._wake.set()
        self.client.close()
        super().destroy_node()


def spin_until_shutdown(node: Node) -> None:
    """Spin ``node`` until SIGINT/SIGTERM (rclpy's handlers shut the context down), then clean up.

    A signal's shutdown can land between the executor's check of the context and its next wait,
    which then fails with an RCLError on the invalid context instead of ExternalShutdownException
    (seen in CI): that is the same shutdown. An RCLError while the context is still
    valid is a real failure and propagates."""
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    except rclpy_implementation.RCLError:
        if rclpy.ok():
            raise
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def run(overrides: dict[str, Any], ros_args: list[str]) -> None:
    """Run one bridge until it is told to stop."""
    rclpy.init(args=["pact_bridge", "--ros-args", *ros_args] if ros_args else None)
    node = PactBridge(overrides)
    spin_until_shutdown(node)
    if node.fatal:
        raise SystemExit(f"error: {node.fatal}")
