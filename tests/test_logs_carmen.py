"""`pact data import` of CARMEN logs: a real excerpt (tests/data/carmen) and hand-written logs with
known ranges, poses, velocities and stamps come back at the right beams, poses and actions; time
cuts and the holdout rule give the episodes and splits they promise; a bad input is a one-line
error."""

from __future__ import annotations

import gzip
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from logs_fixtures import Room

from clients.logs.carmen import CarmenError, flaser_layout
from clients.logs.importer import ImportSettings, import_bag
from clients.logs.scanmap import RESOLUTION_M
from clients.logs.splits import holdout_splits
from sim.ackermann import steering_angle
from sim.car import CarParams
from sim.dataset import open_dataset
from sim.labels import LABEL_UNKNOWN, known
from sim.localmap import local_map_at
from sim.maps import FREE, UNKNOWN, OccupancyMap, load_map_yaml

EXCERPT = Path(__file__).parent / "data" / "carmen" / "intel-first60.log.gz"


def flaser(ranges, pose, t: float) -> str:
    x, y, th = pose
    return f"FLASER {len(ranges)} {' '.join(f'{r:g}' for r in ranges)} {x} {y} {th} {x} {y} {th} {t} host {t}"


def robotlaser(ranges, pose, t: float, tv: float, rv: float, start=-1.0, res=0.02, max_range=30.0) -> str:
    x, y, th = pose
    fov = res * (len(ranges) - 1)
    return (f"ROBOTLASER1 0 {start} {fov} {res} {max_range} 0.01 0 {len(ranges)} {' '.join(f'{r:g}' for r in ranges)} "
            f"0 {x} {y} {th} {x - 0.1} {y} {th} {tv} {rv} 0.5 0.2 0 {t} host {t}")  # fmt: skip


def write_log(path: Path, lines: list[str]) -> Path:
    text = "# CARMEN log written by the test\n" + "\n".join(lines) + "\n"
    if path.suffix == ".gz":
        path.write_bytes(gzip.compress(text.encode()))
    else:
        path.write_text(text)
    return path


