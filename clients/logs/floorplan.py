"""A floor plan the simulator can drive in, drawn from a dataset's own scans at its poses:
``pact data floorplan``. With a log that has SLAM poses, this puts the simulator's robots and
scanners (docs/sim.md) in the building the log was recorded in.

It is the labels' log-odds grid (clients/logs/scanmap.py) with three changes, since a floor plan
is a world to ray-cast in rather than what a robot could know:

- a beam with no return clears nothing: glass, an open door or a long corridor must not become
  free space the simulated robot drives and sees through;
- returns count out to ``FLOORPLAN_RANGE_M``, so a simulated beam meets the far wall the real one
  met, and a reading beyond it says nothing either (some logs write no return as 50-51 m);
- each occupied cell grows by ``WALL_GROW_CELLS`` each way, closing the gaps a wall's samples
  leave, and the grid is cropped to what the scans observed, with a margin of unknown.

Unknown cells stay unknown: the simulator treats them as walls (sim.maps).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import ndimage

from clients.logs.scanmap import RESOLUTION_M, map_from_scans
from sim.dataset import open_dataset
from sim.maps import OCCUPIED, UNKNOWN, OccupancyMap
from sim.sensor import BeamLayout

FLOORPLAN_RANGE_M = 30.0  # indoor walls beyond this are rare, and the grid stays small
WALL_GROW_CELLS = 1
MARGIN_CELLS = 10


def _cropped(occ: OccupancyMap) -> OccupancyMap:
    """``occ`` cut to the box of its known cells plus MARGIN_CELLS."""
    rows, cols = np.nonzero(occ.grid != UNKNOWN)
    r0, c0 = max(rows.min() - MARGIN_CELLS, 0), max(cols.min() - MARGIN_CELLS, 0)
    r1, c1 = rows.max() + MARGIN_CELLS + 1, cols.max() + MARGIN_CELLS + 1
    x, y, yaw = occ.origin
    origin = (x + c0 * occ.resolution, y + r0 * occ.resolution, yaw)
    return OccupancyMap(occ.grid[r0:r1, c0:c1], occ.resolution, origin, occ.name)


def floorplan_from_scans(
    ranges: np.ndarray, pose: np.ndarray, layout: BeamLayout, *, resolution: float = RESOLUTION_M, name: str = "log"
) -> OccupancyMap:
    """The floor plan of scans ``ranges`` [N, beams] (REP 117, in ``layout``) at map-frame sensor
    poses ``pose`` [N, 3]."""
    said = np.where(ranges <= FLOORPLAN_RANGE_M, ranges, np.nan)  # no return, or too far: says nothing
    occ = map_from_scans(said, pose, layout, resolution=resolution, ray_cap=FLOORPLAN_RANGE_M, name=name)
    if not (occ.grid == OCCUPIED).any():
        raise ValueError("the scans hold no return to draw a wall from")
    grid = occ.grid.copy()
    square = np.ones((2 * WALL_GROW_CELLS + 1,) * 2, bool)
    grid[ndimage.binary_dilation(grid == OCCUPIED, structure=square)] = OCCUPIED
    return _cropped(OccupancyMap(grid, occ.resolution, occ.origin, name))


def floorplan_from_dataset(dataset: Path, *, resolution: float = RESOLUTION_M) -> tuple[OccupancyMap, int]:
    """The floor plan of every episode of ``dataset`` (all splits: the building is one), and the
    number of scans it was drawn from. The dataset's poses must be good ones (SLAM-corrected)."""
    ds = open_dataset(dataset)
    if ds.observation != "lidar":
        raise ValueError(f"{dataset} holds {ds.observation} frames; a floor plan is drawn from LiDAR scans")
    episodes = [ds.load(name) for name in ds.episode_names()]
    if not episodes:
        raise ValueError(f"{dataset} holds no episode")
    ranges = np.concatenate([np.asarray(e.ranges, np.float32) for e in episodes])
    pose = np.concatenate([np.asarray(e.pose, np.float64) for e in episodes])
    layout = BeamLayout(**ds.sensor)
    return floorplan_from_scans(ranges, pose, layout, resolution=resolution, name=Path(dataset).name), len(ranges)
