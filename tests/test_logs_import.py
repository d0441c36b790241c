"""`pact data import`: bags written by rosbags' own writers from simulator episodes import back to
the same scans, actions and poses; damaged and mismatched bags say what they hold; the imported
data trains and evaluates."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from logs_fixtures import write_ros1, write_ros2
from model_fixtures import record

from clients.logs.bagread import BagError
from clients.logs.importer import ImportSettings, import_bag
from sim.dataset import open_dataset


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    """20 recorded expert episodes (episode 18 is val, 19 test) and their arrays."""
    root = record(tmp_path_factory.mktemp("logs") / "sim", episodes=20, max_steps=30)
    ds = open_dataset(root)
    return root, ds, [ds.load(n) for n in ds.episode_names()]


def _bag(kind: str, path: Path, original, **kw) -> Path:
    _, ds, episodes = original
    if kind == "ros1":
        return write_ros1(path / "run.bag", episodes, ds.meta["dt"], **kw)
    return write_ros2(path / f"run_{kind}", episodes, ds.meta["dt"], kind, **kw)


@pytest.mark.parametrize("kind", ["mcap", "sqlite3", "ros1"])
def test_a_bag_of_sim_episodes_imports_back_to_the_same_steps(kind, original, tmp_path):
    _, ds, episodes = original
    bag = _bag(kind, tmp_path, original)
    summary = import_bag(ImportSettings(bag=str(bag), out=str(tmp_path / "ds"), odom_topic="/odom"), progress=False)
    assert summary["episodes"] == 20 and summary["stopped"] is None and not summary["map_labels"]
    assert summary["dropped"] == {"splits at a gap in the scans": 19}
    got = open_dataset(tmp_path / "ds")
    assert got.map_labels is False and got.meta["complete"] and got.episode_names("test") == ds.episode_names("test")
    assert got.sensor == ds.sensor
    for want, name in zip(episodes, got.episode_names(), strict=True):
        assert_same_steps(got.load(name), want)


def assert_same_steps(ep, want) -> None:
    """``ep`` is ``want``'s first len(ep) steps as a bag carries them (REP 117 specials added)."""
    from logs_fixtures import with_rep117

    n = len(ep)
    assert ep.local_map is None and ep.ranges.dtype == np.float32 and n <= len(want)
    np.testing.assert_array_equal(ep.ranges, with_rep117(want.ranges)[:n])  # NaN == NaN, +-inf kept, bit-exact
    np.testing.assert_array_equal(ep.action, want.action[:n])
    np.testing.assert_array_equal(ep.pose[:, :2], want.pose[:n, :2])
    yaw_err = (ep.pose[:, 2] - want.pose[:n, 2] + math.pi) % (2 * math.pi) - math.pi
    assert np.abs(yaw_err).max() < 1e-6
    np.testing.assert_allclose(ep.time, want.time[:n], atol=1e-6)
    np.testing.assert_array_equal(ep.speed, want.speed[:n])


def test_a_map_gives_the_local_map_labels_and_twist_commands_give_the_steering(original, tmp_path):
    root, _, episodes = original
    bag = _bag("mcap", tmp_path, original, command="twist")
    settings = ImportSettings(bag=str(bag), out=str(tmp_path / "ds"), cmd_topic="/cmd_vel", odom_topic="/odom",
                              map_yaml=str(root / "map.yaml"), speed_from="odom")  # fmt: skip
    assert import_bag(settings, progress=False)["map_labels"]
    got = open_dataset(tmp_path / "ds")
    for want, name in zip(episodes, got.episode_names(), strict=True):
        ep = got.load(name)
        np.testing.assert_allclose(ep.action, want.action, atol=1e-6)  # atan(L w / v) of w = v tan(delta) / L
        np.testing.assert_allclose(ep.speed, want.speed, atol=1e-6)
        assert (ep.local_map == want.local_map).mean() > 0.999  # float32 poses may move a cell on its border