def walk(steps: int, dt: float = 1.0, step_m: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
    """(stamps, poses) of a robot driving a slow arc."""
    t = 100.0 + dt * np.arange(steps)
    th = 0.01 * np.arange(steps)
    xy = np.cumsum(step_m * np.stack([np.cos(th), np.sin(th)], 1), 0)
    return t, np.column_stack([xy, th])


def run(log: Path, out: Path, **kw) -> dict:
    return import_bag(ImportSettings(bag=str(log), out=str(out), **kw), progress=False)


def test_the_real_excerpt_imports_with_carmens_geometry_ranges_and_poses(tmp_path):
    summary = run(EXCERPT, tmp_path / "ds")
    scans = [line.split() for line in gzip.open(EXCERPT, "rt") if line.startswith("FLASER")]
    want_ranges = np.array([[float(v) for v in p[2:182]] for p in scans], np.float32)
    want_ranges[want_ranges >= 80] = np.inf
    want_pose = np.array([[float(v) for v in p[182:185]] for p in scans], np.float32)
    got = open_dataset(tmp_path / "ds")
    assert summary["kind"] == "carmen" and summary["scans_read"] == 60 and summary["action_source"] == "none recorded"
    assert got.sensor == {"num_beams": 180, "angle_min": -math.pi / 2, "angle_increment": math.pi / 180,
                          "range_min": 0.0, "range_max": 80.0}  # fmt: skip
    assert got.meta["action"]["source"] == "none recorded" and 0.2 < got.meta["scan_rate_hz"] < 0.5
    eps = [got.load(n) for n in got.episode_names()]
    ranges, pose = np.concatenate([e.ranges for e in eps]), np.concatenate([e.pose for e in eps])
    order = np.argsort([float(p[-1]) for p in scans], kind="stable")
    kept = len(ranges)
    assert kept >= 50  # the excerpt's few pauses longer than 3 periods split it; short pieces are dropped
    rows = [i for i in order if any(np.array_equal(want_ranges[i], r, equal_nan=True) for r in ranges)]
    assert len(rows) == kept
    np.testing.assert_array_equal(pose[:, :2], want_pose[rows, :2])
    yaw_err = (pose[:, 2] - want_pose[rows, 2] + math.pi) % (2 * math.pi) - math.pi  # stored wrapped to [-pi, pi)
    assert np.abs(yaw_err).max() < 1e-6
    assert all((e.action == 0).all() and (e.speed == 0).all() for e in eps)


@pytest.mark.parametrize(
    ("beams", "step_deg", "last_deg"), [(180, 1, 89), (181, 1, 90), (360, 0.5, 89.5), (361, 0.5, 90)]
)
def test_flaser_geometry_follows_carmens_guess_from_the_beam_count(beams, step_deg, last_deg, tmp_path):
    layout = flaser_layout(beams)
    assert layout.angle_min == -math.pi / 2 and layout.angle_increment == pytest.approx(math.radians(step_deg))
    assert math.degrees(layout.angles()[-1]) == pytest.approx(last_deg)
    t, poses = walk(10)
    ranges = np.full(beams, 5.0)
    ahead = round(90 / step_deg)  # the beam at 0 deg
    ranges[ahead] = 1.25
    ranges[0] = 81.0  # a SICK max-range reading: no return
    lines = [flaser(ranges, p, s) for p, s in zip(poses, t, strict=True)]
    run(write_log(tmp_path / "a.log", lines), tmp_path / "ds")
    ep = open_dataset(tmp_path / "ds").load("ep_000000")
    assert ep.ranges.shape == (10, beams) and (ep.ranges[:, ahead] == 1.25).all() and np.isposinf(ep.ranges[:, 0]).all()


def test_robotlaser_geometry_velocities_and_unsorted_stamps(tmp_path):
    """ROBOTLASER1 carries its geometry and tv/rv; ODOM lines add velocities; stamps are sorted;
    the few FLASER lines of another geometry are dropped and counted."""
    t, poses = walk(12)
    ranges = 1.0 + 0.01 * np.arange(101)
    ranges[100] = 30.0  # at max_range: no return
    lines = [robotlaser(ranges, p, s, tv=0.5, rv=0.2) for p, s in zip(poses, t, strict=True)]
    lines += [f"ODOM 0 0 0 0.5 0.2 0 {s + 0.5} host {s + 0.5}" for s in t]
    lines += [flaser(np.ones(181), poses[i], t[i] + 0.2) for i in range(3)]
    order = np.random.default_rng(0).permutation(len(lines))  # a log not in time order
    summary = run(write_log(tmp_path / "r.log.gz", [lines[i] for i in order]), tmp_path / "ds")
    got = open_dataset(tmp_path / "ds")
    assert got.sensor == {"num_beams": 101, "angle_min": -1.0, "angle_increment": 0.02, "range_min": 0.0,
                          "range_max": 30.0}  # fmt: skip
    assert summary["dropped"]["scans of another geometry than the 101-beam one kept"] == 3
    assert summary["action_source"] == "ODOM and ROBOTLASER1 tv/rv (measured velocities)"
    ep = got.load("ep_000000")
    np.testing.assert_array_equal(ep.pose, poses.astype(np.float32))  # the laser pose, in time order
    np.testing.assert_allclose(ep.time, t - t[0])
    beam = round(1.0 / 0.02)  # 0 rad
    assert (ep.ranges[:, beam] == np.float32(ranges[beam])).all() and np.isposinf(ep.ranges[:, 100]).all()
    np.testing.assert_allclose(ep.action[:, 0], steering_angle(0.2, 0.5, CarParams().wheelbase), rtol=1e-6)
    np.testing.assert_allclose(ep.speed, 0.5)


def test_episode_seconds_and_holdout_give_the_promised_episodes_and_splits(tmp_path):
    t, poses = walk(100)  # 100 s at 1 Hz
    log = write_log(tmp_path / "long.log", [flaser(np.full(181, 4.0), p, s) for p, s in zip(poses, t, strict=True)])
    summary = run(log, tmp_path / "ds", episode_seconds=10, holdout=0.1)
    got = open_dataset(tmp_path / "ds")
    names = got.episode_names()
    assert summary["episodes"] == 10 and summary["dropped"]["splits at the episode length"] == 9
    eps = [got.load(n) for n in names]
    starts = [e.info["bag_stamp_ns"] / 1e9 for e in eps]
    assert all(len(e) == 10 and e.time[-1] < 10 for e in eps) and np.allclose(np.diff(starts), 10)
    want = ["train"] * 10
    want[3], want[6] = "val", "test"  # one block of 10: floor(10/3), floor(20/3)
    assert [e.info["split"] for e in eps] == want == holdout_splits(10, 0.1)
    assert {k: len(v) for k, v in got.meta["splits"].items()} == {"train": 8, "val": 1, "test": 1}
    assert got.meta["split_seconds"] == {"train": 80.0, "val": 10.0, "test": 10.0}
    assert "holdout 0.1" in got.meta["splits_rule"] and "floor(s/3) -> val" in got.meta["splits_rule"]


def test_without_the_options_a_log_is_one_episode_under_the_formats_rule(tmp_path):
    t, poses = walk(30)
    summary = run(write_log(tmp_path / "a.log", [flaser(np.ones(180), p, s) for p, s in zip(poses, t, strict=True)]),
                  tmp_path / "ds")  # fmt: skip
    assert summary["episodes"] == 1 and summary["splits"] == {"train": 1, "val": 0, "test": 0}
    assert (
        summary["splits_rule"]
        == open_dataset(tmp_path / "ds").meta["splits_rule"]
        == "index % 20 == 18 -> val, == 19 -> test, else train"
    )


@pytest.mark.parametrize("n", range(1, 60))
def test_the_holdout_rule_spreads_val_and_test_over_the_log(n):
    for fraction in (0.05, 0.1, 0.2, 1 / 3):
        splits = holdout_splits(n, fraction)
        val, test = [i for i, s in enumerate(splits) if s == "val"], [i for i, s in enumerate(splits) if s == "test"]
        k = len(val)
        assert len(test) == k and (k >= 1) == (n >= 3) and splits.count("train") >= n - 2 * (n // 3)
        if n >= 3:
            assert k == min(max(1, round(fraction * n)), n // 3)
            assert max(np.diff([-1, *val, n]).max(), np.diff([-1, *test, n]).max()) <= 2 * n / k  # spread evenly


def test_a_carmen_log_with_no_laser_line_says_what_it_holds(tmp_path):
    log = write_log(tmp_path / "odom.log", [f"ODOM 0 0 0 0 0 0 {i} host {i}" for i in range(5)])
    with pytest.raises(CarmenError, match=r"no readable FLASER or ROBOTLASER1 line \(ODOM 5\)"):
        run(log, tmp_path / "ds")


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("hello, this is not a log\n", "is neither a ROS bag"),
        ("PARAM robot_use_laser on nohost 0\nODOM 0 0 0 0 0 0 1 host 1\n", "no readable FLASER or ROBOTLASER1 line"),
    ],
)
def test_the_cli_says_what_is_wrong_in_one_line(content, message, tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text(content)
    done = subprocess.run([sys.executable, "-m", "pact", "data", "import", str(bad), "--out", str(tmp_path / "ds")],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert message in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "ds").exists()


def test_the_cli_imports_the_excerpt_and_prints_its_summary(tmp_path):
    argv = [sys.executable, "-m", "pact", "data", "import", str(EXCERPT), "--out", str(tmp_path / "ds"),
            "--episode-seconds", "40", "--holdout", "0.1", "--no-progress"]  # fmt: skip
    done = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["splits"]["val"] >= 1 and summary["splits"]["test"] >= 1
    assert "every action is zero" in done.stderr


def test_map_from_scans_labels_agree_with_the_rooms_truth_where_observed(tmp_path):
    """A corrected log of a room (exact ranges at known poses) imported with --map-from-scans: the
    grid is saved as map.yaml, each label is the one sim.localmap renders from it, and where the
    log observed a label cell the label is the room's truth; a cell no scan saw any of is unknown."""
    room = Room()
    pose = room.loop(60)
    layout = flaser_layout(361)
    lines = [flaser(room.ranges(p, layout), p, 100.0 + i) for i, p in enumerate(pose)]
    summary = run(write_log(tmp_path / "room.log", lines), tmp_path / "ds", map_from_scans=True)
    got = open_dataset(tmp_path / "ds")
    assert summary["map_labels"] and got.map_labels and "own scans" in got.meta["map"]["source"]
    scan_map, truth = load_map_yaml(tmp_path / "ds" / "map.yaml"), room.occupancy(0.05)
    assert scan_map.resolution == pytest.approx(RESOLUTION_M)
    observed_only = OccupancyMap(np.where(scan_map.grid < 0, UNKNOWN, FREE).astype(np.int8), scan_map.resolution,
                                 scan_map.origin)  # fmt: skip
    agree = observed = 0
    for name in got.episode_names():
        ep = got.load(name)
        for label, p in zip(ep.local_map, ep.pose, strict=True):
            assert np.array_equal(label, local_map_at(scan_map, p))
            seen = known(label)
            want = local_map_at(truth, p)
            agree += (label[seen] == want[seen]).sum()
            observed += seen.sum()
            assert (label[local_map_at(observed_only, p) == LABEL_UNKNOWN] == LABEL_UNKNOWN).all()  # no scan, no label
    assert observed > 0.3 * 60 * 64 * 64 and agree / observed > 0.95


def test_a_log_with_all_zero_stamps_imports_at_the_stated_scan_rate(tmp_path):
    """Every stamp 0: refused, naming --scan-rate; with it the file order is the time at that
    rate (episodes of --episode-seconds hold rate * seconds scans), and a velocity line between
    two scans is the first one's action."""
    t, poses = walk(50)
    lines = []
    for i, p in enumerate(poses):
        lines += [flaser(np.full(181, 4.0), p, 0.0), f"ODOM 0 0 0 0.5 {0.01 * i} 0 0 host 0"]
    log = write_log(tmp_path / "zero.log", lines)
    with pytest.raises(CarmenError, match=r"the stamps of its 50 scans carry no time \(1 distinct values; 50 at 0 s\)"):
        run(log, tmp_path / "a")
    summary = run(log, tmp_path / "ds", scan_rate_hz=2.0, episode_seconds=10)
    got = open_dataset(tmp_path / "ds")
    eps = [got.load(n) for n in got.episode_names()]
    assert [len(e) for e in eps] == [20, 20, 10] and got.meta["dt"] == 0.5 and summary["scan_rate_hz"] == 2.0
    assert [e.info["bag_stamp_ns"] for e in eps] == [0, 10_000_000_000, 20_000_000_000]
    assert all(np.array_equal(e.time, np.arange(len(e)) / 2) for e in eps)
    assert "--scan-rate 2 Hz" in got.meta["scan_rate"]["from"] and "file order" in summary["topics"]["time"]
    steering = np.concatenate([e.action[:, 0] for e in eps])
    car = CarParams()
    want = [min(steering_angle(0.01 * i, 0.5, car.wheelbase), car.max_steer) for i in range(50)]
    np.testing.assert_allclose(steering, want, rtol=1e-5)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ([], "carry no time (1 distinct values; 12 at 0 s); --scan-rate HZ takes time from the file order"),
        (["--scan-rate", "0"], "--scan-rate must be a positive number of scans per second, got 0.0"),
        (["--scan-rate", "-2"], "--scan-rate must be a positive number of scans per second, got -2.0"),
        (["--scan-rate", "1", "--map-from-scans", "--map-resolution", "0"], "--map-resolution must be a positive"),
        (["--scan-rate", "1", "--map-resolution", "0.1"], "--map-resolution is the cell size of --map-from-scans"),
        (["--scan-rate", "1", "--map-from-scans", "--map", "m.yaml"], "--map and --map-from-scans both"),
    ],
)
def test_bad_scan_rate_and_map_options_are_one_line_errors(args, message, tmp_path):
    t, poses = walk(12)
    log = write_log(tmp_path / "zero.log", [flaser(np.ones(180), p, 0.0) for p in poses])
    argv = [sys.executable, "-m", "pact", "data", "import", str(log), "--out", str(tmp_path / "ds"), *args]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert message in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert not (tmp_path / "ds").exists()
