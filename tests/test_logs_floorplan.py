"""A floor plan from a log's own scans (clients/logs/floorplan.py, `pact data floorplan`): a
scanned room gives back its walls, closed, and nothing a beam failed to return from becomes free;
and a building recorded in the simulator, drawn back from its scans, is one the simulator drives
in again and whose walls lie where the original's do."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from logs_fixtures import Room

from clients.logs.floorplan import MARGIN_CELLS, floorplan_from_scans
from clients.logs.scanmap import map_from_scans
from sim.dataset import open_dataset
from sim.maps import FREE, OCCUPIED, UNKNOWN, load_map_yaml
from sim.sensor import BeamLayout

LAYOUT = BeamLayout(720, -math.pi, math.pi / 360, 0.0, 30.0)
RES = 0.05
OFFICE = Path(__file__).resolve().parents[1] / "sim" / "maps" / "office_a.yaml"


@pytest.fixture(scope="module")
def room_scans():
    room = Room()
    return room, *room.scanned(LAYOUT)


def test_a_scanned_room_gives_back_closed_walls_and_no_free_space_beyond_a_missing_return(room_scans):
    room, pose, ranges = room_scans
    plan = floorplan_from_scans(ranges, pose, LAYOUT, resolution=RES)
    i, j = np.indices(plan.shape)
    x, y = plan.cell_centres(i, j)
    d = room.distance_to_surface(x, y)
    inside = (x > 0) & (x < room.W) & (y > 0) & (y < room.H)
    assert (plan.grid[inside & (d > 3 * RES)] == FREE).mean() > 0.99
    assert not (plan.grid[d > 2.5 * RES] == OCCUPIED).any()  # grown by one cell, no further
    # a wall is a closed line: every cell on it is occupied, not a dotted row of returns
    wall = (np.abs(y) < RES / 2) & (x > 0.5) & (x < room.W - 0.5)
    assert (plan.grid[wall] == OCCUPIED).all()
    # the beams out through the doorway returned nothing: the corridor beyond stays unknown
    # (the labels' grid clears it; a floor plan must not let a robot drive out there)
    beyond = (x > room.DOOR[0] + 0.2) & (x < room.DOOR[1] - 0.2) & (y > room.H + 0.2) & (y < room.H + 1.0)
    assert (plan.grid[beyond] == UNKNOWN).all()
    labels = map_from_scans(ranges, pose, LAYOUT, resolution=RES)
    assert labels.shape[0] > plan.shape[0]  # cropped to what was observed
    known = np.nonzero(plan.grid != UNKNOWN)
    assert min(known[0].min(), known[1].min()) == MARGIN_CELLS


def test_scans_without_a_return_are_refused():
    pose = np.zeros((1, 3))
    with pytest.raises(ValueError, match="no return"):
        floorplan_from_scans(np.full((1, LAYOUT.num_beams), np.inf, np.float32), pose, LAYOUT)


def _pact(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pact", *args], capture_output=True, text=True, timeout=300)


@pytest.mark.timeout(300)
def test_a_building_drawn_from_its_scans_is_one_the_simulator_drives_in(tmp_path):
    recorded = tmp_path / "log"
    r = _pact("sim", "record", "--map", str(OFFICE), "--episodes", "3", "--max-steps", "120", "--seed", "3",
              "--robot", "diffdrive", "--out", str(recorded))  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    plan_yaml = tmp_path / "plan" / "office.yaml"
    r = _pact("data", "floorplan", str(recorded), "--out", str(plan_yaml))
    assert r.returncode == 0, r.stderr[-2000:]
    plan, office = load_map_yaml(plan_yaml), load_map_yaml(OFFICE)
    # the drawn walls lie on the office's: each occupied cell within 0.15 m of an obstacle of it
    rows, cols = np.nonzero(plan.grid == OCCUPIED)
    x, y = plan.cell_centres(rows, cols)
    near = np.zeros(len(x), bool)
    for dx in np.arange(-3, 4) * RES:
        for dy in np.arange(-3, 4) * RES:
            c = np.floor((x + dx - office.origin[0]) / office.resolution).astype(int)
            rr = np.floor((y + dy - office.origin[1]) / office.resolution).astype(int)
            ok = (rr >= 0) & (rr < office.shape[0]) & (c >= 0) & (c < office.shape[1])
            near[ok] |= office.blocked[rr[ok], c[ok]] == 1
    assert near.mean() > 0.97, near.mean()
    again = tmp_path / "again"
    r = _pact("sim", "record", "--map", str(plan_yaml), "--episodes", "1", "--max-steps", "60", "--seed", "4",
              "--robot", "diffdrive", "--min-goal-distance", "5", "--out", str(again))  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert open_dataset(again).total_steps() > 10


def test_a_folder_that_is_no_dataset_is_one_line_and_exit_2(tmp_path):
    r = _pact("data", "floorplan", str(tmp_path), "--out", str(tmp_path / "m.yaml"))
    assert r.returncode == 2 and "cannot draw a floor plan" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
