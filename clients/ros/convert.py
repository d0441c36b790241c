"""ROS messages <-> PACT messages: pure functions, no node, no Zenoh (each one testable alone).

Conventions: REP 103 (x forward, y left, z up, angles counter-clockwise), REP 105 (``odom`` ->
``base_link``), REP 117 (``+inf`` no return, ``-inf`` too close, ``NaN`` invalid).
"""

from __future__ import annotations

import array
import math

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Quaternion, TransformStamped, TwistStamped
from nav_msgs.msg import OccupancyGrid, Odometry
from sensor_msgs.msg import LaserScan

from clients import frames
from clients.ros.params import BridgeParams
from server import protocol
from sim.ackermann import yaw_rate
from sim.sensor import BeamLayout

# Odometry covariance of what a planar model does not measure (z, roll, pitch): "unknown".
UNMEASURED_VARIANCE = 1e6


class ScanRejected(ValueError):
    """A LaserScan the bridge cannot place; the reason is logged and the scan dropped."""

    def __init__(self, code: str, reason: str):
        super().__init__(reason)
        self.code = code


def stamp_ns(stamp: Time) -> int:
    return frames.stamp_ns(stamp.sec, stamp.nanosec)


def ros_time(ns: int) -> Time:
    sec, nanosec = frames.split_stamp(ns)
    return Time(sec=sec, nanosec=nanosec)


def scan_layout(msg: LaserScan) -> BeamLayout:
    """The geometry a LaserScan declares, checked against its own ranges and intensities."""
    n = len(msg.ranges)
    if n == 0:
        raise ScanRejected("no_beams", "the scan has no ranges")
    angles = (msg.angle_min, msg.angle_max, msg.angle_increment)
    if not all(math.isfinite(a) for a in angles):
        raise ScanRejected("bad_angles", f"angle_min/max/increment must be finite, got {angles}")
    if msg.angle_increment == 0:
        raise ScanRejected("bad_angles", "angle_increment is 0, so the beams' directions are unknown")
    declared = round((msg.angle_max - msg.angle_min) / msg.angle_increment) + 1
    if abs(declared - n) > 1:  # drivers differ by one on whether angle_max is a beam's angle
        raise ScanRejected(
            "beam_count",
            f"{n} ranges, but angle_min {msg.angle_min:.4f} to angle_max {msg.angle_max:.4f} "
            f"at {msg.angle_increment:.6f} rad declares {declared} beams",
        )
    if len(msg.intensities) not in (0, n):
        raise ScanRejected("intensities", f"{len(msg.intensities)} intensities for {n} ranges (must be 0 or {n})")
    if not (math.isfinite(msg.range_max) and msg.range_max > 0):
        raise ScanRejected("bad_range", f"range_max must be a positive number, got {msg.range_max}")
    return BeamLayout(n, float(msg.angle_min), float(msg.angle_increment), float(msg.range_min), float(msg.range_max))


def ranges_of(msg: LaserScan) -> np.ndarray:
    """The ranges as float32 without a copy per element (rclpy hands over an ``array('f')``)."""
    r = msg.ranges
    return np.frombuffer(r, dtype=np.float32) if isinstance(r, array.array) else np.asarray(r, dtype=np.float32)


def laser_scan(
    ranges: np.ndarray,
    layout: BeamLayout,
    stamp_ns: int,
    *,
    intensities: np.ndarray | None = None,
    angle_max: float | None = None,
    frame_id: str = "laser",
) -> LaserScan:
    """A LaserScan of ``layout`` (what a LiDAR driver publishes; load tests and tests send these).
    ``angle_max`` defaults to the last beam's angle."""
    msg = LaserScan()
    msg.header.stamp = ros_time(stamp_ns)
    msg.header.frame_id = frame_id
    msg.angle_min = layout.angle_min
    msg.angle_increment = layout.angle_increment
    last = layout.angle_min + layout.angle_increment * (len(ranges) - 1)
    msg.angle_max = float(last if angle_max is None else angle_max)
    msg.range_min, msg.range_max = layout.range_min, layout.range_max
    msg.ranges = array.array("f", np.asarray(ranges, dtype=np.float32).tobytes())
    if intensities is not None:
        msg.intensities = array.array("f", np.asarray(intensities, dtype=np.float32).tobytes())
    return msg


def yaw_quaternion(theta: float) -> Quaternion:
    x, y, z, w = frames.yaw_quaternion(theta)
    return Quaternion(x=x, y=y, z=z, w=w)


def drive_command(steering: float, speed: float, params: BridgeParams, stamp_ns: int) -> TwistStamped:
    """The bicycle model's twist for ``steering`` at ``speed``: omega = v tan(delta) / wheelbase."""
    msg = TwistStamped()
    msg.header.stamp = ros_time(stamp_ns)
    msg.header.frame_id = params.base_frame
    msg.twist.linear.x = float(speed)
    msg.twist.angular.z = float(yaw_rate(steering, speed, params.wheelbase))
    return msg


def velocity_command(v: float, omega: float, params: BridgeParams, stamp_ns: int) -> TwistStamped:
    """A differential-drive robot's twist: its (v, omega) as the model commands them."""
    msg = TwistStamped()
    msg.header.stamp = ros_time(stamp_ns)
    msg.header.frame_id = params.base_frame
    msg.twist.linear.x = float(v)
    msg.twist.angular.z = float(omega)
    return msg


