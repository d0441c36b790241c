"""An MCAP robot log with ROS 2 message encodings, which Foxglove opens as it opens a ros2 bag.

Topics: ``/scan`` (sensor_msgs/LaserScan in ``base_link``), ``/odom`` (nav_msgs/Odometry,
``odom`` -> ``base_link``) with the same transform on ``/tf`` so the 3D panel places the scan,
``/local_map`` (nav_msgs/OccupancyGrid in ``base_link``, see clients/frames.py),
``/ackermann_cmd`` (the action) and ``/latency`` (diagnostic_msgs/DiagnosticArray, one value per
pipeline stage in ms). The file is written under a temporary name and renamed when closed, so a
killed writer leaves no file that reads as a finished log; the leftover ``.tmp-<name>-<pid>`` is
kept (it may hold the only copy of a recording, and ``pact data import`` reads such a file front
to back) and never blocks a rerun, which writes under its own pid.
"""

from __future__ import annotations

import os
from pathlib import Path
from types import TracebackType

import numpy as np
from mcap_ros2.writer import Writer

from clients.frames import BASE_FRAME, ODOM_FRAME, grid_from_local_map, split_stamp, yaw_quaternion
from clients.logs import rosmsgs
from sim.dataset import TMP_PREFIX
from sim.sensor import BeamLayout

TOPICS = {
    "scan": ("/scan", rosmsgs.LASER_SCAN),
    "odom": ("/odom", rosmsgs.ODOMETRY),
    "tf": ("/tf", rosmsgs.TF_MESSAGE),
    "map": ("/local_map", rosmsgs.OCCUPANCY_GRID),
    "action": ("/ackermann_cmd", rosmsgs.ACKERMANN_STAMPED),
    "latency": ("/latency", "diagnostic_msgs/msg/DiagnosticArray"),
}
_ZERO_COVARIANCE = [0.0] * 36


def _header(ns: int, frame: str) -> dict:
    sec, nanosec = split_stamp(ns)
    return {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": frame}


def _vector(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> dict:
    return {"x": float(x), "y": float(y), "z": float(z)}


def _quaternion(yaw: float) -> dict:
    return dict(zip("xyzw", yaw_quaternion(float(yaw)), strict=True))


class McapLog:
    """``with McapLog(path) as log: log.scan(...); log.pose(...)``; stamps are ns since the epoch."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.tmp = self.path.with_name(f"{TMP_PREFIX}{self.path.name}-{os.getpid()}")
        self.file = open(self.tmp, "wb")  # noqa: SIM115 - closed in close(), renamed only when complete
        self.writer = Writer(self.file)
        self.schemas: dict[str, object] = {}
        self.counts: dict[str, int] = {}

    def _write(self, kind: str, message: dict, ns: int, robot: str) -> None:
        """``robot`` non-empty: the topic goes under ``/<robot>`` (a log of several robots)."""
        topic, typename = TOPICS[kind]
        schema = self.schemas.get(typename)
        if schema is None:
            schema = self.schemas[typename] = self.writer.register_msgdef(typename, rosmsgs.ros2_msgdef(typename))
        name = f"/{robot}{topic}" if robot else topic
        self.writer.write_message(name, schema, message, log_time=int(ns), publish_time=int(ns))
        self.counts[kind] = self.counts.get(kind, 0) + 1

    def scan(self, ns: int, ranges: np.ndarray, layout: BeamLayout, robot: str = "") -> None:
        last = layout.angle_min + layout.angle_increment * (layout.num_beams - 1)
        self._write("scan", {
            "header": _header(ns, BASE_FRAME), "angle_min": layout.angle_min, "angle_max": last,
            "angle_increment": layout.angle_increment, "time_increment": 0.0, "scan_time": 0.0,
            "range_min": layout.range_min, "range_max": layout.range_max,
            "ranges": np.asarray(ranges, np.float32).tolist(), "intensities": [],
        }, ns, robot)  # fmt: skip

    def pose(self, ns: int, x: float, y: float, yaw: float, speed: float = 0.0, robot: str = "") -> None:
        """The robot's pose as Odometry and as the odom -> base_link transform."""
        pose = {"position": _vector(x, y), "orientation": _quaternion(yaw)}
        twist = {"linear": _vector(speed), "angular": _vector()}
        self._write("odom", {
            "header": _header(ns, ODOM_FRAME), "child_frame_id": BASE_FRAME,
            "pose": {"pose": pose, "covariance": _ZERO_COVARIANCE},
            "twist": {"twist": twist, "covariance": _ZERO_COVARIANCE},
        }, ns, robot)  # fmt: skip
        transform = {"translation": _vector(x, y), "rotation": _quaternion(yaw)}
        tf = {"header": _header(ns, ODOM_FRAME), "child_frame_id": BASE_FRAME, "transform": transform}
        self._write("tf", {"transforms": [tf]}, ns, robot)

    def local_map(self, ns: int, occupancy: np.ndarray, extent_m: float, robot: str = "") -> None:
        """A local map in our convention (sim/localmap.py), values 0..100 (percent occupied), -1 unknown."""
        cells, resolution, (ox, oy) = grid_from_local_map(occupancy, extent_m)
        info = {
            "map_load_time": _header(ns, "")["stamp"], "resolution": resolution, "width": cells.shape[1],
            "height": cells.shape[0], "origin": {"position": _vector(ox, oy), "orientation": _quaternion(0.0)},
        }  # fmt: skip
        data = cells.astype(np.int8).ravel().tolist()
        self._write("map", {"header": _header(ns, BASE_FRAME), "info": info, "data": data}, ns, robot)

    def action(self, ns: int, steering: float, speed: float = 0.0, robot: str = "") -> None:
        drive = {"steering_angle": float(steering), "steering_angle_velocity": 0.0, "speed": float(speed),
                 "acceleration": 0.0, "jerk": 0.0}  # fmt: skip
        self._write("action", {"header": _header(ns, BASE_FRAME), "drive": drive}, ns, robot)

    def latency(self, ns: int, stages_ms: dict[str, float], robot: str = "") -> None:
        """Milliseconds from the scan being sent to each stage (server/protocol.py's stamps)."""
        name = robot or "pact"
        values = [{"key": k, "value": f"{v:.3f}"} for k, v in stages_ms.items()]
        status = {"level": 0, "name": f"{name} latency (ms)", "message": "", "hardware_id": name}
        status["values"] = values
        self._write("latency", {"header": _header(ns, ""), "status": [status]}, ns, robot)

    def close(self) -> Path:
        """Finish the file and give it its name; returns the path."""
        self.writer.finish()
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()
        os.replace(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        self.file.close()
        self.tmp.unlink(missing_ok=True)

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, kind: type | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()
