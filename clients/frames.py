"""Our poses, stamps and local maps in ROS's conventions (REP 103, REP 105), both ways (the one
owner of them: the ROS bridge and the log tools both use it; numpy only).

Frames: poses are ``odom`` -> ``base_link`` (REP 105; the dataset's map frame or the served
odometry's frame is the ``odom`` frame). A local map (sim/localmap.py: rows along +x, columns
along +y, robot-centred) becomes a ``nav_msgs/OccupancyGrid`` in ``base_link``: that grid's
cell (0, 0) sits at ``info.origin`` and its data is row-major with rows along +y and columns
along +x (REP 103), so it is the transpose of ours, its origin (-extent/2, -extent/2).
"""

from __future__ import annotations

import math

import numpy as np

ODOM_FRAME = "odom"
BASE_FRAME = "base_link"


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` about +z."""
    return 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)


def quaternion_yaw(x: float, y: float, z: float, w: float) -> float:
    """The rotation about +z of a quaternion (roll and pitch, ~0 for a ground robot, dropped)."""
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def split_stamp(ns: int) -> tuple[int, int]:
    """builtin_interfaces/Time (sec, nanosec) of ``ns`` nanoseconds."""
    return int(ns) // 1_000_000_000, int(ns) % 1_000_000_000


def stamp_ns(sec: int, nanosec: int) -> int:
    return int(sec) * 1_000_000_000 + int(nanosec)


def grid_from_local_map(local_map: np.ndarray, extent_m: float) -> tuple[np.ndarray, float, tuple[float, float]]:
    """(row-major REP 103 cells, resolution, origin xy in base_link) of a local map [r, c]."""
    size = local_map.shape[0]
    return np.ascontiguousarray(np.asarray(local_map).T), extent_m / size, (-extent_m / 2, -extent_m / 2)
