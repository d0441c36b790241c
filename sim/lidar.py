"""The simulated 2D LiDAR: a compiled raycaster and range noise.

Its default beam layout (720 beams over the full circle, 10 m) is ``sim/sensor.py``'s; the
raycaster casts any layout (a real scanner's, ``sim/scanners.py``). Ranges follow
REP 117: ``+inf`` means no return within ``range_max``. The sensor sits at the robot-frame
origin (the rear axle, see ``sim/car.py``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from sim.sensor import RANGE_MAX, RANGE_MIN


def scan_at(blocked, clearance, origin, res, pose, angles, range_max: float = RANGE_MAX) -> np.ndarray:
    """float32 ranges of beams at robot-frame ``angles`` from ``pose`` (x, y, theta); see cast_scan."""
    out = np.empty(len(angles), dtype=np.float32)
    x, y, th = (float(v) for v in pose)
    cast_scan(blocked, clearance, origin[0], origin[1], res, x, y, th, np.cos(angles), np.sin(angles), range_max, out)
    return out


LEAP_CELLS = 3.0  # clearance (in cells) above which the raycaster leaps instead of stepping


@numba.njit(cache=True, nogil=True)
def cast_scan(blocked, clearance, origin_x, origin_y, res, x, y, theta, cos_a, sin_a, range_max, out):
    """Exact grid raycast of every beam from (x, y) at heading theta into ``out`` (metres).

    ``blocked[i, j]`` is the cell whose lower-left corner is (origin_x + j*res, origin_y + i*res);
    off-grid counts as blocked (unknown). Beam k points at robot-frame angle a_k given as
    ``cos_a[k], sin_a[k]``. In open space the ray leaps ahead by the clearance field (distance to
    the nearest blocked cell, a safe skip); near obstacles it steps cell by cell (Amanatides-Woo
    DDA), so the range is exact. A beam starting in a blocked cell reads 0.0; one that meets
    nothing within ``range_max`` reads +inf.
    """
    h, w = blocked.shape
    gx = (x - origin_x) / res
    gy = (y - origin_y) / res
    i0 = int(math.floor(gy))
    j0 = int(math.floor(gx))
    start_free = 0 <= i0 < h and 0 <= j0 < w and blocked[i0, j0] == 0
    rmax = range_max / res
    ct = math.cos(theta)
    st = math.sin(theta)
    for k in range(cos_a.shape[0]):
        if not start_free:
            out[k] = 0.0
            continue
        dx = ct * cos_a[k] - st * sin_a[k]
        dy = st * cos_a[k] + ct * sin_a[k]
        t_dx = 1.0 / abs(dx) if dx != 0.0 else math.inf
        t_dy = 1.0 / abs(dy) if dy != 0.0 else math.inf
        step_j = 1 if dx > 0.0 else -1
        step_i = 1 if dy > 0.0 else -1
        t = 0.0  # distance along the ray, in cells, where the current traversal starts
        r = math.inf
        while True:
            px = gx + dx * t
            py = gy + dy * t
            j = int(math.floor(px))
            i = int(math.floor(py))
            if i < 0 or i >= h or j < 0 or j >= w or blocked[i, j]:
                r = t * res  # unreachable after a safe leap; kept so the loop always ends
                break
            t_max_x = t + ((j + 1 - px) / dx if dx > 0.0 else (j - px) / dx) if dx != 0.0 else math.inf
            t_max_y = t + ((i + 1 - py) / dy if dy > 0.0 else (i - py) / dy) if dy != 0.0 else math.inf
            t_enter = t
            leaped = False
            while True:
                c = clearance[i, j] / res
                if c >= LEAP_CELLS:
                    # Any point of this cell is at least c - 0.92 cells from an obstacle.
                    t = t_enter + c - 1.0
                    leaped = True
                    break
                if t_max_x < t_max_y:
                    t_enter = t_max_x
                    j += step_j
                    t_max_x += t_dx
                else:
                    t_enter = t_max_y
                    i += step_i
                    t_max_y += t_dy
                if t_enter > rmax:
                    break
                if i < 0 or i >= h or j < 0 or j >= w or blocked[i, j]:
                    r = t_enter * res
                    break
            if not leaped or t > rmax:
                break
        out[k] = r


def add_noise(
    ranges: np.ndarray,
    rng: np.random.Generator,
    noise_std: float,
    dropout: float,
    range_min: float = RANGE_MIN,
    range_max: float = RANGE_MAX,
) -> np.ndarray:
    """Gaussian range noise on returns (clipped to [range_min, range_max]) and random dropout:
    the noise ``pact sim record --range-noise/--dropout`` adds on top of a preset's own errors
    (``sim/scan_errors.py``). A dropped beam reads +inf, as a real LiDAR that gets no echo does
    (REP 117 "no return")."""
    out = ranges.copy()
    hit = np.isfinite(out)
    if noise_std > 0:
        out[hit] = np.clip(out[hit] + rng.normal(0.0, noise_std, int(hit.sum())), range_min, range_max)
    if dropout > 0:
        out[rng.random(out.shape[0]) < dropout] = np.inf
    return out.astype(np.float32, copy=False)