def clamp_command(action: np.ndarray, params: BridgeParams) -> np.ndarray:
    """A served action within the base's limits: a steering to ``max_steering``; a (v, omega)
    to ``max_speed`` and ``max_turn_rate``, either way."""
    action = np.asarray(action, dtype=np.float64).reshape(-1)
    if action.size == 2:
        return np.clip(action, [-params.max_speed, -params.max_turn_rate], [params.max_speed, params.max_turn_rate])
    return np.clip(action[:1], -params.max_steering, params.max_steering)


def odometry(pose: protocol.PoseOut, dt_s: float | None, params: BridgeParams) -> Odometry:
    """The integrated pose in ``odom``, the last step's motion as a twist in ``base_link``, and a
    covariance that grows with every integrated step (dead reckoning's drift)."""
    msg = Odometry()
    msg.header.stamp = ros_time(pose.stamp_ns)
    msg.header.frame_id = params.odom_frame
    msg.child_frame_id = params.base_frame
    msg.pose.pose.position.x = float(pose.x)
    msg.pose.pose.position.y = float(pose.y)
    msg.pose.pose.orientation = yaw_quaternion(pose.theta)
    steps = max(int(pose.steps), 1)
    xy, yaw = steps * params.odom_step_std_xy**2, steps * params.odom_step_std_yaw**2
    msg.pose.covariance = _planar_covariance(xy, yaw)
    if dt_s is not None and dt_s > 0:
        dx, dy, dtheta = pose.delta
        msg.twist.twist.linear.x = float(dx / dt_s)
        msg.twist.twist.linear.y = float(dy / dt_s)
        msg.twist.twist.angular.z = float(dtheta / dt_s)
        msg.twist.covariance = _planar_covariance(
            (params.odom_step_std_xy / dt_s) ** 2, (params.odom_step_std_yaw / dt_s) ** 2
        )
    else:  # the first pose of a trajectory has no motion yet
        msg.twist.covariance = _planar_covariance(UNMEASURED_VARIANCE, UNMEASURED_VARIANCE)
    return msg


def _planar_covariance(xy: float, yaw: float) -> array.array:
    """Row-major 6x6 (x, y, z, roll, pitch, yaw) with z, roll and pitch unmeasured."""
    diagonal = (xy, xy, UNMEASURED_VARIANCE, UNMEASURED_VARIANCE, UNMEASURED_VARIANCE, yaw)
    cov = array.array("d", [0.0] * 36)
    for i, v in enumerate(diagonal):
        cov[7 * i] = float(v)
    return cov


def odom_transform(odom: Odometry) -> TransformStamped:
    """The same pose as the ``odom`` -> ``base_link`` transform for /tf."""
    t = TransformStamped()
    t.header = odom.header
    t.child_frame_id = odom.child_frame_id
    p = odom.pose.pose
    t.transform.translation.x, t.transform.translation.y = p.position.x, p.position.y
    t.transform.rotation = p.orientation
    return t


def occupancy_grid(local_map: protocol.MapOut, params: BridgeParams) -> OccupancyGrid:
    """The mapping head's local map as a REP 103 grid on the robot (``clients.frames`` says how:
    the transpose of PACT's rows-along-+x map, its origin half the extent behind and right); with
    ``unobserved_cells`` "unknown", -1 where none of the head's scans observed the cell."""
    cells, resolution, (x0, y0) = frames.grid_from_local_map(local_map.occupancy, float(local_map.extent_m))
    cells = cells.astype(np.int8)
    if params.unobserved_cells == "unknown" and local_map.observed is not None:
        cells[~frames.grid_from_local_map(local_map.observed, float(local_map.extent_m))[0]] = -1
    msg = OccupancyGrid()
    msg.header.stamp = ros_time(local_map.stamp_ns)
    msg.header.frame_id = params.base_frame
    msg.info.map_load_time = msg.header.stamp
    msg.info.resolution = resolution
    msg.info.height, msg.info.width = cells.shape
    msg.info.origin.position.x, msg.info.origin.position.y = x0, y0
    msg.info.origin.orientation.w = 1.0
    msg.data = array.array("b", cells.tobytes())
    return msg


def diagnostics(
    robot: str, status: dict | None, alerts: list[str], bridge_values: dict[str, str], stopped: bool, now_ns: int
) -> DiagnosticArray:
    """The monitor's view of this robot (stage percentiles, misses, rates, alerts) and the
    bridge's own counters, as one DiagnosticStatus named ``pact/<robot>``."""
    entry = DiagnosticStatus(name=f"pact/{robot}", hardware_id=robot)
    values = dict(bridge_values)
    if status is None:
        entry.level, entry.message = DiagnosticStatus.ERROR, "no monitor status from the PACT stack"
    else:
        e2e = status.get("stages", {}).get("e2e_policy", {})
        values.update(
            {
                "rate_hz": f"{status.get('rate_hz', 0.0):.2f}",
                "scans": str(status.get("scans", 0)),
                "deadline_misses": str(status.get("misses", 0)),
                "drops": str(status.get("drops", 0)),
                "errors": str(status.get("errors", 0)),
            }
        )
        for q in ("p50", "p95", "p99"):
            if q in e2e:
                values[f"e2e_{q}_ms"] = f"{e2e[q]:.2f}"
        entry.level = DiagnosticStatus.WARN if alerts else DiagnosticStatus.OK
        entry.message = "; ".join(alerts) if alerts else "serving"
    if stopped:
        entry.level = DiagnosticStatus.ERROR
        entry.message = "fail-safe stop: no action within the budget"
    entry.values = [KeyValue(key=k, value=v) for k, v in values.items()]
    out = DiagnosticArray()
    out.header.stamp = ros_time(now_ns)
    out.status = [entry]
    return out
