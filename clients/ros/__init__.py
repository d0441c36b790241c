"""`pact ros bridge`: a ROS 2 robot on PACT without writing code.

One rclpy node per robot turns the robot's ``sensor_msgs/LaserScan`` into PACT scans over Zenoh
and the served answers into the messages a ROS 2 stack expects: ``/cmd_vel`` (and Ackermann
commands where ``ackermann_msgs`` exists), ``nav_msgs/Odometry``, an ``OccupancyGrid`` local
map and ``/diagnostics``. Needs rclpy (the ``ros`` extra or a system ROS install), never torch,
onnxruntime or the simulator's compiled code. docs/ros.md walks a robot through it.
"""
