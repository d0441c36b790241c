"""The bridge's pieces without a ROS graph: message conversions, the fail-safe's decisions, and
that the robot side imports none of the serving or training stack."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="the ROS 2 wheels are installed by `make install` (the ros extra)")

from clients.ros import convert  # noqa: E402
from clients.ros.failsafe import FailSafe  # noqa: E402
from clients.ros.params import BridgeParams  # noqa: E402
from server import protocol  # noqa: E402
from sim.ackermann import steering_angle  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

MS = 1_000_000
PARAMS = BridgeParams()


def test_the_fail_safe_stops_on_a_late_action_and_resumes_on_a_timely_one():
    f = FailSafe(budget_s=0.077, command_timeout_s=0.25, start_ns=0)
    f.scan_sent(0, 0)
    assert not f.must_stop(70 * MS)
    assert f.action(0, 70 * MS)
    f.scan_sent(1, 77 * MS)
    assert f.must_stop(77 * MS + 78 * MS)  # scan 1 unanswered past the budget
    f.scan_sent(2, 154 * MS)
    assert f.action(2, 160 * MS)  # scan 2's action answers for scan 1 too: on time again
    assert not f.action(1, 161 * MS)  # an older action after a newer one is not a command
    assert not f.must_stop(200 * MS)
    assert f.must_stop(160 * MS + 251 * MS)  # then silence: no scans, no actions


def test_a_bridge_that_never_hears_an_action_stops_the_base():
    f = FailSafe(budget_s=0.077, command_timeout_s=0.25, start_ns=0)
    assert f.next_deadline_ns() == 250 * MS
    assert not f.must_stop(200 * MS) and f.must_stop(300 * MS)


def test_the_watchdog_sleeps_until_the_oldest_unanswered_scan_is_due():
    f = FailSafe(budget_s=0.077, command_timeout_s=0.25, start_ns=0)
    f.scan_sent(0, 10 * MS)
    f.scan_sent(1, 87 * MS)
    assert f.next_deadline_ns() == 87 * MS
    f.action(0, 20 * MS)
    assert f.next_deadline_ns() == 164 * MS


def test_a_drive_command_is_the_bicycle_model_and_inverts():
    msg = convert.drive_command(0.2, 2.5, PARAMS, 5 * 10**9 + 7)
    assert msg.twist.linear.x == 2.5
    assert msg.twist.angular.z == pytest.approx(2.5 * math.tan(0.2) / PARAMS.wheelbase)
    assert steering_angle(msg.twist.angular.z, 2.5, PARAMS.wheelbase) == pytest.approx(0.2)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (5, 7)


def test_the_occupancy_grid_is_the_transpose_with_its_origin_behind_and_right():
    occupancy = np.zeros((64, 64), np.uint8)
    occupancy[63, 10] = 100  # far ahead (+x), a little right of the centre line (-y)
    out = protocol.MapOut("r1", 3, 10**9, "a", {}, occupancy=occupancy, extent_m=15.0)
    grid = convert.occupancy_grid(out, PARAMS)
    data = np.frombuffer(grid.data, np.int8).reshape(grid.info.height, grid.info.width)
    row, col = np.argwhere(data == 100)[0]
    res = grid.info.resolution
    x = grid.info.origin.position.x + (col + 0.5) * res
    y = grid.info.origin.position.y + (row + 0.5) * res
    assert x == pytest.approx((63 + 0.5) * res - 7.5) and y == pytest.approx((10 + 0.5) * res - 7.5)
    assert grid.header.frame_id == "base_link" and grid.info.origin.orientation.w == 1.0


def test_cells_no_held_scan_observed_can_be_sent_as_unknown():
    occupancy = np.full((64, 64), 30, np.uint8)
    observed = np.zeros((64, 64), bool)
    observed[32:, 20:40] = True  # ahead of the robot
    out = protocol.MapOut("r1", 3, 10**9, "a", {}, occupancy=occupancy, extent_m=15.0, observed=observed)
    guessed = np.frombuffer(convert.occupancy_grid(out, PARAMS).data, np.int8)
    assert (guessed == 30).all()  # the default: the head's guess everywhere
    unknown = dataclasses.replace(PARAMS, unobserved_cells="unknown")
    grid = np.frombuffer(convert.occupancy_grid(out, unknown).data, np.int8).reshape(64, 64)
    np.testing.assert_array_equal(grid == -1, ~observed.T)  # the grid is the transpose (REP 103 rows along +y)
    with pytest.raises(ValueError, match="unobserved_cells"):
        BridgeParams(unobserved_cells="blank")


def test_odometry_covariance_grows_with_the_steps_integrated():
    pose = protocol.PoseOut("r1", 1, 0, "a", {}, x=1.0, y=2.0, theta=math.pi / 2, delta=(0.19, 0.0, 0.01), steps=4)
    odom = convert.odometry(pose, 1 / 13, PARAMS)
    assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "base_link")
    assert odom.pose.covariance[0] == pytest.approx(4 * PARAMS.odom_step_std_xy**2)
    assert odom.twist.twist.linear.x == pytest.approx(0.19 * 13)
    q = odom.pose.pose.orientation
    assert 2 * math.atan2(q.z, q.w) == pytest.approx(math.pi / 2)


def test_robot_side_code_imports_no_serving_or_training_libraries():
    heavy = ("torch", "onnxruntime", "onnx", "numba", "scipy", "matplotlib", "fastapi")
    probe = f"import sys, clients.ros.bridge; print([m for m in {heavy!r} if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"


def test_the_example_params_file_lists_every_parameter_with_its_default():
    import yaml

    example = yaml.safe_load((ROOT / "clients" / "ros" / "bridge.params.yaml").read_text())
    listed = example["pact_bridge"]["ros__parameters"]
    defaults = dataclasses.asdict(BridgeParams())
    assert listed.keys() == defaults.keys()
    for name, value in defaults.items():
        assert listed[name] == (pytest.approx(value, abs=1e-3) if isinstance(value, float) else value), name
