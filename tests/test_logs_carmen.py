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

from clients.logs.carmen import CarmenError, flaser_layout
from clients.logs.importer import ImportSettings, import_bag
from clients.logs.splits import holdout_splits
from sim.ackermann import steering_angle
from sim.car import CarParams
from sim.dataset import open_dataset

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