@pytest.mark.parametrize("command", ["twist", "twist_stamped"])
def test_a_diffdrive_robots_cmd_vel_imports_as_v_and_omega_turns_on_the_spot_and_stops_included(command, tmp_path):
    """--robot diffdrive keeps the Twist as commanded; as a car's steering the same log loses
    every turn on the spot (no steering follows from a turn rate at v = 0) and the speed."""
    from sim.office import generate_office
    from sim.record import RecordConfig, record_dataset

    cfg = RecordConfig(episodes=20, seed=4, robot="diffdrive", max_steps=40, min_goal_distance=8.0,
                       stop_rate_per_min=30.0)  # fmt: skip
    record_dataset(generate_office(0), tmp_path / "sim", cfg, map_source="procedural", progress=False)
    ds = open_dataset(tmp_path / "sim")
    episodes = [ds.load(n) for n in ds.episode_names()]
    bag = write_ros2(tmp_path / "dd_mcap", episodes, ds.meta["dt"], "mcap", command=command)
    common = dict(bag=str(bag), cmd_topic="/cmd_vel", odom_topic="/odom")
    import_bag(ImportSettings(out=str(tmp_path / "dd"), robot="diffdrive", **common), progress=False)
    got = open_dataset(tmp_path / "dd")
    assert got.meta["action"]["names"] == ["v", "omega"] and got.meta["robot"]["kind"] == "diffdrive"
    spun = stopped = 0
    for want, name in zip(episodes, got.episode_names(), strict=True):
        ep = got.load(name)
        np.testing.assert_array_equal(ep.action, want.action[: len(ep)])
        spun += int(((ep.action[:, 0] == 0) & (ep.action[:, 1] != 0)).sum())
        stopped += int((ep.action == 0).all(axis=1).sum())
    assert spun and stopped
    import_bag(ImportSettings(out=str(tmp_path / "car"), **common), progress=False)
    car = open_dataset(tmp_path / "car")
    lost = 0
    for name in car.episode_names():
        lost += int(((car.load(name).action[:, 0] == 0) & (got.load(name).action[:, 1] != 0)).sum())
    assert lost >= spun  # every turn on the spot reads as driving straight


