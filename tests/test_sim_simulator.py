"""Simulator facade: random episodes, sensing with noise, caching, and bad requests."""

import math

import numpy as np
import pytest

from sim.office import generate_office
from sim.simulator import SimError, Simulator, load_map


@pytest.fixture(scope="module")
def office():
    return generate_office(2, width_m=30.0, height_m=15.0)


def test_random_resets_are_valid_and_seeded(office):
    a, b = Simulator(office, seed=4), Simulator(office, seed=4)
    for _ in range(5):
        start = a.reset(min_distance=8.0)
        assert np.array_equal(start, b.reset(min_distance=8.0))
        assert math.dist(start[:2], a.goal) >= 8.0
        assert a.footprint_clearance(start) > 0
        assert np.isfinite(a.cost_to_go(a.goal)[a._cell(*start[:2])])


def test_scan_local_map_and_step_shapes(office):
    sim = Simulator(office, seed=0)
    sim.reset()
    ranges, lm = sim.scan(), sim.local_map()
    assert ranges.dtype == np.float32 and ranges.shape == (720,)
    assert lm.dtype == np.uint8 and lm.shape == (64, 64)
    result = sim.step(sim.expert_action())
    assert result.pose.shape == (3,) and np.array_equal(result.pose, sim.pose)


def test_noise_and_dropout_change_the_scan_reproducibly(office):
    clean = Simulator(office, seed=1)
    start = clean.reset()
    noisy = [Simulator(office, seed=1, range_noise_std=0.05, dropout=0.1) for _ in range(2)]
    scans = []
    for sim in noisy:
        sim.reset(start=start, goal=clean.goal)
        scans.append(sim.scan())
    np.testing.assert_array_equal(scans[0], scans[1])
    base = clean.scan()
    dropped = np.isinf(scans[0]) & np.isfinite(base)
    assert 0.05 < dropped.mean() < 0.15
    both = np.isfinite(scans[0]) & np.isfinite(base)
    assert 0.03 < np.std(scans[0][both] - base[both]) < 0.07


def test_cost_to_go_is_cached_per_goal(office):
    sim = Simulator(office, seed=0)
    sim.reset()
    assert sim.cost_to_go(sim.goal) is sim.cost_to_go(sim.goal)
    assert Simulator(office, seed=0)._fields is sim._fields  # per-map fields are shared


def test_bad_requests(office):
    sim = Simulator(office, seed=0)
    with pytest.raises(SimError, match="reset"):
        sim.expert_action()
    with pytest.raises(SimError, match="dt"):
        Simulator(office, dt=0.0)
    with pytest.raises(SimError, match="dropout"):
        Simulator(office, dropout=1.5)
    sim.reset()
    with pytest.raises(SimError, match="finite"):
        sim.step(float("nan"))


def test_load_map_sources(tmp_path):
    assert load_map("procedural", 1).shape == (620, 1520)
    with pytest.raises(ValueError, match="not found|cannot read"):
        load_map(tmp_path / "nope.yaml")
