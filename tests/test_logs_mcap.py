"""MCAP out: `pact data export` and a recorded served run, read back with the mcap library's reader
and decoded by mcap-ros2-support to the values that went in."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from clients_fixtures import Responder
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from model_fixtures import record
from server_fixtures import Driver, RobotFleet, Stack, small_bundle, wait_until, watch_for_strays  # noqa: F401

from clients.client import PactClient
from clients.logs.export import START_NS, export_episode
from clients.stack import endpoint
from server.protocol import STAMP_SCAN_SENT
from server.transport import LEARN_SUBSCRIBERS_S
from sim.dataset import open_dataset
from sim.labels import occupancy_grid_values


def read_back(path) -> dict[str, list]:
    """topic -> decoded ROS 2 messages, in log-time order."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for _schema, channel, _message, decoded in make_reader(
            f, decoder_factories=[DecoderFactory()]
        ).iter_decoded_messages():
            out.setdefault(channel.topic, []).append(decoded)
    return out


def _yaw(q) -> float:
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))


def test_an_exported_episode_reads_back_as_ros2_messages_with_the_same_values(tmp_path):
    ds = open_dataset(record(tmp_path / "sim", episodes=2, max_steps=15))
    ep = ds.load(ds.episode_names()[1])
    summary = export_episode(tmp_path / "sim", 1, tmp_path / "ep.mcap")
    assert summary["steps"] == len(ep) and not list(tmp_path.glob(".tmp-*"))
    got = read_back(tmp_path / "ep.mcap")
    topics = ("/scan", "/odom", "/tf", "/local_map", "/ackermann_cmd")
    assert {k: len(v) for k, v in got.items()} == dict.fromkeys(topics, len(ep))
    for t in range(len(ep)):
        scan, odom, grid = got["/scan"][t], got["/odom"][t], got["/local_map"][t]
        stamp = scan.header.stamp.sec * 10**9 + scan.header.stamp.nanosec
        assert stamp == START_NS + round(ep.time[t] * 1e9) and scan.header.frame_id == "base_link"
        np.testing.assert_array_equal(np.asarray(scan.ranges, np.float32), ep.ranges[t])
        assert scan.angle_min == pytest.approx(ds.sensor["angle_min"]) and len(scan.ranges) == 720
        p = odom.pose.pose
        assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "base_link")
        assert (p.position.x, p.position.y) == pytest.approx(tuple(ep.pose[t, :2].astype(float)), abs=1e-9)
        assert _yaw(p.orientation) == pytest.approx(float(ep.pose[t, 2]), abs=1e-6)
        assert got["/ackermann_cmd"][t].drive.steering_angle == pytest.approx(float(ep.action[t, 0]), abs=1e-7)
        # REP 103: rows along +y, columns along +x, cell (0, 0) at the origin -> our map transposed.
        info = grid.info
        assert (info.width, info.height, info.resolution) == (64, 64, pytest.approx(15 / 64))
        assert (info.origin.position.x, info.origin.position.y) == (-7.5, -7.5)
        cells = np.asarray(grid.data, np.int8).reshape(info.height, info.width)
        np.testing.assert_array_equal(cells, occupancy_grid_values(ep.local_map[t]).T)  # 0, 100, -1 unknown
        assert set(np.unique(cells)) <= {-1, 0, 100}


@pytest.mark.timeout(120)
def test_a_recorded_served_run_reads_back_with_its_scans_actions_poses_maps_and_latency(tmp_path):
    responder = Responder("car")
    try:
        done = subprocess.run(
            [sys.executable, "-m", "pact", "robot", "sim", "--duration", "3", "--robot-id", "car", "--seed", "3",
             "--connect", endpoint(responder.port), "--record", str(tmp_path / "run.mcap")],
            capture_output=True, text=True, timeout=100,
        )  # fmt: skip
        scans = {s.seq: s for s in responder.scans}
    finally:
        responder.close()
    assert done.returncode == 0, done.stderr[-3000:]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]
    got = read_back(tmp_path / "run.mcap")
    assert {"/scan", "/odom", "/tf", "/local_map", "/ackermann_cmd", "/latency"} <= got.keys()
    by_stamp = {s.stamp_ns: s for s in scans.values()}
    assert len(got["/scan"]) >= len(scans) - 3  # the recorder may join a tick or two after the robot
    for msg in got["/scan"]:
        sent = by_stamp[msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec]
        np.testing.assert_array_equal(np.asarray(msg.ranges, np.float32), sent.ranges)
    seq_of = {s.stamp_ns: s.seq for s in scans.values()}
    for cmd, odom in zip(got["/ackermann_cmd"], got["/odom"], strict=False):
        seq = seq_of[cmd.header.stamp.sec * 10**9 + cmd.header.stamp.nanosec]  # the responder steers seq / 1000
        assert cmd.drive.steering_angle == pytest.approx(seq / 1000, abs=1e-6)
        assert odom.pose.pose.position.x == float(seq_of[odom.header.stamp.sec * 10**9 + odom.header.stamp.nanosec])
    assert all(set(np.asarray(g.data).tolist()) == {50} for g in got["/local_map"])
    latency = [float(v.value) for m in got["/latency"] for v in m.status[0].values if v.key == "head_done"]
    assert len(latency) == len(got["/ackermann_cmd"]) and all(0 < ms < 1000 for ms in latency)


