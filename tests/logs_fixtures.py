"""Bags written with rosbags' own writers from recorded simulator episodes, for the log tests.

The writer is independent of the importer: its own typestore, ackermann_msgs registered from the
package's .msg text here, its own quaternions and stamps.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from sim.dataset import Episode
from sim.maps import OccupancyMap
from sim.sensor import BeamLayout

# Real scanners' geometries (angle_min, angle_increment): a 180° SICK at 0.5°, a 270° Hokuyo
# UTM-30LX at 0.25° (both ends inclusive), a 360° scanner at 1°.
GEOMETRIES = {
    "180deg-360": BeamLayout(360, -math.pi / 2, math.pi / 360, 0.0, 80.0),
    "270deg-1081": BeamLayout(1081, -3 * math.pi / 4, 1.5 * math.pi / 1080, 0.02, 30.0),
    "360deg-360": BeamLayout(360, -math.pi, 2 * math.pi / 360, 0.1, 12.0),
}

ACKERMANN_DRIVE_MSG = """
## Driving command for a car-like vehicle using Ackermann steering.
float32 steering_angle          # desired virtual angle (radians)
float32 steering_angle_velocity # desired rate of change (radians/s)
float32 speed                   # desired forward speed (m/s)
float32 acceleration            # desired acceleration (m/s^2)
float32 jerk                    # desired jerk (m/s^3)
"""
ACKERMANN_STAMPED_MSG = """
## Time stamped drive command for robots with Ackermann steering.
std_msgs/Header header
AckermannDrive  drive
"""
EPISODE_GAP_S = 60.0
BAG_START_NS = 1_700_000_000_000_000_000


def writer_typestore():
    store = get_typestore(Stores.ROS2_HUMBLE)
    types = get_types_from_msg(ACKERMANN_DRIVE_MSG, "ackermann_msgs/msg/AckermannDrive")
    types |= get_types_from_msg(ACKERMANN_STAMPED_MSG, "ackermann_msgs/msg/AckermannDriveStamped")
    store.register(types)
    return store


def with_rep117(ranges: np.ndarray) -> np.ndarray:
    """The scans with the REP 117 specials a real driver writes: -inf (too close) and NaN."""
    out = np.array(ranges, np.float32)
    out[::7, 3] = -np.inf
    out[::5, 11] = np.nan
    return out


def layout_ranges(layout: BeamLayout, steps: int) -> np.ndarray:
    """float32 [steps, beams] ranges that name their beam: beam i of step t reads
    0.5 + 0.005 i + 0.001 t m (inside every geometry's limits)."""
    beams, t = np.meshgrid(np.arange(layout.num_beams), np.arange(steps))
    return (0.5 + 0.005 * beams + 0.001 * t).astype(np.float32)


def messages(
    store,
    episodes: list[Episode],
    dt: float,
    command: str = "ackermann",
    wheelbase: float = 0.33,
    layout: BeamLayout | None = None,
):
    """(topic, msgtype, stamp_ns, message) of every scan, command and odometry, in time order.

    Scan t and odometry t are stamped at the scan's time; command t half a period later (the
    controller answering scan t). ``command``: ackermann (AckermannDriveStamped on
    /ackermann_cmd), or twist or twist_stamped on /cmd_vel. ``layout``: scans of that geometry
    with ``layout_ranges`` instead of the episodes' 720-beam ones."""
    own = layout is None
    layout = layout or BeamLayout(720, -math.pi, 2 * math.pi / 720, 0.0, 10.0)
    m = store.types
    t_, h_ = m["builtin_interfaces/msg/Time"], m["std_msgs/msg/Header"]
    p_, q_, v_ = m["geometry_msgs/msg/Point"], m["geometry_msgs/msg/Quaternion"], m["geometry_msgs/msg/Vector3"]
    out = []
    for e, ep in enumerate(episodes):
        ranges = with_rep117(ep.ranges) if own else layout_ranges(layout, len(ep))
        for t in range(len(ep)):
            ns = BAG_START_NS + int(round((e * EPISODE_GAP_S + t * dt) * 1e9))
            cmd_ns = ns + int(dt * 0.5e9)

            def header(stamp: int, frame: str):
                return h_(stamp=t_(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id=frame)

            scan = m["sensor_msgs/msg/LaserScan"](
                header=header(ns, "laser"), angle_min=layout.angle_min,
                angle_max=layout.angle_min + (layout.num_beams - 1) * layout.angle_increment,
                angle_increment=layout.angle_increment, time_increment=0.0, scan_time=dt,
                range_min=layout.range_min, range_max=layout.range_max, ranges=ranges[t],
                intensities=np.zeros(0, np.float32),
            )  # fmt: skip
            out.append(("/scan", "sensor_msgs/msg/LaserScan", ns, scan))
            x, y, yaw = (float(v) for v in ep.pose[t])
            pose = m["geometry_msgs/msg/Pose"](
                position=p_(x=x, y=y, z=0.0), orientation=q_(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
            )
            cov = np.zeros(36)
            if ep.action.shape[1] == 2:  # a diff-drive robot's (v, omega): its twist as commanded
                speed, turn = (float(v) for v in ep.action[t])
                steer = math.atan2(wheelbase * turn, speed) if speed else 0.0
            else:
                speed, steer = float(ep.speed[t]), float(ep.action[t, 0])
                turn = speed * math.tan(steer) / wheelbase
            twist = m["geometry_msgs/msg/Twist"](linear=v_(x=speed, y=0.0, z=0.0), angular=v_(x=0.0, y=0.0, z=turn))
            odom = m["nav_msgs/msg/Odometry"](
                header=header(ns, "odom"), child_frame_id="base_link",
                pose=m["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
                twist=m["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov),
            )  # fmt: skip
            out.append(("/odom", "nav_msgs/msg/Odometry", ns, odom))
            if command == "ackermann":
                drive = m["ackermann_msgs/msg/AckermannDrive"](
                    steering_angle=steer, steering_angle_velocity=0.0, speed=speed, acceleration=0.0, jerk=0.0
                )
                cmd = m["ackermann_msgs/msg/AckermannDriveStamped"](header=header(cmd_ns, "base_link"), drive=drive)
                out.append(("/ackermann_cmd", "ackermann_msgs/msg/AckermannDriveStamped", cmd_ns, cmd))
            elif command == "twist_stamped":  # ROS 2 Jazzy's default for cmd_vel
                stamped = m["geometry_msgs/msg/TwistStamped"](header=header(cmd_ns, "base_link"), twist=twist)
                out.append(("/cmd_vel", "geometry_msgs/msg/TwistStamped", cmd_ns, stamped))
            else:
                out.append(("/cmd_vel", "geometry_msgs/msg/Twist", cmd_ns, twist))
    return sorted(out, key=lambda r: r[2])


def _fill(writer, store, serialize, episodes: list[Episode], dt: float, **kw) -> None:
    conns = {}
    for topic, msgtype, ns, msg in messages(store, episodes, dt, **kw):
        if topic not in conns:
            conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
        writer.write(conns[topic], ns, serialize(msg, msgtype))


def write_ros2(path: Path, episodes: list[Episode], dt: float, storage: str, **kw) -> Path:
    store = writer_typestore()
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    with Writer2(path, version=9, storage_plugin=plugin) as writer:
        _fill(writer, store, store.serialize_cdr, episodes, dt, **kw)
    return path


def write_ros1(
    path: Path, episodes: list[Episode], dt: float, compression: str = "none", chunk_bytes: int = 1 << 20, **kw
) -> Path:
    """``compression``: none, bz2 or lz4; ``chunk_bytes``: the uncompressed size that ends a chunk."""
    store = writer_typestore()
    writer = Writer1(path)
    if compression != "none":
        writer.set_compression(Writer1.CompressionFormat[compression.upper()])
    writer.chunk_threshold = chunk_bytes
    with writer:
        _fill(writer, store, store.serialize_ros1, episodes, dt, **kw)
    return path


class Room:
    """A W x H m room with a doorway in its top wall and a square pillar, in the map frame: what a
    scan of it returns (exact ranges; +inf out through the doorway) and its true occupancy."""

    W, H = 8.0, 6.0
    DOOR = (3.0, 4.0)  # x span of the doorway in the wall y = H
    PILLAR = ((5.0, 5.5), (2.0, 2.5))  # x span, y span

    def ranges(self, pose, layout: BeamLayout) -> np.ndarray:
        """float32 [num_beams] ranges of a scan taken at ``pose`` (x, y, yaw) inside the room."""
        x, y, yaw = (float(v) for v in pose)
        a = yaw + layout.angles()
        c, s = np.cos(a), np.sin(a)
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.where(c > 0, (self.W - x) / c, np.where(c < 0, -x / c, np.inf))
            ty = np.where(s > 0, (self.H - y) / s, np.where(s < 0, -y / s, np.inf))
            t = np.minimum(tx, ty)
            exit_x = x + t * c
            t = np.where((ty <= tx) & (s > 0) & (exit_x > self.DOOR[0]) & (exit_x < self.DOOR[1]), np.inf, t)
            (x0, x1), (y0, y1) = self.PILLAR  # slab test
            lo = np.maximum(np.minimum((x0 - x) / c, (x1 - x) / c), np.minimum((y0 - y) / s, (y1 - y) / s))
            hi = np.minimum(np.maximum((x0 - x) / c, (x1 - x) / c), np.maximum((y0 - y) / s, (y1 - y) / s))
        t = np.where((hi >= lo) & (lo > 0) & (lo < t), lo, t)
        return t.astype(np.float32)

    def segments(self) -> np.ndarray:
        """[S, 2, 2] the wall and pillar faces as segments (the doorway is no surface)."""
        (x0, x1), (y0, y1) = self.PILLAR
        w, h, (d0, d1) = self.W, self.H, self.DOOR
        ends = [(0, 0, w, 0), (w, 0, w, h), (0, 0, 0, h), (0, h, d0, h), (d1, h, w, h),
                (x0, y0, x1, y0), (x1, y0, x1, y1), (x0, y1, x1, y1), (x0, y0, x0, y1)]  # fmt: skip
        return np.array(ends, np.float64).reshape(-1, 2, 2)

    def distance_to_surface(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Metres from points to the nearest wall or pillar face; 0 inside the (solid) pillar."""
        pts = np.stack([x, y], -1)[..., None, :]
        a, b = self.segments()[:, 0], self.segments()[:, 1]
        u = np.clip(((pts - a) * (b - a)).sum(-1) / ((b - a) ** 2).sum(-1), 0, 1)
        d = np.linalg.norm(pts - (a + u[..., None] * (b - a)), axis=-1).min(-1)
        (x0, x1), (y0, y1) = self.PILLAR
        return np.where((x > x0) & (x < x1) & (y > y0) & (y < y1), 0.0, d)

    def occupancy(self, resolution: float) -> OccupancyMap:
        """The true map: walls and pillar 0.1 m thick occupied, everything else free (beyond the
        doorway the world is open)."""
        margin = 12.0  # beyond any ray's reach
        origin = (-margin, -margin)
        shape = (int((self.H + 2 * margin) / resolution), int((self.W + 2 * margin) / resolution))
        i, j = np.indices(shape)
        x, y = origin[0] + (j + 0.5) * resolution, origin[1] + (i + 0.5) * resolution
        grid = np.where(self.distance_to_surface(x, y) < 0.1, 100, 0)
        return OccupancyMap(grid=grid.astype(np.int8), resolution=resolution, origin=(*origin, 0.0))

    def loop(self, steps: int) -> np.ndarray:
        """float64 [steps, 3] poses driving once around the room 1.5 m from its walls, facing ahead."""
        corners = np.array([[1.5, 1.5], [6.5, 1.5], [6.5, 4.5], [1.5, 4.5], [1.5, 1.5]])
        legs = np.hypot(*np.diff(corners, axis=0).T)
        d = np.linspace(0, legs.sum(), steps, endpoint=False)
        leg = np.searchsorted(np.cumsum(legs), d, side="right")
        start = np.concatenate([[0], np.cumsum(legs)])[leg]
        heading = np.diff(corners, axis=0)[leg] / legs[leg, None]
        xy = corners[leg] + heading * (d - start)[:, None]
        return np.column_stack([xy, np.arctan2(heading[:, 1], heading[:, 0])])

    def scanned(self, layout: BeamLayout, steps: int = 24) -> tuple[np.ndarray, np.ndarray]:
        """The room scanned once around its loop: poses [steps, 3] and ranges [steps, beams]."""
        pose = self.loop(steps)
        return pose, np.stack([self.ranges(p, layout) for p in pose])
