"""The occupancy grid of a log's own scans (clients/logs/scanmap.py): a room scanned from known
poses gives back its walls and free floor, nothing unobserved is occupied, no-return beams clear
without marking, and NaN / -inf beams say nothing."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from logs_fixtures import Room

from clients.logs.scanmap import map_from_scans
from sim.maps import FREE, OCCUPIED, UNKNOWN
from sim.sensor import BeamLayout

LAYOUT = BeamLayout(720, -math.pi, math.pi / 360, 0.0, 30.0)
RES = 0.05


@pytest.fixture(scope="module")
def scans():
    room = Room()
    return room, *room.scanned(LAYOUT)


def cell_centres(occ):
    i, j = np.indices(occ.shape)
    return occ.cell_centres(i, j)


def test_a_scanned_room_gives_back_its_walls_and_floor(scans):
    room, pose, ranges = scans
    occ = map_from_scans(ranges, pose, LAYOUT, resolution=RES)
    x, y = cell_centres(occ)
    d = room.distance_to_surface(x, y)
    inside = (x > 0) & (x < room.W) & (y > 0) & (y < room.H)
    # every return lands in its cell: the cells the returns fall in are occupied
    hit = np.isfinite(ranges)
    a = pose[:, 2:3] + LAYOUT.angles()
    hx, hy = (pose[:, 0:1] + ranges * np.cos(a))[hit], (pose[:, 1:2] + ranges * np.sin(a))[hit]
    rows, cols = (np.floor((v - o) / RES).astype(int) for v, o in ((hy, occ.origin[1]), (hx, occ.origin[0])))
    hit_cells = occ.grid[rows, cols]
    assert (hit_cells == OCCUPIED).mean() > 0.97
    # the floor is free and nothing away from a surface is occupied (observed or not)
    floor = inside & (d > 2 * RES)
    assert (occ.grid[floor] == FREE).mean() > 0.99
    assert not (occ.grid[d > 1.5 * RES] == OCCUPIED).any()
    # the pillar's inside and the world behind the walls were never seen: unknown, not occupied
    (x0, x1), (y0, y1) = room.PILLAR
    core = (x > x0 + 2 * RES) & (x < x1 - 2 * RES) & (y > y0 + 2 * RES) & (y < y1 - 2 * RES)
    assert (occ.grid[core] == UNKNOWN).all()
    behind = ((y < -3 * RES) | (x < -3 * RES) | (x > room.W + 3 * RES)) & (y < room.H)
    assert (occ.grid[behind] == UNKNOWN).all()
    # no-return beams out through the doorway clear the corridor beyond it, and mark nothing
    beyond = (x > room.DOOR[0] + 0.2) & (x < room.DOOR[1] - 0.2) & (y > room.H + 0.2) & (y < room.H + 1.0)
    assert (occ.grid[beyond] == FREE).all()


def test_nan_and_negative_infinity_beams_say_nothing(scans):
    room, pose, ranges = scans
    occ = map_from_scans(ranges, pose, LAYOUT, resolution=RES)
    noisy = np.concatenate([ranges, np.full((2, LAYOUT.num_beams), np.nan, np.float32)])
    noisy[-1, ::2] = -np.inf
    same = map_from_scans(noisy, np.concatenate([pose, pose[:2]]), LAYOUT, resolution=RES)
    assert same.origin == occ.origin and np.array_equal(same.grid, occ.grid)


def test_the_grid_covers_every_pose_and_builds_fast():
    room = Room()
    pose = room.loop(900)
    layout = BeamLayout(180, -math.pi / 2, math.pi / 180, 0.0, 80.0)
    ranges = np.stack([room.ranges(p, layout) for p in pose])
    t0 = time.perf_counter()
    occ = map_from_scans(ranges, pose, layout)
    assert time.perf_counter() - t0 < 10  # 900 scans: well under a second on one core
    width, height = occ.size_m
    lo = np.array(occ.origin[:2])
    assert (pose[:, :2] > lo).all() and (pose[:, :2] < lo + (width, height)).all()


@pytest.mark.parametrize("resolution", [0.0, -0.1, math.nan, math.inf])
def test_a_bad_resolution_is_refused(resolution, scans):
    _, pose, ranges = scans
    with pytest.raises(ValueError, match="--map-resolution must be a positive number of metres"):
        map_from_scans(ranges, pose, LAYOUT, resolution=resolution)
