"""The map's memory of earlier scans (model/scan_memory.py): at the robot's own pose it marks the
cells ``sim.localmap.scan_cells`` does, a scan taken elsewhere lands where its walls are, and the
served memory (a robot's deltas one step at a time) places scans as evaluation does (poses of a
whole trajectory)."""

from __future__ import annotations

import math

import numpy as np

from model.configuration_pact import ScanConfig
from model.scan_memory import CellGeometry, ScanMemory, compose, in_frame_of, trajectory_evidence
from sim.localmap import FREE, HIT, LOCAL_MAP_EXTENT_M, LOCAL_MAP_SIZE, scan_cells
from sim.sensor import LOG_ODDS_FREE, LOG_ODDS_HIT

SCAN = ScanConfig()
CELLS = CellGeometry(SCAN, LOCAL_MAP_SIZE, LOCAL_MAP_EXTENT_M)
WALL_X = 3.0  # a wall across the map at x = 3 m: row 44 of the 0.234 m cells, not on a row's edge


def wall_scan(pose: tuple[float, float, float]) -> np.ndarray:
    """The ranges a scan taken at ``pose`` measures to the wall x = WALL_X (+inf where it looks away)."""
    direction = pose[2] + SCAN.angle_min + SCAN.angle_increment * np.arange(SCAN.num_beams)
    with np.errstate(divide="ignore"):
        r = (WALL_X - pose[0]) / np.cos(direction)
    return np.where((r > 0) & (r <= SCAN.range_max), r, np.inf).astype(np.float32)


def test_at_the_centre_it_marks_the_cells_scan_cells_does():
    rng = np.random.default_rng(0)
    for _ in range(5):
        ranges = rng.uniform(0.2, 12.0, SCAN.num_beams).astype(np.float32)
        ranges[rng.random(SCAN.num_beams) < 0.1] = np.inf
        ranges[rng.random(SCAN.num_beams) < 0.05] = np.nan
        ranges[rng.random(SCAN.num_beams) < 0.02] = -np.inf
        cells = scan_cells(ranges, SCAN)
        want = np.where(cells == HIT, LOG_ODDS_HIT, np.where(cells == FREE, LOG_ODDS_FREE, 0.0))
        np.testing.assert_array_equal(CELLS.log_odds(CELLS.points(ranges), np.zeros(3)), want.astype(np.float32))


def test_a_scan_taken_elsewhere_lands_on_its_wall():
    row = math.floor((WALL_X + LOCAL_MAP_EXTENT_M / 2) / (LOCAL_MAP_EXTENT_M / LOCAL_MAP_SIZE))
    for pose in [(1.0, 0.0, 0.0), (1.0, 0.5, 0.3), (-2.0, -1.0, -0.6)]:
        lo = CELLS.log_odds(CELLS.points(wall_scan(pose)), np.array(pose))
        hit_rows = np.nonzero(lo == LOG_ODDS_HIT)[0]
        assert len(hit_rows) > 10 and set(hit_rows) == {row}, pose
        assert (lo[row + 1 :] != LOG_ODDS_FREE).all()  # nothing beyond the wall was seen through it
        x, y = pose[0], pose[1]
        own = (math.floor((x + 7.5) / CELLS.cell), math.floor((y + 7.5) / CELLS.cell))
        assert lo[own] == LOG_ODDS_FREE  # the beams pass the cell the scan was taken in


def test_served_memory_places_scans_as_evaluation_does():
    rng = np.random.default_rng(1)
    steps = 12
    deltas = rng.uniform([0.1, -0.05, -0.2], [0.4, 0.05, 0.2], (steps, 3))  # forward, a little sideways, turning
    poses = [np.array([0.5, -1.0, 0.2])]
    for delta in deltas[1:]:
        poses.append(compose(poses[-1], delta))
    scans = np.stack([wall_scan(tuple(in_frame_of(np.zeros(3), p))) for p in poses])
    rows = np.arange(steps)
    want = trajectory_evidence(CELLS, scans, np.stack(poses), rows, memory=4)
    memory = ScanMemory(4)
    for t in rows:
        memory.add(int(t), CELLS.points(scans[t]), None if t == 0 else deltas[t])
        np.testing.assert_allclose(memory.evidence(CELLS), want[t], atol=1e-5)
    assert len(memory.steps) == 5  # the newest and the 4 before it
    memory.add(steps + 5, CELLS.points(scans[0]), None)  # a gap: the scans before it cannot be placed
    assert not memory.evidence(CELLS).any()
