"""An occupancy grid of a whole log from its own scans at their poses (numpy only), for logs with
good (SLAM-corrected) poses and no floor plan: ``pact data import --map-from-scans``.

A standard log-odds grid: each beam adds ``LOG_ODDS_FREE`` once to every cell it passes before
its return and ``LOG_ODDS_HIT`` to the cell of the return. A no-return beam (``+inf``) clears
cells up to the ray cap and marks nothing occupied; ``NaN`` and ``-inf`` say nothing. Returns
beyond the ray cap count as no return there: far returns are spread over several cells by the
beam's width, and a label never reaches that far (``RAY_CAP_M`` is the local map's half
diagonal). A cell ends occupied when its evidence is positive, free when negative, and unknown
(-1) when no beam touched it (or the evidence cancels): an unobserved cell is never occupied.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from sim.labels import LOCAL_MAP_EXTENT_M
from sim.maps import FREE, OCCUPIED, UNKNOWN, OccupancyMap
from sim.sensor import LOG_ODDS_FREE, LOG_ODDS_HIT, BeamLayout

# The simulator's floor-plan cells. A label cell reads every map cell in its square
# (sim.localmap), so a fine grid puts a wall's face in the label cell its returns lie in: on four
# real buildings 87 % of the cells holding a return are labelled occupied, against 66 % with a
# grid of the label's own cells (docs/data.md).
RESOLUTION_M = 0.05
RAY_CAP_M = LOCAL_MAP_EXTENT_M / 2 * math.sqrt(2)  # the farthest a local-map cell is from its robot
SCANS_PER_CHUNK = 64  # bounds the memory of one pass (consecutive scans cover a small box)


def _rays(ranges: np.ndarray, pose: np.ndarray, angles: np.ndarray, cap: float) -> tuple[np.ndarray, ...]:
    """Every usable beam as (origin x, origin y, cos, sin, free length, hit)."""
    r = np.asarray(ranges, np.float64)
    usable = np.isfinite(r) | np.isposinf(r)
    hit = np.isfinite(r) & (r < cap)
    length = np.where(hit, r, cap)
    heading = pose[:, 2:3].astype(np.float64) + angles[None, :]
    x = np.broadcast_to(pose[:, 0:1].astype(np.float64), r.shape)
    y = np.broadcast_to(pose[:, 1:2].astype(np.float64), r.shape)
    return x[usable], y[usable], np.cos(heading[usable]), np.sin(heading[usable]), length[usable], hit[usable]


def _chunks(n: int) -> Iterator[slice]:
    for start in range(0, n, SCANS_PER_CHUNK):
        yield slice(start, min(start + SCANS_PER_CHUNK, n))


def _evidence(rays: tuple[np.ndarray, ...], origin: np.ndarray, res: float):
    """(free counts, hit counts) of one chunk's rays over the bounding box of their cells:
    (row0, col0, free [h, w], hits [h, w])."""
    x, y, c, s, length, hit = rays
    step = res / 2  # at most half a cell between samples, so no traversed cell is skipped
    counts = np.ceil(length / step).astype(np.int64)
    ray = np.repeat(np.arange(len(x)), counts)
    d = (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts) + 0.5) * step
    d = np.minimum(d, length[ray])
    col = np.floor((x[ray] + d * c[ray] - origin[0]) / res).astype(np.int64)
    row = np.floor((y[ray] + d * s[ray] - origin[1]) / res).astype(np.int64)
    hit_col = np.floor((x + length * c - origin[0]) / res).astype(np.int64)
    hit_row = np.floor((y + length * s - origin[1]) / res).astype(np.int64)
    new = np.ones(len(ray), bool)  # count a cell once per beam: samples of a beam are consecutive
    new[1:] = (ray[1:] != ray[:-1]) | (row[1:] != row[:-1]) | (col[1:] != col[:-1])
    free = new & ~(hit[ray] & (row == hit_row[ray]) & (col == hit_col[ray]))
    rows, cols = np.concatenate([row[free], hit_row[hit]]), np.concatenate([col[free], hit_col[hit]])
    r0, c0 = int(rows.min()), int(cols.min())  # in the grid: it covers every pose with the cap around it
    h, w = int(rows.max()) + 1 - r0, int(cols.max()) + 1 - c0
    box = h * w

    def count(rr: np.ndarray, cc: np.ndarray) -> np.ndarray:
        return np.bincount((rr - r0) * w + (cc - c0), minlength=box).reshape(h, w)

    return r0, c0, count(row[free], col[free]), count(hit_row[hit], hit_col[hit])


def check_resolution(resolution: float) -> None:
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"--map-resolution must be a positive number of metres, got {resolution}")


def map_from_scans(
    ranges: np.ndarray,
    pose: np.ndarray,
    layout: BeamLayout,
    *,
    resolution: float = RESOLUTION_M,
    ray_cap: float = RAY_CAP_M,
    name: str = "scans",
) -> OccupancyMap:
    """The occupancy grid (free 0, occupied 100, unknown -1) of scans ``ranges`` [N, beams]
    (REP 117, in ``layout``) taken at map-frame poses ``pose`` [N, 3] (x, y, yaw of the sensor).
    The grid covers every pose with ``ray_cap`` around it."""
    check_resolution(resolution)
    if len(pose) == 0:
        raise ValueError("a map from scans needs at least one scan")
    cap = min(ray_cap, layout.range_max)
    pose = np.asarray(pose, np.float64)
    origin = pose[:, :2].min(axis=0) - ray_cap - resolution
    shape = tuple(int(v) for v in np.ceil((pose[:, :2].max(axis=0) + ray_cap + resolution - origin) / resolution))
    shape = shape[::-1]  # rows along y, columns along x
    evidence = np.zeros(shape, np.float32)
    seen = np.zeros(shape, bool)
    angles = layout.angles()
    for part in _chunks(len(pose)):
        rays = _rays(ranges[part], pose[part], angles, cap)
        if len(rays[0]) == 0:
            continue
        r0, c0, free, hits = _evidence(rays, origin, resolution)
        window = np.s_[r0 : r0 + free.shape[0], c0 : c0 + free.shape[1]]
        evidence[window] += LOG_ODDS_FREE * free + LOG_ODDS_HIT * hits
        seen[window] |= (free + hits) > 0
    grid = np.full(shape, UNKNOWN, np.int8)
    grid[seen & (evidence < 0)] = FREE
    grid[seen & (evidence > 0)] = OCCUPIED
    return OccupancyMap(grid=grid, resolution=resolution, origin=(float(origin[0]), float(origin[1]), 0.0), name=name)
