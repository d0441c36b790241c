"""The ROS message types the log tools read and write, in one typestore.

ROS 2 Humble's standard messages plus ``ackermann_msgs``, which no rosbags store ships: bags
that embed their definitions (ROS 1, MCAP) bring their own, and this store decodes the rest.
The MCAP writers take their schema text from the same store, so what we write is exactly what
a ROS 2 node of these types would.
"""

from __future__ import annotations

from functools import cache

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

# ackermann_msgs 2.0 (ros-drivers/ackermann_msgs), field for field.
ACKERMANN_MSGS = {
    "ackermann_msgs/msg/AckermannDrive": (
        "float32 steering_angle\nfloat32 steering_angle_velocity\nfloat32 speed\nfloat32 acceleration\nfloat32 jerk\n"
    ),
    "ackermann_msgs/msg/AckermannDriveStamped": "std_msgs/Header header\nAckermannDrive drive\n",
}

LASER_SCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"
OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
ACKERMANN_STAMPED = "ackermann_msgs/msg/AckermannDriveStamped"
ACKERMANN = "ackermann_msgs/msg/AckermannDrive"
TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"


@cache
def typestore() -> Typestore:
    """ROS 2 Humble's types with ackermann_msgs registered."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict = {}
    for name, text in ACKERMANN_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def ros2_msgdef(typename: str) -> str:
    """The ``ros2msg`` schema text of ``typename`` (with its dependencies) for an MCAP channel."""
    return typestore().generate_msgdef(typename, ros_version=2)[0]
