"""Local-map ground truth: robot-centred, heading-aligned, rows along +x, columns along +y."""

import math

import numpy as np
from sim_fixtures import box_room

from sim.labels import LABEL_FREE, LABEL_OCCUPIED, LABEL_UNKNOWN, known
from sim.localmap import LOCAL_MAP_EXTENT_M, LOCAL_MAP_SIZE, label_grid, local_map_at
from sim.maps import FREE, OCCUPIED, UNKNOWN, OccupancyMap

RES = LOCAL_MAP_EXTENT_M / LOCAL_MAP_SIZE


def _row(x):  # robot-frame x -> local-map row
    return int((x + 7.5) / RES)


def test_obstacle_ahead_and_left_land_in_the_documented_cells():
    grid = np.full((400, 400), FREE, dtype=np.int8)  # 20 x 20 m, origin (0, 0)
    grid[195:205, 295:305] = OCCUPIED  # a 0.5 m block centred at (15, 10)
    occ = OccupancyMap(grid, 0.05)
    facing_east = local_map_at(occ, (10.0, 10.0, 0.0))
    assert facing_east[_row(5.0), _row(0.0)] == 1  # 5 m ahead
    assert facing_east.sum() in range(1, 10)
    facing_north = local_map_at(occ, (10.0, 10.0, math.pi / 2))
    assert facing_north[_row(0.0), _row(-5.0)] == 1  # the block is now 5 m to the right (-y)
    np.testing.assert_array_equal(np.rot90(facing_east, k=-1), facing_north)


def test_off_map_is_unknown_and_dtype():
    occ = box_room(4.0, 4.0)
    lm = local_map_at(occ, (2.0, 2.0, 0.3))
    assert lm.dtype == np.uint8 and lm.shape == (64, 64)
    assert lm[0, 0] == LABEL_UNKNOWN and lm[63, 63] == LABEL_UNKNOWN  # 10 m away: outside the 4 m room
    assert lm[32, 32] == LABEL_FREE  # the robot's own cell
    assert set(np.unique(lm)) == {LABEL_FREE, LABEL_OCCUPIED, LABEL_UNKNOWN}


def test_labels_know_a_walls_surface_but_not_its_inside_nor_the_maps_unknown():
    """A 2 m thick wall: its faces (the occupied map cells next to free space) are occupied, its
    inside unknown; the grid's own unknown cells stay unknown."""
    grid = np.full((200, 400), FREE, dtype=np.int8)  # 20 x 10 m at 0.05 m
    grid[:, 200:240] = OCCUPIED  # x in [10, 12) m
    grid[:, 300:] = UNKNOWN  # x >= 15 m
    occ = OccupancyMap(grid, 0.05)
    labels = label_grid(occ)
    assert (labels[:, 200] == LABEL_OCCUPIED).all() and (labels[:, 239] == LABEL_OCCUPIED).all()
    assert (labels[:, 201:239] == LABEL_UNKNOWN).all()
    assert (labels[:, 300:] == LABEL_UNKNOWN).all() and (labels[:, :200] == LABEL_FREE).all()
    lm = local_map_at(occ, (8.0, 5.0, 0.0))  # facing the wall 2 m ahead
    assert lm[_row(2.0), _row(0.0)] == LABEL_OCCUPIED and lm[_row(3.0), _row(0.0)] == LABEL_UNKNOWN
    assert lm[_row(5.0), _row(0.0)] == LABEL_FREE  # behind the wall, the free space of the next room
    assert not known(lm)[_row(3.0), _row(0.0)] and known(lm)[_row(2.0), _row(0.0)]


def test_the_cell_a_return_lies_in_is_occupied_whichever_side_of_the_wall_its_centre_falls():
    """A thin wall's face at every offset within a label cell: the label cell holding the face is
    occupied, as a log-odds map of the scans would say, and the cells before it are free."""
    for offset in np.linspace(0.0, RES, 9, endpoint=False):
        grid = np.full((200, 400), FREE, dtype=np.int8)  # 0.05 m cells
        first = round((10.0 + offset) / 0.05)
        grid[:, first : first + 2] = OCCUPIED  # a 0.1 m wall whose face is at x = first * 0.05
        occ = OccupancyMap(grid, 0.05)
        lm = local_map_at(occ, (8.0, 5.0, 0.0))  # the face 2 m + offset ahead
        ahead = lm[:, _row(0.0)]
        face_row = _row(first * 0.05 + 0.025 - 8.0)
        assert ahead[face_row] == LABEL_OCCUPIED, offset
        assert (ahead[_row(0.0) : face_row - 1] == LABEL_FREE).all(), offset


def test_a_grid_as_coarse_as_the_labels_is_sampled_once_per_cell():
    from sim.localmap import points_per_side

    assert points_per_side(RES) == 1 and points_per_side(RES * 1.5) == 1
    assert points_per_side(0.05) == 5 and points_per_side(0.1) == 3


def test_scan_cells_mark_walls_hit_the_room_free_and_beyond_unobserved():
    from model.configuration_pact import ScanConfig
    from sim.fields import clearance_field
    from sim.lidar import scan_at
    from sim.localmap import FREE as SEEN_FREE
    from sim.localmap import HIT, UNOBSERVED, scan_cells
    from sim.sensor import beam_angles

    occ = box_room(6.0, 4.0)  # walls 3 m ahead/behind and 2 m left/right of the centre
    pose = (3.0, 2.0, 0.0)
    clearance = clearance_field(occ.blocked, occ.resolution)
    ranges = scan_at(occ.blocked, clearance, occ.origin[:2], occ.resolution, pose, beam_angles())
    cells = scan_cells(ranges, ScanConfig())
    truth = local_map_at(occ, pose)
    assert cells[_row(0.0), _row(0.0)] == SEEN_FREE and cells[_row(2.5), _row(0.0)] == SEEN_FREE
    assert cells[_row(2.99), _row(0.0)] == HIT and cells[_row(0.0), _row(1.99)] == HIT  # the walls' faces
    assert cells[_row(5.0), _row(0.0)] == UNOBSERVED and cells[_row(0.0), _row(-4.0)] == UNOBSERVED
    assert truth[cells == SEEN_FREE].mean() < 0.02  # what a beam passed through is free
    assert (truth[cells == UNOBSERVED] == LABEL_UNKNOWN).all()  # everything outside the room


def test_scan_cells_follow_rep117_no_return_is_free_to_range_max_and_nan_says_nothing():
    from model.configuration_pact import ScanConfig
    from sim.localmap import FREE as SEEN_FREE
    from sim.localmap import UNOBSERVED, scan_cells

    scan = ScanConfig(num_beams=4, angle_min=0.0, angle_increment=math.pi / 2, range_min=0.0, range_max=10.0)
    cells = scan_cells(np.array([np.inf, np.nan, -np.inf, 0.5], np.float32), scan)  # +x, +y, -x, -y
    assert cells[_row(7.0), _row(0.0)] == SEEN_FREE  # no return ahead: free to the map's edge
    assert cells[_row(0.0), _row(3.0)] == UNOBSERVED and cells[_row(-3.0), _row(0.0)] == UNOBSERVED
    assert cells[_row(0.0), _row(-2.0)] == UNOBSERVED  # beyond the 0.5 m return on the right
