"""LiDAR: sensor facts, the raycaster against a brute-force reference, noise, the BEV image."""

import math

import numpy as np
import pytest
from sim_fixtures import box_room, random_grid

from sim.bev import ranges_to_bev
from sim.fields import clearance_field
from sim.lidar import add_noise, scan_at
from sim.sensor import RANGE_MAX, beam_angles, sensor_config


def brute_force_ranges(occ, pose, angles, range_max=RANGE_MAX):
    """Nearest intersection of each ray with any blocked cell's square or the map's outside."""
    res, (ox, oy, _) = occ.resolution, occ.origin
    ii, jj = np.nonzero(occ.blocked)
    x0, y0 = ox + jj * res, oy + ii * res
    h, w = occ.shape
    out = np.empty(len(angles))
    for k, a in enumerate(angles):
        dx, dy = math.cos(pose[2] + a), math.sin(pose[2] + a)
        with np.errstate(divide="ignore", invalid="ignore"):
            tx1, tx2 = (x0 - pose[0]) / dx, (x0 + res - pose[0]) / dx
            ty1, ty2 = (y0 - pose[1]) / dy, (y0 + res - pose[1]) / dy
            t_near = np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2))
            t_far = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
            hits = t_near[(t_near <= t_far) & (t_far >= 0)]
            # Leaving the grid counts as a hit (unknown is occupied).
            exit_x = max((ox - pose[0]) / dx, (ox + w * res - pose[0]) / dx) if dx else math.inf
            exit_y = max((oy - pose[1]) / dy, (oy + h * res - pose[1]) / dy) if dy else math.inf
        t = min(hits.min(initial=math.inf), exit_x, exit_y)
        out[k] = t if t <= range_max else math.inf
    return out


def test_sensor_facts_are_rep117_laserscan_fields():
    s = sensor_config()
    assert s == {
        "num_beams": 720,
        "angle_min": -math.pi,
        "angle_increment": 2 * math.pi / 720,
        "range_min": 0.0,
        "range_max": 10.0,
    }
    angles = beam_angles()
    assert angles[360] == pytest.approx(0.0) and angles[540] == pytest.approx(math.pi / 2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_raycast_matches_brute_force_on_random_maps(seed):
    occ = random_grid(seed)
    clearance = clearance_field(occ.blocked, occ.resolution)
    rng = np.random.default_rng(seed)
    angles = beam_angles()
    free = np.argwhere(occ.blocked == 0)
    for _ in range(4):
        i, j = free[rng.integers(len(free))]
        x, y = occ.cell_centres(i + rng.uniform(-0.5, 0.5), j + rng.uniform(-0.5, 0.5))
        pose = (float(x), float(y), rng.uniform(-math.pi, math.pi))
        fast = scan_at(occ.blocked, clearance, occ.origin, occ.resolution, pose, angles)
        np.testing.assert_allclose(fast, brute_force_ranges(occ, pose, angles), rtol=1e-5, atol=1e-5)


def test_no_return_is_inf_and_range_is_exact_in_a_big_room():
    occ = box_room(16.0, 16.0)
    clearance = clearance_field(occ.blocked, occ.resolution)
    angles = beam_angles()
    ranges = scan_at(occ.blocked, clearance, occ.origin, occ.resolution, (8.01, 8.01, 0.0), angles)
    corners = np.abs(np.abs(angles) % (math.pi / 2) - math.pi / 4) < 0.1
    assert np.isinf(ranges[corners]).all()  # the corners are 11 m away, beyond range_max
    # The walls' inner faces are one cell (0.05 m) in from the border; poses avoid exact cell edges.
    assert ranges[360] == pytest.approx(16.0 - 0.05 - 8.01, abs=1e-4)  # straight ahead (+x)
    assert ranges[540] == pytest.approx(16.0 - 0.05 - 8.01, abs=1e-4)  # left (+y)
    np.testing.assert_allclose(ranges, brute_force_ranges(occ, (8.01, 8.01, 0.0), angles), rtol=1e-5)
    turned = scan_at(occ.blocked, clearance, occ.origin, occ.resolution, (1.0, 8.01, math.pi), angles)
    assert turned[360] == pytest.approx(0.95, abs=1e-4)  # facing -x, 0.95 m from the west wall


def test_a_beam_starting_inside_an_obstacle_reads_zero():
    occ = box_room()
    clearance = clearance_field(occ.blocked, occ.resolution)
    ranges = scan_at(occ.blocked, clearance, occ.origin, occ.resolution, (0.02, 3.0, 0.0), beam_angles())
    assert (ranges == 0).all()


def test_noise_and_dropout():
    rng = np.random.default_rng(0)
    ranges = np.full(720, 5.0, dtype=np.float32)
    ranges[:10] = np.inf
    noisy = add_noise(ranges, rng, noise_std=0.05, dropout=0.0)
    assert np.isinf(noisy[:10]).all()
    assert 0.03 < np.std(noisy[10:]) < 0.07 and abs(np.mean(noisy[10:]) - 5.0) < 0.02
    dropped = add_noise(ranges, rng, noise_std=0.0, dropout=0.3)
    assert 0.2 < np.isinf(dropped[10:]).mean() < 0.4
    assert (dropped[np.isfinite(dropped)] == 5.0).all()


def test_bev_image_follows_the_local_map_layout():
    sensor = sensor_config()
    ranges = np.full(720, np.inf, dtype=np.float32)
    ranges[360] = 5.0  # a return 5 m straight ahead
    ranges[540] = 2.0  # and one 2 m to the left
    bev = ranges_to_bev(ranges, sensor)
    px = 15.0 / 200
    assert bev.sum() == 2
    assert bev[int((5.0 + 7.5) / px), int(7.5 / px)] == 1.0  # row along +x
    assert bev[int(7.5 / px), int((2.0 + 7.5) / px)] == 1.0  # column along +y
    with pytest.raises(ValueError, match="shape"):
        ranges_to_bev(ranges[:100], sensor)
