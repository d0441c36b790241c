"""A ROS 2 node that answers every LaserScan on ``scan`` with a TwistStamped on ``cmd_vel``
carrying its stamp, and does nothing else: the cost of the ROS hops alone, the floor under what
`pact ros bridge` adds (loadtests/ros_latency.py runs it beside the bridge).

    python loadtests/ros_echo.py --ros-args -r __ns:=/echo
"""

from __future__ import annotations

import sys


def main() -> None:
    import rclpy
    from geometry_msgs.msg import TwistStamped
    from rclpy.qos import QoSProfile, qos_profile_sensor_data
    from sensor_msgs.msg import LaserScan

    from clients.ros.bridge import spin_until_shutdown

    rclpy.init(args=sys.argv)
    node = rclpy.create_node("pact_ros_echo")
    pub = node.create_publisher(TwistStamped, "cmd_vel", QoSProfile(depth=1))

    def answer(scan: LaserScan) -> None:
        reply = TwistStamped()
        reply.header = scan.header
        reply.twist.linear.x = 1.0  # a drive command, as the bridge's answers are
        pub.publish(reply)

    node.create_subscription(LaserScan, "scan", answer, qos_profile_sensor_data)
    spin_until_shutdown(node)


if __name__ == "__main__":
    main()
