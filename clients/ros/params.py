"""The bridge's ROS parameters: names, defaults and what each means (the one owner of them).

Set them in a params YAML (``clients/ros/bridge.params.yaml`` is the example), with
``--ros-args -p name:=value``, or for the robot id and endpoint with `pact ros bridge` flags.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from clients.frames import BASE_FRAME, ODOM_FRAME
from server.transport import DEFAULT_ENDPOINT
from sim.sensor import SCAN_RATE_HZ

NODE_NAME = "pact_bridge"


UNOBSERVED_CELLS = ("predicted", "unknown")


@dataclass(frozen=True)
class BridgeParams:
    """Everything the bridge reads at start-up. Topic names are relative, so a node started in
    a namespace (``-r __ns:=/robot1``) serves ``/robot1/scan`` and so on."""

    robot_id: str = "robot1"
    connect: str = DEFAULT_ENDPOINT  # Zenoh endpoint(s) of the PACT stack, comma-separated
    # A Zenoh config file (this robot's mTLS identity from `pact security init`, docs/security.md);
    # "" = $ZENOH_CONFIG or none. Its endpoints are used where ``connect`` is "".
    zenoh_config: str = ""
    scan_topic: str = "scan"
    cmd_vel_topic: str = "cmd_vel"
    cmd_vel_stamped: bool = True  # TwistStamped (Nav2 on Jazzy and later); False: Twist (Humble bases)
    ackermann_topic: str = "ackermann_cmd"  # used only where ackermann_msgs is importable
    odom_topic: str = "pact/odom"
    map_topic: str = "pact/local_map"
    # What the local map says of a cell none of the scans the mapping head holds observed: its
    # guess ("predicted"), or -1 ("unknown", as a grid built from the scans alone would). Heads
    # without a memory of scans (mapping_memory_scans 0) send no such cells: their map is all guess.
    unobserved_cells: str = "predicted"  # one of UNOBSERVED_CELLS
    diagnostics_topic: str = "/diagnostics"
    publish_tf: bool = True  # odom -> base_link on /tf, where tf2_msgs is importable
    odom_frame: str = ODOM_FRAME
    base_frame: str = BASE_FRAME
    wheelbase: float = 0.33  # m, front to rear axle (MuSHR)
    speed: float = 2.5  # m/s, the speed every drive command of a model that steers carries
    max_steering: float = math.radians(21.75)  # rad; the model's steering is clamped to this
    # A model of a differential-drive robot (pact sim record / data import --robot diffdrive)
    # answers (v, omega): sent as they are on cmd_vel, clamped to these.
    max_speed: float = 1.5  # m/s, either way
    max_turn_rate: float = 2.0  # rad/s, either way
    budget_ms: float = 1000.0 / SCAN_RATE_HZ  # an action later than this after its scan is a miss
    command_timeout_s: float = 0.25  # no action at all for this long (no scans either) -> stop
    stop_rate_hz: float = SCAN_RATE_HZ  # how often the stop is repeated while stopped
    # Odometry covariance: the integrated pose is dead reckoning, so its variance grows with
    # every step. Deliberately loose, not a fit to the simulator: there the default model drifts
    # about 0.2 mm a step (RPE 0.08 % of 0.19 m), on a real robot's log it has never seen metres
    # over 30 scans (model card). Set them from `pact eval` on the robot's own log (RPE x step
    # length). z, roll and pitch are not measured (a planar model).
    odom_step_std_xy: float = 0.03  # m per step
    odom_step_std_yaw: float = 0.01  # rad per step

    def __post_init__(self) -> None:
        positive = ("wheelbase", "speed", "max_steering", "max_speed", "max_turn_rate", "budget_ms",
                    "command_timeout_s", "stop_rate_hz")  # fmt: skip
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"parameter {name} must be a positive number, got {value}")
        if self.unobserved_cells not in UNOBSERVED_CELLS:
            raise ValueError(
                f"parameter unobserved_cells must be one of {UNOBSERVED_CELLS}, got {self.unobserved_cells!r}"
            )

    @property
    def endpoints(self) -> list[str]:
        return [e.strip() for e in self.connect.split(",") if e.strip()]


def declare(node) -> BridgeParams:
    """Declare every parameter on ``node`` (so `ros2 param list` shows them) and read them back;
    the node's parameter overrides (`pact ros bridge` flags) win over the params file."""
    defaults = BridgeParams()
    return BridgeParams(
        **{f.name: node.declare_parameter(f.name, getattr(defaults, f.name)).value for f in fields(BridgeParams)}
    )
