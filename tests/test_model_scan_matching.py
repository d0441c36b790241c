"""The scan-matching baseline (ICP) and the relative pose error, on scans and trajectories whose
answers are known: a room raycast in numpy, a simulator recording, hand-made trajectories."""

import math

import numpy as np
import pytest
from model_fixtures import record
from scipy.spatial import cKDTree

from model import rpe
from model.data import load_episodes, pose_deltas
from model.evaluation import ate, scan_matching_poses, segments
from model.scan_matching import kabsch, register, scan_points, scan_to_scan
from sim.sensor import BeamLayout

# A 10 x 6 m room with a 1 x 1.5 m box in it, as wall segments (x0, y0, x1, y1).
ROOM = np.array(
    [[0, 0, 10, 0], [10, 0, 10, 6], [10, 6, 0, 6], [0, 6, 0, 0],
     [6, 1, 7, 1], [7, 1, 7, 2.5], [7, 2.5, 6, 2.5], [6, 2.5, 6, 1]], float,
)  # fmt: skip
FULL = BeamLayout(360, -math.pi, 2 * math.pi / 360, 0.05, 12.0)
FRONT = BeamLayout(181, -math.pi / 2, math.pi / 180, 0.05, 12.0)  # a 180 degree scanner


def raycast(pose: tuple[float, float, float], layout: BeamLayout) -> np.ndarray:
    """The range of every beam of ``layout`` from ``pose`` to the nearest wall (+inf: none in range)."""
    x, y, th = pose
    a = th + layout.angles()
    d = np.stack([np.cos(a), np.sin(a)], 1)[:, None]  # [B, 1, 2]
    p, e = ROOM[None, :, :2], ROOM[None, :, 2:] - ROOM[None, :, :2]  # [1, W, 2]
    w = p - np.array([x, y])
    cross = d[..., 0] * e[..., 1] - d[..., 1] * e[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * e[..., 1] - w[..., 1] * e[..., 0]) / cross  # along the beam
        u = (w[..., 0] * d[..., 1] - w[..., 1] * d[..., 0]) / cross  # along the wall
    t = np.where((t > 0) & (u >= 0) & (u <= 1), t, np.inf).min(1)
    return np.where(t <= layout.range_max, t, np.inf).astype(np.float32)


def relative(a, b) -> np.ndarray:
    """Pose b in the frame of pose a."""
    return pose_deltas(np.array([a, b], np.float64))[1].astype(np.float64)


@pytest.mark.parametrize("layout", [FULL, FRONT], ids=["360deg", "180deg"])
def test_icp_recovers_a_known_motion_between_two_scans_of_a_room(layout):
    start, end = (3.0, 2.0, 0.1), (3.35, 2.12, 0.16)  # 0.37 m and 3.4 degrees: a fast step
    truth = relative(start, end)
    prev, scan = raycast(start, layout), raycast(end, layout)
    scan[::17], scan[5::23] = np.nan, -np.inf  # invalid readings (REP 117) are dropped, not matched
    found = register(scan_points(scan, layout), cKDTree(scan_points(prev, layout)), np.zeros(3))
    assert found is not None
    assert np.hypot(*(found[:2] - truth[:2])) < 0.01 and abs(found[2] - truth[2]) < math.radians(0.2)


def test_kabsch_is_the_exact_rigid_motion_of_matched_points_and_never_a_mirror():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(50, 2))
    th = 0.7
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    r, t = kabsch(p, p @ rot.T + [1.0, -2.0])
    np.testing.assert_allclose(r, rot, atol=1e-12)
    np.testing.assert_allclose(t, [1.0, -2.0], atol=1e-12)
    r, _ = kabsch(p, p * [1, -1])  # a mirror image: the best proper rotation instead
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_a_scan_without_returns_keeps_the_previous_motion():
    layout = FULL
    poses = [(2.0 + 0.2 * i, 3.0, 0.0) for i in range(4)]
    ranges = np.stack([raycast(p, layout) for p in poses])
    ranges[2] = np.inf  # nothing in range: the match fails and the constant-velocity guess stands
    deltas, failed = scan_to_scan(ranges, layout)
    assert failed == 2  # scan 2 onto 1, and scan 3 onto the empty scan 2
    np.testing.assert_allclose(deltas[1], [0.2, 0.0, 0.0], atol=2e-3)
    np.testing.assert_allclose(deltas[2], deltas[1])
    np.testing.assert_allclose(deltas[3], deltas[1])


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return record(tmp_path_factory.mktemp("icp") / "ds", episodes=20, max_steps=100)


def test_icp_chained_over_a_simulator_recording_beats_zero_motion_and_is_fast(recording):
    trajs = segments(load_episodes(recording, "val") + load_episodes(recording, "test"), 100)
    poses, counts = scan_matching_poses(str(recording), trajs)
    for t, p in zip(trajs, poses, strict=True):
        true = t.pose.astype(np.float64)
        zero = ate(np.broadcast_to(true[0, :2], true[:, :2].shape), true[:, :2])
        assert ate(p[:, :2], true[:, :2]) < 0.1 * zero, t.name
    assert counts["matches"] == sum(len(t) - 1 for t in trajs) and counts["failed_matches"] == 0
    assert counts["matches_per_s"] > 100  # measured ~800 on one core; 10,000 matches well under a minute


def test_rpe_of_a_ten_percent_scale_error_is_ten_percent_per_metre():
    step = 1 / 64  # exact in binary: the path lengths are exact, so each pair's span is known
    truth = np.stack([np.arange(1000) * step, np.zeros(1000), np.zeros(1000)], 1)  # 15.6 m straight ahead
    long = truth * [1.1, 1.0, 1.0]
    # KITTI divides by the nominal length L; pair (i, j) spans the first step past L: L + step.
    errors = rpe.relative_errors(long, truth, lengths=(2.0,))
    np.testing.assert_allclose(errors.trans, 0.1 * (2.0 + step) / 2.0)
    assert errors.rot.max() == 0
    pooled = rpe.summary([rpe.relative_errors(long, truth)])
    assert pooled["rpe_trans_pct"] == pytest.approx(10.0, abs=0.1) and pooled["rpe_rot_deg_per_m"] == 0


def test_rpe_of_a_constant_heading_drift_is_the_drift_per_metre():
    step, drift = 0.125, math.radians(0.05)  # 0.05 degrees of extra turn every 0.125 m step
    n = 200
    truth = np.stack([np.arange(n) * step, np.zeros(n), np.zeros(n)], 1)
    turning = truth + np.stack([np.zeros(n), np.zeros(n), drift * np.arange(n)], 1)
    # Over L = 4 m a pair spans 4 / 0.125 + 1 = 33 steps: 33 x 0.05 degrees per 4 m.
    errors = rpe.relative_errors(turning, truth, lengths=(4.0,))
    assert len(errors.rot) == n - 33
    np.testing.assert_allclose(np.degrees(errors.rot), 33 * 0.05 / 4.0)
    assert rpe.summary([errors], "_drift")["rpe_rot_drift_deg_per_m"] == pytest.approx(33 * 0.05 / 4.0)


def test_rpe_has_no_pair_on_a_trajectory_shorter_than_the_shortest_length():
    short = np.stack([np.arange(10) * 0.1, np.zeros(10), np.zeros(10)], 1)  # 0.9 m
    assert rpe.summary([rpe.relative_errors(short, short)]) == {}