def _ns(header) -> int:
    return header.stamp.sec * 10**9 + header.stamp.nanosec


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_recording_of_the_real_serving_stack_holds_what_the_robot_sent_and_got(small_bundle, tmp_path):  # noqa: F811
    """`pact data record` beside backbone, heads and monitor: each recorded message is the scan
    the robot sent or the reply it got, at that scan's stamp, once."""
    stack, out = Stack(small_bundle, tmp_path), tmp_path / "run.mcap"
    stack.start_all()
    fleet = stack.fleet(["car"])
    try:
        recorder = subprocess.Popen(
            [sys.executable, "-m", "pact", "data", "record", "--robot", "car", "--out", str(out),
             "--connect", stack.endpoint], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        wait_until(lambda: list(tmp_path.glob(".tmp-run.mcap-*")), 60, "the recorder to start")
        # The recorder's subscriptions must reach the heads, which nothing outside them shows.
        time.sleep(LEARN_SUBSCRIBERS_S)
        driver = Driver(fleet)
        driver.scans(["car"], 30)
        driver.wait_outputs(["car"], timeout=60)
        watch_for_strays()  # the recorder gets the last replies as the robot did
        recorder.send_signal(signal.SIGINT)  # Ctrl-C finishes the file
        printed, err = recorder.communicate(timeout=60)
        replies = {t: {m.stamp_ns: m for m in fleet.outputs("car", t)} for t in ("action", "pose", "map")}
    finally:
        fleet.close()
        stack.stop_all()
    assert recorder.returncode == 0, err[-3000:]
    got = read_back(out)
    assert json.loads(printed)["messages"] == {
        kind: len(got[topic]) for kind, topic in (("scan", "/scan"), ("action", "/ackermann_cmd"), ("odom", "/odom"),
                                                  ("tf", "/tf"), ("map", "/local_map"), ("latency", "/latency"))
    }  # fmt: skip
    sent = driver.sent["car"]
    stamps = [_ns(m.header) for m in got["/scan"]]
    assert len(stamps) >= len(sent) - 3 and stamps == [s.stamp_ns for s in sent[-len(stamps) :]]  # a suffix, once
    for msg, scan in zip(got["/scan"], sent[-len(stamps) :], strict=True):
        np.testing.assert_array_equal(np.asarray(msg.ranges, np.float32), scan.ranges)
    for topic, kind in (("/ackermann_cmd", "action"), ("/odom", "pose"), ("/local_map", "map"), ("/latency", "action")):
        recorded = [_ns(m.header) for m in got[topic]]
        assert len(set(recorded)) == len(recorded) and set(recorded) <= replies[kind].keys()
        assert {s for s in replies[kind] if s >= stamps[0]} <= set(recorded), topic  # every reply once recording
    for cmd in got["/ackermann_cmd"]:
        assert cmd.drive.steering_angle == float(replies["action"][_ns(cmd.header)].action[0])
    for odom, tf in zip(got["/odom"], got["/tf"], strict=True):
        pose = replies["pose"][_ns(odom.header)]
        assert (odom.pose.pose.position.x, odom.pose.pose.position.y) == (pose.x, pose.y)
        assert _yaw(odom.pose.pose.orientation) == pytest.approx(pose.theta, abs=1e-6)
        assert tf.transforms[0].transform.translation.x == pose.x and _ns(tf.transforms[0].header) == pose.stamp_ns
    for grid in got["/local_map"]:
        cells = np.asarray(grid.data, np.int8).reshape(grid.info.height, grid.info.width)
        np.testing.assert_array_equal(cells, replies["map"][_ns(grid.header)].occupancy.T.astype(np.int8))
    for diag in got["/latency"]:
        stamps_of = replies["action"][_ns(diag.header)].stamps
        sent_ns = stamps_of[STAMP_SCAN_SENT]
        want = {k: f"{(v - sent_ns) / 1e6:.3f}" for k, v in stamps_of.items() if k != STAMP_SCAN_SENT}
        assert {v.key: v.value for v in diag.status[0].values} == want and len(want) >= 3


@pytest.mark.timeout(120)
def test_a_killed_recorder_leaves_no_log_under_its_name_and_a_rerun_writes_one(tmp_path):
    responder = Responder("car")
    out = tmp_path / "run.mcap"
    argv = [sys.executable, "-m", "pact", "data", "record", "--robot", "car", "--out", str(out),
            "--connect", endpoint(responder.port)]  # fmt: skip
    client = PactClient("car", responder.client_options())
    try:
        proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        leftover = wait_until(lambda: list(tmp_path.glob(".tmp-run.mcap-*")), 60, "the recorder's temp file")[0]
        for seq in range(20):  # traffic to record while it is killed
            client.publish_scan(seq, np.full(720, 3.0, np.float32), 0.0)
            time.sleep(1 / 13)
        proc.kill()
        proc.wait(30)
        assert not out.exists() and leftover.exists()  # kept: it may be a recording's only copy
        with open(leftover, "rb") as f, pytest.raises(Exception):  # noqa: B017, PT011 - no footer, no summary
            make_reader(f).get_summary()
        done = subprocess.run([*argv, "--duration", "1"], capture_output=True, text=True, timeout=60)
    finally:
        client.close()
        responder.close()
    assert done.returncode == 0, done.stderr[-3000:]
    with open(out, "rb") as f:
        assert make_reader(f).get_summary() is not None
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([leftover.name, "run.mcap"])
