"""MCAP out: `pact data export` and a recorded served run, read back with the mcap library's reader
and decoded by mcap-ros2-support to the values that went in."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from clients_fixtures import Responder
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from model_fixtures import record

from clients.logs.export import START_NS, export_episode
from clients.stack import endpoint
from sim.dataset import open_dataset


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
        np.testing.assert_array_equal(cells, ep.local_map[t].T * 100)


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
