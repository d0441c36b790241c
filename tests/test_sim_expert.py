"""Expert: drives around walls to the goal, and reaches >= 90% of random goals on an office."""

import numpy as np
import pytest

from sim.maps import FREE, OCCUPIED, OccupancyMap
from sim.office import generate_office
from sim.record import rollout
from sim.simulator import SimError, Simulator


def test_expert_drives_around_a_wall_to_the_goal():
    grid = np.full((200, 300), FREE, dtype=np.int8)  # 15 x 10 m
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = OCCUPIED
    grid[:140, 148:152] = OCCUPIED  # a wall from the south, with a 3 m gap at the north
    sim = Simulator(OccupancyMap(grid, 0.05), seed=0)
    sim.reset(start=(3.0, 2.0, 0.0), goal=(12.0, 2.0))  # straight ahead, but through the wall
    ep = rollout(sim, 400, 5.0)
    assert ep.status == "goal"
    assert ep.pose[:, 1].max() > 7.0  # it went round through the gap


def test_unreachable_goal_and_colliding_start_are_refused():
    grid = np.full((100, 200), FREE, dtype=np.int8)
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = OCCUPIED
    grid[:, 98:102] = OCCUPIED  # two sealed rooms
    sim = Simulator(OccupancyMap(grid, 0.05), seed=0)
    with pytest.raises(SimError, match="unreachable"):
        sim.reset(start=(2.0, 2.5, 0.0), goal=(8.0, 2.5))
    with pytest.raises(SimError, match="collides"):
        sim.reset(start=(4.95, 2.5, 0.0), goal=(2.0, 2.5))
    with pytest.raises(SimError, match="free space"):
        sim.reset(goal=(5.0, 2.5))  # inside the wall


def test_a_map_with_no_free_space_is_refused():
    with pytest.raises(SimError, match="no free space"):
        Simulator(OccupancyMap(np.full((50, 50), OCCUPIED, dtype=np.int8), 0.05))


def test_expert_reaches_90_percent_of_random_goals_on_a_generated_office():
    occ = generate_office(5, width_m=40.0, height_m=20.0)
    statuses = []
    for i in range(20):
        ep = rollout(Simulator(occ, seed=[5, i]), 1000, 10.0)
        statuses.append(ep.status)
    assert statuses.count("goal") >= 18, statuses
