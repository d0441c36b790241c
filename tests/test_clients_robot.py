"""The closed-loop robot and the replay client against a real Zenoh peer speaking the protocol.

(The same clients against the real server run in tests/test_clients_demo.py and the load test.)
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from clients_fixtures import Responder
from PIL import Image

from clients.report import write_drive_report
from clients.robot import SimRobot
from sim.labels import LABEL_OCCUPIED, LABEL_UNKNOWN


@pytest.mark.timeout(120)
def test_robot_drives_on_received_actions_and_writes_a_report(tmp_path):
    responder = Responder("car")
    try:
        with SimRobot("procedural", robot_id="car", options=responder.client_options(), seed=3) as car:
            late_seqs: set[int] = set()
            report = car.drive(2.0, on_step=lambda seq, _e2e, late: late and late_seqs.add(seq))
            occupancy = car.sim.map
    finally:
        responder.close()
    m = report.metrics()
    assert 20 <= m["steps"] <= 27  # 13 Hz for 2 s (connection set-up may cost a tick or two)
    assert m["metres_driven"] > 2.0  # 2.5 m/s, minus ticks lost to crashes and set-up
    assert m["e2e_ms"]["n"] >= m["steps"] - m["late_actions"] - 1
    # The responder steers with seq / 1000 rad, so the applied steering follows the replies; after a
    # late reply the robot keeps an older action by design, so those ticks are left out.
    applied = {s.seq: float(s.action[0]) for s in responder.scans}
    starts = {e.start_seq for e in report.episodes}  # an episode starts with steering 0
    later = [seq for seq in range(5, 20) if seq in applied and seq not in starts and seq - 1 not in late_seqs]
    assert later and all(applied[seq] == pytest.approx((seq - 1) / 1000, abs=1e-6) for seq in later)
    # Its odometry says x = seq, its maps are 50 %: ATE and MSE are computed from those replies.
    assert m["odometry_ate_m"] > 0 and m["map_mse"] == pytest.approx(0.25, abs=1e-6)
    # The mean map's error over the known cells (the labels' unknown cells, off the map, are not scored).
    labels = np.stack([e.maps[s] for e in report.episodes for s in e.predicted_maps])
    seen, occupied = labels != LABEL_UNKNOWN, labels == LABEL_OCCUPIED
    assert (~seen).any() and seen.any()
    mean_map = (occupied & seen).sum(axis=0) / seen.sum(axis=0).clip(min=1)
    want = np.mean([((mean_map - o) ** 2)[k].mean() for o, k in zip(occupied, seen, strict=True)])
    assert m["map_mse_mean_map"] == pytest.approx(want, abs=1e-5) and m["map_mse_mean_map"] > 0
    out = write_drive_report(tmp_path / "report", report, occupancy, {"note": "test"})
    assert json.loads((out / "drive.json").read_text())["note"] == "test"
    for png in ("trajectory.png", "local_maps.png"):
        assert Image.open(out / png).size[0] > 500


@pytest.mark.timeout(60)
def test_late_actions_are_counted_and_the_last_action_is_kept(tmp_path):
    silent = Responder("car", answer=False)
    try:
        with SimRobot("procedural", robot_id="car", options=silent.client_options(), seed=3) as car:
            report = car.drive(1.0)
    finally:
        silent.close()
    assert report.late_actions == report.steps > 5
    assert report.e2e_ms["n"] == 0 and report.ate_m is None
    assert all(s.action[0] == 0.0 for s in silent.scans)  # no action ever came: it keeps 0


@pytest.mark.timeout(120)
def test_replay_publishes_at_the_recorded_rate(tmp_path):
    from clients.replay import replay
    from sim.record import RecordConfig, record_dataset
    from sim.simulator import load_map

    record_dataset(
        load_map("procedural", 1), tmp_path / "ds", RecordConfig(episodes=1, max_steps=26, seed=1), map_source="x",
        progress=False,
    )  # fmt: skip
    responder = Responder("replay")
    try:
        stamps = []
        report = replay(str(tmp_path / "ds"), options=responder.client_options(), split=None, on_scan=stamps.append)
    finally:
        responder.close()
    m = report.metrics()
    assert m["scans"] == 26 and m["answered"] >= 24
    sent = np.array([s.sent_ns for s in responder.scans]) / 1e9
    assert np.median(np.diff(sent)) == pytest.approx(1 / 13, rel=0.15)
    assert m["action_mae_rad"] is not None and m["map_mse"] is not None


def test_a_log_commanded_otherwise_than_the_served_model_replays_as_none_sent(tmp_path):
    """A diff-drive log's (v, omega) replayed to a steering model: its scans go out with no
    command (an empty action, which the backbone serves) instead of being refused one by one."""
    from clients.replay import replay
    from sim.record import RecordConfig, record_dataset
    from sim.simulator import load_map

    cfg = RecordConfig(episodes=1, max_steps=20, seed=1, robot="diffdrive", min_goal_distance=8.0)
    record_dataset(load_map("procedural", 1), tmp_path / "dd", cfg, map_source="x", progress=False)
    responder = Responder("replay", config={"action_dim": 1})
    try:
        report = replay(str(tmp_path / "dd"), options=responder.client_options(), split=None)
    finally:
        responder.close()
    assert report.metrics()["answered"] >= 18 and report.metrics()["action_mae_rad"] is None
    assert responder.scans and all(scan.action.shape == (0,) for scan in responder.scans)
