"""The discrete agent (exact steps, collisions, stop), the A* expert reaching goals on a checked-in
map, PointNav metrics, and bad requests refused with a reason."""

import math
from pathlib import Path

import numpy as np
import pytest
from sim_fixtures import box_room

from sim.habitat.agent import ACTIONS, FORWARD, FORWARD_STEP_M, GOAL_RADIUS, LEFT, RIGHT, STOP
from sim.habitat.simulator import HabitatSim, SimError
from sim.maps import OCCUPIED, OccupancyMap, load_map_yaml

OFFICE_A = Path(__file__).resolve().parents[1] / "sim" / "maps" / "office_a.yaml"


@pytest.fixture(scope="module")
def office():
    return load_map_yaml(OFFICE_A)


def test_action_names_follow_habitat_order():
    assert ACTIONS == ("stop", "forward", "left", "right") and (STOP, FORWARD, LEFT, RIGHT) == (0, 1, 2, 3)


def test_steps_are_exact_and_a_blocked_forward_does_not_move():
    sim = HabitatSim(box_room(10.0, 6.0), image_size=32)
    sim.reset(start=(9.35, 3.0, 0.0), goal=(2.0, 3.0))  # front wall face at x = 9.95
    r = sim.step(FORWARD)  # to 9.60: 0.35 m clearance >= the 0.18 m radius
    assert not r.collided and np.allclose(r.pose, (9.35 + FORWARD_STEP_M, 3.0, 0.0))
    r = sim.step(FORWARD)  # to 9.85 would put the disc into the wall
    assert r.collided and np.allclose(r.pose, (9.60, 3.0, 0.0))
    assert np.isclose(sim.step(LEFT).pose[2], math.radians(10)) and np.isclose(sim.step(RIGHT).pose[2], 0.0)
    m = sim.metrics()
    assert (m.steps, m.collisions, m.success) == (4, 1, False) and np.isclose(m.path_length, FORWARD_STEP_M)
    r = sim.step(STOP)  # far from the goal: the episode ends as a failure
    assert r.done and not r.success and sim.metrics().spl == 0.0
    with pytest.raises(SimError, match="episode is over"):
        sim.step(FORWARD)
    with pytest.raises(SimError, match="episode is over"):
        sim.expert_action()


@pytest.mark.parametrize("bad", [-1, 4, 1.0, True, "forward", None])
def test_bad_actions_are_refused(bad):
    sim = HabitatSim(box_room(), image_size=32)
    sim.reset()
    with pytest.raises(SimError, match="action must be an integer index"):
        sim.step(bad)


def test_bad_resets_are_refused():
    grid = box_room(10.0, 6.0).grid.copy()
    grid[:, 99:101] = OCCUPIED  # a wall splitting the room in two
    sim = HabitatSim(OccupancyMap(grid, 0.05), image_size=32)
    with pytest.raises(SimError, match="collides"):
        sim.reset(start=(0.1, 3.0, 0.0), goal=(8.0, 3.0))
    with pytest.raises(SimError, match="unreachable"):
        sim.reset(start=(2.0, 3.0, 0.0), goal=(8.0, 3.0))
    with pytest.raises(SimError, match="min_distance"):
        sim.reset(min_distance=5.0, max_distance=2.0)
    with pytest.raises(SimError, match="before step"):
        HabitatSim(box_room(), image_size=32).step(FORWARD)
    with pytest.raises(SimError, match="image size"):
        HabitatSim(box_room(), image_size=2)


def test_expert_reaches_random_goals_on_office_a(office):
    sim = HabitatSim(office, image_size=32, seed=3)
    for _ in range(8):
        start = sim.reset(min_distance=4.0, max_distance=15.0)
        assert 4.0 <= math.dist(start[:2], sim.goal) <= 15.0
        for _ in range(500):
            r = sim.step(sim.expert_action())
            if r.done:
                break
        m = sim.metrics()
        assert m.success and m.collisions == 0 and m.distance_to_goal < GOAL_RADIUS
        assert 0.9 < m.spl <= 1.0 and m.shortest_path_length >= math.dist(start[:2], sim.goal) - 1e-6


def test_expert_turns_before_moving_and_recovers_from_a_detour(office):
    sim = HabitatSim(office, image_size=32, seed=5)
    start = sim.reset(min_distance=5.0, max_distance=10.0)
    away = math.atan2(*(sim.goal - start[:2])[::-1]) + math.pi
    sim.reset(start=(start[0], start[1], away), goal=sim.goal)  # facing away: the expert turns first
    for _ in range(3):
        action = sim.expert_action()
        assert action in (LEFT, RIGHT)
        sim.step(action)
    for _ in range(6):  # walked off the path by hand: the expert replans and still gets there
        sim.step(RIGHT)
    for _ in range(4):
        sim.step(FORWARD)
    for _ in range(500):
        if sim.step(sim.expert_action()).done:
            break
    assert sim.metrics().success


def test_same_seed_same_episode(office):
    a, b = HabitatSim(office, image_size=32, seed=[1, 2]), HabitatSim(office, image_size=32, seed=[1, 2])
    assert np.array_equal(a.reset(), b.reset()) and np.array_equal(a.goal, b.goal)
    assert np.array_equal(a.image(), b.image()) and a.local_map().shape == (64, 64)


def test_a_blocked_agent_turns_steadily_to_a_free_heading():
    """Forward blocked along the target's bearing: the expert turns one way to the nearest free
    heading and goes, instead of dithering left-right (seen on the recorder before the fix)."""
    from sim.habitat.expert import turn_or_forward

    def fits(heading: float) -> bool:  # only headings more than 25 deg off +x are free
        return abs(math.remainder(heading, 2 * math.pi)) > math.radians(25)

    pose, actions = np.array([0.0, 0.0, math.radians(3)]), []
    for _ in range(10):
        actions.append(turn_or_forward(pose, np.array([5.0, 0.0]), fits))
        if actions[-1] == FORWARD:
            break
        pose[2] += math.radians(10) * (1 if actions[-1] == LEFT else -1)
    assert actions == [RIGHT, RIGHT, RIGHT, FORWARD]  # 3 -> -27 deg: the free heading nearest 0 (33 is farther)