def test_wrong_topics_name_what_the_bag_holds_and_nothing_is_written(original, tmp_path):
    bag = _bag("sqlite3", tmp_path, original)
    with pytest.raises(BagError, match=r"/scann is not in the bag; its topics: /ackermann_cmd \(ackermann_msgs"):
        import_bag(ImportSettings(bag=str(bag), out=str(tmp_path / "a"), scan_topic="/scann", odom_topic="/odom"))
    with pytest.raises(BagError, match=r"/odom has type nav_msgs/msg/Odometry, which the importer does not read"):
        import_bag(ImportSettings(bag=str(bag), out=str(tmp_path / "b"), cmd_topic="/odom", odom_topic="/odom"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run_sqlite3"]


@pytest.mark.parametrize("kind", ["mcap", "ros1", "ros1-bz2", "ros1-lz4"])
def test_a_truncated_bag_imports_what_is_readable_and_says_where_it_stopped(kind, original, tmp_path):
    """rosbags needs the end of both (MCAP summary, ROS 1 index): they are read front to back."""
    _, _, episodes = original
    storage, _, compression = kind.partition("-")
    extra = {"compression": compression or "none", "chunk_bytes": 1 << 18} if storage == "ros1" else {}
    bag = _bag(storage, tmp_path, original, **extra)
    file = bag if storage == "ros1" else next(bag.glob("*.mcap"))
    with open(file, "r+b") as f:
        f.truncate(file.stat().st_size * 6 // 10)
    summary = import_bag(ImportSettings(bag=str(bag), out=str(tmp_path / "ds"), odom_topic="/odom"), progress=False)
    assert 5 <= summary["episodes"] < 20 and "read front to back; stopped after" in summary["stopped"]
    if storage == "ros1":
        assert f"the file breaks off at byte {file.stat().st_size}" in summary["stopped"]
    got = open_dataset(tmp_path / "ds")
    assert got.meta["complete"] and got.meta["import"]["stopped"] == summary["stopped"]
    for want, name in zip(episodes, got.episode_names(), strict=False):  # the readable ones, in time order
        assert_same_steps(got.load(name), want)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", bag.name]  # no .tmp- left


def test_a_truncated_sqlite3_bag_fails_naming_the_file_and_how_much_is_missing(original, tmp_path):
    bag = _bag("sqlite3", tmp_path, original)
    file = next(bag.glob("*.db3"))
    size = file.stat().st_size
    with open(file, "r+b") as f:
        f.truncate(size * 6 // 10)
    with pytest.raises(BagError, match=rf"{file} is truncated: {size * 6 // 10} of its {size} bytes; sqlite reads no"):
        import_bag(ImportSettings(bag=str(bag), out=str(tmp_path / "ds"), odom_topic="/odom"), progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == [bag.name]


@pytest.mark.timeout(280)
def test_train_joint_and_eval_run_on_an_imported_dataset_without_map_labels(original, tmp_path):
    bag = _bag("ros1", tmp_path, original)
    pact = [sys.executable, "-m", "pact"]

    def run(*args: str) -> str:
        done = subprocess.run([*pact, *args], capture_output=True, text=True, timeout=250)
        assert done.returncode == 0, done.stderr[-3000:]
        return done.stdout

    out = run("data", "import", str(bag), "--out", str(tmp_path / "ds"), "--odom-topic", "/odom", "--no-progress")
    assert json.loads(out)["episodes"] == 20
    run("train", "joint", "--data", str(tmp_path / "ds"), "--out", str(tmp_path / "run"), "--layers", "1",
        "--context", "4", "--steps", "2", "--batch-size", "4", "--workers", "0")  # fmt: skip
    logged = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert logged and all("mapping" not in r and {"action", "odometry"} <= r.keys() for r in logged)
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["data"]["map_labels"] is False
    result = run("eval", str(tmp_path / "run"), "--data", str(tmp_path / "ds"), "--deployments", "0",
                 "--trajectory-steps", "20")  # fmt: skip
    metrics = json.loads(result[result.index("{") :])
    assert np.isfinite(metrics["ate_m"]) and "map_mse" not in metrics


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_killed_import_leaves_no_dataset_and_a_rerun_deletes_its_leftover(original, tmp_path):
    from server_fixtures import wait_until

    _, ds, episodes = original
    bag = write_ros2(tmp_path / "big", episodes * 15, ds.meta["dt"], "mcap")  # 300 episodes: a while to write
    argv = [sys.executable, "-m", "pact", "data", "import", str(bag), "--out", str(tmp_path / "ds"),
            "--odom-topic", "/odom", "--no-progress"]  # fmt: skip
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        leftover = wait_until(lambda: list(tmp_path.glob(".tmp-ds-*")), 180, "the import's temp folder", 0.005)[0]
        wait_until(lambda: (leftover / "meta.json").exists(), 30, "its meta.json", 0.005)
        assert proc.poll() is None, "the import finished before it could be killed"
    finally:
        proc.kill()
        proc.wait(30)
    assert not (tmp_path / "ds").exists() and leftover.exists()
    assert json.loads((leftover / "meta.json").read_text())["complete"] is False
    done = subprocess.run(argv, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads(done.stdout)["episodes"] == 300 and open_dataset(tmp_path / "ds").meta["complete"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["big", "ds"]  # the killed one's folder is gone


@pytest.mark.parametrize(
    ("kind", "geometry"), [("mcap", "180deg-360"), ("ros1", "270deg-1081"), ("sqlite3", "360deg-360")]
)
def test_scans_of_another_geometry_keep_the_sensors_own_layout(kind, geometry, original, tmp_path):
    """The dataset's sensor is the scanner's (float32 as LaserScan carries it), each range at its beam."""
    from logs_fixtures import GEOMETRIES, layout_ranges

    layout = GEOMETRIES[geometry]
    _, _, episodes = original
    bag = _bag(kind, tmp_path, original, layout=layout)
    summary = import_bag(ImportSettings(bag=str(bag), out=str(tmp_path / "ds"), odom_topic="/odom"), progress=False)
    got = open_dataset(tmp_path / "ds")
    assert summary["sensor"] == got.sensor and got.sensor["num_beams"] == layout.num_beams
    for key in ("angle_min", "angle_increment", "range_min", "range_max"):
        assert got.sensor[key] == float(np.float32(getattr(layout, key)))
    ep, want = got.load(got.episode_names()[0]), layout_ranges(layout, len(episodes[0]))
    np.testing.assert_array_equal(ep.ranges, want[: len(ep)])
    straight_ahead = round(-layout.angle_min / layout.angle_increment)  # the beam at 0 rad
    assert ep.ranges[0, straight_ahead] == np.float32(0.5 + 0.005 * straight_ahead)


def test_a_ros2_bag_folder_named_dot_bag_opens_as_ros2(original, tmp_path):
    _, ds, episodes = original
    bag = write_ros2(tmp_path / "run.bag", episodes[:3], ds.meta["dt"], "mcap")
    summary = import_bag(ImportSettings(bag=str(bag), out=str(tmp_path / "ds"), odom_topic="/odom"), progress=False)
    assert summary["episodes"] == 3 and summary["stopped"] is None
    assert_same_steps(open_dataset(tmp_path / "ds").load("ep_000000"), episodes[0])
