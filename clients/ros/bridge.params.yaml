# Every parameter of `pact ros bridge` with its default (clients/ros/params.py owns them).
#   pact ros bridge --params-file bridge.params.yaml
# Floats must be written as floats (2.0, not 2): ROS parameters are typed.
pact_bridge:
  ros__parameters:
    robot_id: robot1                   # the robot's id on PACT: pact/<robot_id>/scan, ...
    connect: tcp/127.0.0.1:7447        # Zenoh endpoint(s) of the PACT stack, comma-separated
    zenoh_config: ""                   # Zenoh config file (mTLS identity, docs/security.md); "" = $ZENOH_CONFIG or none
    scan_topic: scan                   # sensor_msgs/LaserScan in (sensor-data QoS), any geometry
    cmd_vel_topic: cmd_vel             # geometry_msgs/TwistStamped out
    cmd_vel_stamped: true              # false: geometry_msgs/Twist (bases of ROS 2 Humble)
    ackermann_topic: ackermann_cmd     # ackermann_msgs/AckermannDriveStamped out, where installed
    odom_topic: pact/odom              # nav_msgs/Odometry out, odom -> base_link
    map_topic: pact/local_map          # nav_msgs/OccupancyGrid out, in base_link
    unobserved_cells: predicted        # or unknown: -1 where no scan the mapping head holds saw the cell
    diagnostics_topic: /diagnostics    # diagnostic_msgs/DiagnosticArray out, once a second
    publish_tf: true                   # odom -> base_link on /tf, where tf2_msgs is installed
    odom_frame: odom
    base_frame: base_link
    wheelbase: 0.33                    # m
    speed: 2.5                         # m/s of every drive command (the model steers)
    max_steering: 0.3796               # rad (21.75 degrees)
    max_speed: 1.5                     # m/s, a (v, omega) model's (differential drive) either way
    max_turn_rate: 2.0                 # rad/s, a (v, omega) model's either way
    budget_ms: 76.923                  # an action later than this after its scan stops the base
    command_timeout_s: 0.25            # no action at all for this long stops the base
    stop_rate_hz: 13.0                 # how often the stop is repeated while stopped
    odom_step_std_xy: 0.03             # m of odometry drift per step (covariance)
    odom_step_std_yaw: 0.01            # rad of heading drift per step
