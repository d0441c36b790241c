"""Expert: drives around walls to the goal, and reaches >= 90% of random goals on an office;
the wandering expert heads for open space and drives an office without a goal."""

import numpy as np
import pytest

from sim.expert import ExpertParams, free_distance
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


def _room(width_cells: int = 300, height_cells: int = 200) -> OccupancyMap:
    grid = np.full((height_cells, width_cells), FREE, dtype=np.int8)  # 5 cm cells
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = OCCUPIED
    return OccupancyMap(grid, 0.05)


def test_free_distance_is_the_room_a_circle_has_along_a_heading():
    sim = Simulator(_room(), seed=0)  # 15 x 10 m; the walls' inner faces at x = 0.05 and 14.95 m
    clearance, (ox, oy, _) = sim._fields.clearance, sim.map.origin
    ahead = free_distance(clearance, ox, oy, 0.05, 5.0, 5.0, 0.0, 0.2, 20.0)
    assert ahead == pytest.approx(14.95 - 5.0 - 0.2, abs=0.1)  # stops where the circle touches the east wall
    assert free_distance(clearance, ox, oy, 0.05, 5.0, 5.0, 0.0, 0.2, 3.0) == 3.0  # capped
    assert free_distance(clearance, ox, oy, 0.05, 5.0, 5.0, np.pi, 0.2, 20.0) == pytest.approx(4.75, abs=0.1)


def test_the_wandering_expert_turns_towards_open_space_and_never_arrives():
    grid = np.full((200, 300), FREE, dtype=np.int8)
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = OCCUPIED
    grid[:, 148:152] = OCCUPIED  # a wall across the room ...
    grid[150:190, 148:152] = FREE  # ... with a 2 m doorway at its north end
    sim = Simulator(OccupancyMap(grid, 0.05), seed=0, expert=ExpertParams(objective="wander"))
    sim.reset(start=(3.0, 5.0, 0.0), goal=(3.5, 5.0))  # the goal is 0.5 m ahead: a goal expert would stop there
    ep = rollout(sim, 300, 5.0)
    assert ep.status == "timeout"  # no goal ends a wandering episode
    assert (np.asarray(ep.pose)[:, 0] > 8.0).any()  # through the doorway, into the other half


def test_the_wandering_expert_drives_an_office_without_crashing():
    occ = generate_office(5, width_m=40.0, height_m=20.0)
    wander = ExpertParams(objective="wander")
    statuses = [rollout(Simulator(occ, seed=[5, i], expert=wander), 600, 10.0).status for i in range(6)]
    assert statuses == ["timeout"] * 6  # 600 steps = 115 m each


@pytest.mark.parametrize("bad", [{"objective": "explore"}, {"w_open": -1.0}, {"open_cap": 0.0}])
def test_bad_expert_settings_are_refused(bad):
    with pytest.raises(ValueError, match="objective|w_open"):
        ExpertParams(**bad)
