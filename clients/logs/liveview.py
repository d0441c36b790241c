"""``pact view live``: every served robot in Foxglove, live from Zenoh (foxglove-sdk WebSocket
server on 127.0.0.1).

Per robot, in Foxglove's own schemas: ``/<robot>/scan`` (LaserScan in ``base_link``),
``/<robot>/tf`` (FrameTransform ``<robot>/odom`` -> ``<robot>/base_link`` from the served
odometry, so the 3D panel draws the scan where the robot is), ``/<robot>/pose`` (PoseInFrame, the
path), ``/<robot>/map`` (Grid of the predicted local map, REP 103 cells as in
clients/frames.py) and JSON ``/<robot>/action`` and ``/<robot>/latency`` (ms per stage).
"""

from __future__ import annotations

import threading

import foxglove
import numpy as np
from foxglove import channels
from foxglove import messages as fm

from clients.frames import BASE_FRAME, ODOM_FRAME, grid_from_local_map, split_stamp, yaw_quaternion
from clients.logs.traffic import Follower, Message, stage_latency_ms
from server.transport import ZenohOptions


def _time(ns: int) -> fm.Timestamp:
    sec, nsec = split_stamp(ns)
    return fm.Timestamp(sec=sec, nsec=nsec)


def _placement(x: float, y: float, yaw: float) -> tuple[fm.Vector3, fm.Quaternion]:
    """Position and rotation apart: foxglove's Pose does not give its fields back to read."""
    qx, qy, qz, qw = yaw_quaternion(yaw)
    return fm.Vector3(x=x, y=y, z=0.0), fm.Quaternion(x=qx, y=qy, z=qz, w=qw)


def _pose(x: float, y: float, yaw: float) -> fm.Pose:
    position, orientation = _placement(x, y, yaw)
    return fm.Pose(position=position, orientation=orientation)


class RobotChannels:
    """One robot's channels, created when its first message arrives."""

    def __init__(self, robot: str):
        self.odom, self.base = f"{robot}/{ODOM_FRAME}", f"{robot}/{BASE_FRAME}"
        self.scan = channels.LaserScanChannel(f"/{robot}/scan")
        self.tf = channels.FrameTransformChannel(f"/{robot}/tf")
        self.pose = channels.PoseInFrameChannel(f"/{robot}/pose")
        self.map = channels.GridChannel(f"/{robot}/map")
        self.action = foxglove.Channel(f"/{robot}/action", message_encoding="json")
        self.latency = foxglove.Channel(f"/{robot}/latency", message_encoding="json")

    def log(self, m: Message) -> None:
        v = m.value
        t = _time(v.stamp_ns)
        if m.topic == "scan":
            end = v.angle_min + v.angle_increment * (v.num_beams - 1)
            self.scan.log(fm.LaserScan(timestamp=t, frame_id=self.base, pose=_pose(0.0, 0.0, 0.0),
                                       start_angle=v.angle_min, end_angle=end, ranges=v.ranges.tolist(),
                                       intensities=[]), log_time=v.stamp_ns)  # fmt: skip
        elif m.topic == "pose":
            position, rotation = _placement(v.x, v.y, v.theta)
            self.tf.log(fm.FrameTransform(timestamp=t, parent_frame_id=self.odom, child_frame_id=self.base,
                                          translation=position, rotation=rotation),
                        log_time=v.stamp_ns)  # fmt: skip
            pose = fm.Pose(position=position, orientation=rotation)
            self.pose.log(fm.PoseInFrame(timestamp=t, frame_id=self.odom, pose=pose), log_time=v.stamp_ns)
        elif m.topic == "map":
            cells, resolution, (ox, oy) = grid_from_local_map(v.occupancy, v.extent_m)
            field = fm.PackedElementField(name="occupancy", offset=0, type=fm.PackedElementFieldNumericType.Uint8)
            self.map.log(fm.Grid(timestamp=t, frame_id=self.base, pose=_pose(ox, oy, 0.0), column_count=cells.shape[1],
                                 cell_size=fm.Vector2(x=resolution, y=resolution), row_stride=cells.shape[1],
                                 cell_stride=1, fields=[field], data=np.ascontiguousarray(cells, np.uint8).tobytes()),
                         log_time=v.stamp_ns)  # fmt: skip
        else:
            self.action.log({"seq": v.seq, "action": v.action.tolist()}, log_time=v.stamp_ns)
            self.latency.log({"seq": v.seq, **stage_latency_ms(v.stamps)}, log_time=v.stamp_ns)


class LiveView:
    """The WebSocket server and the Zenoh follower feeding it; ``close()`` stops both."""

    def __init__(self, port: int, robots: list[str] | None, options: ZenohOptions):
        self.server = foxglove.start_server(name="pact", host="127.0.0.1", port=port)
        self.port = self.server.port
        self.robots: dict[str, RobotChannels] = {}
        self.lock = threading.Lock()
        self.follower = Follower(self._log, robots, options)

    def _log(self, m: Message) -> None:
        with self.lock:
            channel = self.robots.get(m.robot)
            if channel is None:
                channel = self.robots[m.robot] = RobotChannels(m.robot)
        channel.log(m)

    def close(self) -> None:
        self.follower.close()
        self.server.stop()
