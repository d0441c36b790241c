"""Ground-truth local occupancy for the mapping head (the one owner of this convention).

``local_map[r, c]`` (uint8) is a 64 x 64 grid covering 15 x 15 m centred on the robot and
aligned with its heading: cell (r, c) has its centre at robot-frame x = (r + 0.5) * res - 7.5,
y = (c + 0.5) * res - 7.5 with res = 15 / 64, so rows run along +x (forward) and columns along
+y (left). Each cell says what its whole square holds, read from the map cells under a grid of
points spread over it (one per map cell), as a ``nav_msgs/OccupancyGrid`` does with 0 / 100 / -1:
occupied if any point lands on an obstacle's surface, else free if any lands on free space, else
unknown. So the cell a scan's return lies in is occupied, as in a log-odds map of the scans
(``clients.logs.scanmap``), whichever side of the surface the cell's centre falls.

- ``LABEL_FREE`` (0, values in ``sim.labels``): free space;
- ``LABEL_OCCUPIED`` (1): an obstacle's surface, an occupied map cell next to free space (what a
  scan's return can land on);
- ``LABEL_UNKNOWN`` (255): what no scan can see: the map's unknown cells, anything off the map,
  and the inside of solid obstacles (the outer wall's far side, a desk's interior).

Training and evaluation score the known cells only (``sim.labels.known``): a label that called the
unknowable occupied taught the head to draw a blur behind every wall.
"""

from __future__ import annotations

import math
import weakref

import numba
import numpy as np
from scipy import ndimage

from sim.labels import LABEL_FREE, LABEL_OCCUPIED, LABEL_UNKNOWN, LOCAL_MAP_EXTENT_M, LOCAL_MAP_SIZE
from sim.maps import BLOCKED_AT, OccupancyMap


def local_map_config() -> dict:
    return {
        "size": LOCAL_MAP_SIZE,
        "extent_m": LOCAL_MAP_EXTENT_M,
        "resolution": LOCAL_MAP_EXTENT_M / LOCAL_MAP_SIZE,
        "convention": "local_map[r, c]: centre at robot-frame x=(r+0.5)*res-extent/2, y=(c+0.5)*res-extent/2; "
        f"{LABEL_FREE} = free, {LABEL_OCCUPIED} = occupied, {LABEL_UNKNOWN} = unknown; "
        "a cell is occupied if a surface lies in its square",
        "labels": {"free": LABEL_FREE, "occupied": LABEL_OCCUPIED, "unknown": LABEL_UNKNOWN},
    }


# map -> its label grid, computed once per map object
_LABELS: weakref.WeakKeyDictionary[OccupancyMap, np.ndarray] = weakref.WeakKeyDictionary()


def label_grid(occ: OccupancyMap) -> np.ndarray:
    """uint8 [H, W] of ``occ``'s cells in the labels' values (module docstring)."""
    if occ not in _LABELS:
        free = (occ.grid >= 0) & (occ.grid < BLOCKED_AT)
        occupied = occ.grid >= BLOCKED_AT
        surface = occupied & ndimage.binary_dilation(free, structure=np.ones((3, 3), bool))  # diagonals too
        labels = np.full(occ.grid.shape, LABEL_UNKNOWN, np.uint8)
        labels[free], labels[surface] = LABEL_FREE, LABEL_OCCUPIED
        _LABELS[occ] = labels
    return _LABELS[occ]


def points_per_side(map_resolution: float) -> int:
    """How many points along each side of a label cell sample the map: one per map cell."""
    return max(1, math.ceil(LOCAL_MAP_EXTENT_M / LOCAL_MAP_SIZE / map_resolution - 1e-9))


@numba.njit(cache=True, nogil=True)
def fill_local_map(labels, origin_x, origin_y, res, x, y, theta, points, out):
    """Write the robot-centred, heading-aligned labels around pose (x, y, theta) into ``out``,
    each cell from ``points`` x ``points`` samples of its square (module docstring)."""
    n = out.shape[0]
    cell = LOCAL_MAP_EXTENT_M / n
    half = LOCAL_MAP_EXTENT_M / 2
    c = math.cos(theta)
    s = math.sin(theta)
    h, w = labels.shape
    for r in range(n):
        for q in range(n):
            label = LABEL_UNKNOWN
            for a in range(points):
                xr = (r + (a + 0.5) / points) * cell - half
                for b in range(points):
                    yr = (q + (b + 0.5) / points) * cell - half
                    j = int(math.floor((x + c * xr - s * yr - origin_x) / res))
                    i = int(math.floor((y + s * xr + c * yr - origin_y) / res))
                    if 0 <= i < h and 0 <= j < w:
                        seen = labels[i, j]
                        if seen == LABEL_OCCUPIED:
                            label = LABEL_OCCUPIED
                        elif seen == LABEL_FREE and label == LABEL_UNKNOWN:
                            label = LABEL_FREE
            out[r, q] = label


def local_map_at(occ: OccupancyMap, pose) -> np.ndarray:
    """uint8 [64, 64] local map of ``occ`` at ``pose`` (x, y, theta)."""
    out = np.empty((LOCAL_MAP_SIZE, LOCAL_MAP_SIZE), dtype=np.uint8)
    ox, oy = occ.origin[:2]
    points = points_per_side(occ.resolution)
    fill_local_map(label_grid(occ), ox, oy, occ.resolution, float(pose[0]), float(pose[1]), float(pose[2]), points, out)
    return out


# What one scan says about each local-map cell (evaluation splits the mapping error by it).
UNOBSERVED, FREE, HIT = 0, 1, 2


@numba.njit(cache=True, nogil=True)
def fill_scan_cells(ranges, angle_min, angle_increment, range_min, range_max, out):
    """Write, per local-map cell, HIT if a valid return lies in it, FREE if a beam passes through
    it, else UNOBSERVED (behind a wall or out of range). The scan is taken at the robot's pose,
    the map's centre. REP 117: +inf is no return within range_max (free along the whole beam);
    NaN, -inf and out-of-range values say nothing."""
    n = out.shape[0]
    cell = LOCAL_MAP_EXTENT_M / n
    half = LOCAL_MAP_EXTENT_M / 2
    out[:] = UNOBSERVED
    for b in range(ranges.shape[0]):
        r = ranges[b]
        hit = math.isfinite(r) and range_min <= r <= range_max
        if not hit and r != math.inf:
            continue
        free_to = r if hit else range_max
        a = angle_min + b * angle_increment
        c = math.cos(a)
        s = math.sin(a)
        d = cell / 4
        while d < free_to:
            i = int(math.floor((d * c + half) / cell))
            j = int(math.floor((d * s + half) / cell))
            if i < 0 or j < 0 or i >= n or j >= n:
                break
            if out[i, j] == UNOBSERVED:
                out[i, j] = FREE
            d += cell / 2
        if hit:
            i = int(math.floor((r * c + half) / cell))
            j = int(math.floor((r * s + half) / cell))
            if 0 <= i < n and 0 <= j < n:
                out[i, j] = HIT


def scan_cells(ranges: np.ndarray, scan) -> np.ndarray:
    """uint8 [64, 64] UNOBSERVED / FREE / HIT of each local-map cell for one scan (``scan``: a
    ScanConfig or anything with its angle and range fields)."""
    out = np.empty((LOCAL_MAP_SIZE, LOCAL_MAP_SIZE), dtype=np.uint8)
    r = np.ascontiguousarray(ranges, dtype=np.float64)
    fill_scan_cells(r, scan.angle_min, scan.angle_increment, scan.range_min, scan.range_max, out)
    return out
